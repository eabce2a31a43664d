"""The arm's collision capsules are pinned to the kinematic model, and the kinematic model to
KUKA's published KR 210 R2700 extra dimensions (as in ROS-Industrial kuka_experimental's
kuka_kr210_support/urdf/kr210r2700extra_macro.xacro): the capsules' axes end at the joint origins
that pinocchio's forward kinematics of the URDF gives, at any configuration; the link arm's two
capsules envelop points of the ROS-Industrial link_2 mesh."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from layla_planner.cell import default_cell
from layla_planner.collision import ARM_CAPSULES, capsule_segments, cell_collision_model, closest_points

CELL = default_cell()
ROBOT = CELL.robot_model()
CM = cell_collision_model(CELL, None, ROBOT)
NAMES = [c.name for c in CM.capsules]


def _configurations(n: int = 6) -> np.ndarray:
    rng = np.random.default_rng(16)
    q = rng.uniform(ROBOT.lower, ROBOT.upper, size=(n, 6))
    q[0] = CELL.home()
    return q


def _origins(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Joint origins (6, 3) and rotation axes (6, 3) in the base frame at q (6,), from pinocchio's
    forward kinematics of the URDF (independent of the planner's joint_frames)."""
    model = ROBOT.pin_model
    data = model.createData()
    pin.forwardKinematics(model, data, np.asarray(q, float))
    O = np.array([data.oMi[i].translation for i in range(1, 7)])
    A = np.array([data.oMi[i].rotation @ ROBOT.joint_axes[i - 1] for i in range(1, 7)])
    return O, A


def _on_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance (m) of point p from the segment a–b."""
    ab = b - a
    t = np.clip(float((p - a) @ ab) / float(ab @ ab), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + t * ab)))


def test_the_urdf_has_kukas_published_dimensions():
    """A1 height 675 mm, A1–A2 offset 350 mm, A2–A3 1150 mm, A3–A4 offset −41 mm, A4–wrist
    1200 mm, wrist–flange 215 mm (KUKA's data sheet; ROS-Industrial's kr210r2700extra macro)."""
    t = ROBOT.joint_origins[:, :3, 3]
    assert np.allclose(
        t, [[0, 0, 0.675], [0.35, 0, 0], [1.15, 0, 0], [0, 0, -0.041], [1.2, 0, 0], [0.215, 0, 0]], atol=1e-12
    )


@pytest.mark.parametrize("q", list(_configurations()))
def test_the_arm_capsules_end_at_the_joint_origins(q):
    P0, P1 = capsule_segments(CM, q)
    O, A = _origins(q)
    cap = {n: (P0[i], P1[i]) for i, n in enumerate(NAMES)}
    # the foot on the A1 axis, up to below A2
    p0, p1 = cap["base_link"]
    assert np.allclose(p0, 0.0, atol=1e-12) and np.allclose(p1[:2], 0.0, atol=1e-12) and p1[2] < O[1, 2]
    # the carousel ends at A2
    assert np.allclose(cap["link_1"][1], O[1], atol=1e-9)
    # the link arm: A2 → A3, shifted along the A2 axis (to −y) and ± in the arm's plane
    side = np.cross(A[1], O[2] - O[1])
    side /= np.linalg.norm(side)
    for name, edge in (("link_2", 1.0), ("link_2b", -1.0)):
        p0, p1 = cap[name]
        assert np.allclose(p1 - p0, O[2] - O[1], atol=1e-9)  # as long as A2–A3, parallel to it
        shift = p0 - O[1]
        along_axis, in_plane = float(shift @ A[1]), float(shift @ side)
        assert along_axis == pytest.approx(-0.205, abs=1e-9)
        assert abs(in_plane) == pytest.approx(0.075, abs=1e-9) and np.isclose(
            np.linalg.norm(shift), np.hypot(along_axis, in_plane)
        )
    assert np.sign(float((cap["link_2"][0] - O[1]) @ side)) != np.sign(float((cap["link_2b"][0] - O[1]) @ side))
    # the arm housing along the A4 axis, through A4's origin
    p0, p1 = cap["link_3"]
    assert _on_segment(O[3], p0, p1) < 1e-9 and np.linalg.norm(np.cross(p1 - p0, A[3])) < 1e-9
    # the forearm along the A4 axis, ending at the wrist (A5)
    p0, p1 = cap["link_4"]
    assert np.allclose(p1, O[4], atol=1e-9) and np.linalg.norm(np.cross(p1 - p0, O[4] - O[3])) < 1e-9
    # the wrist from A5 towards the flange (A6's origin)
    p0, p1 = cap["link_5"]
    assert np.allclose(p0, O[4], atol=1e-9) and _on_segment(p1, O[4], O[5]) < 1e-9
    assert len(ARM_CAPSULES) == sum(1 for n in NAMES if n.startswith(("base", "link")))


#: Vertices of ROS-Industrial's KR 210 R2700 extra link arm mesh
#: (kuka_experimental kuka_kr210_support/meshes/kr210r2700extra/visual/link_2.dae), in link_2's
#: frame (the file's node matrix applied: (x, y, z) → (x, z, −y)), m: its faces along the span
#: (0.16–0.24 m off the arm's plane, ±0.15 m in it) and near A3.
LINK_ARM_MESH_POINTS = np.array(
    [
        [0.32957, -0.165796, -0.08789896],
        [0.95003, -0.192293, 0.08954298],
        [0.57333, -0.2360659, -0.1223919],
        [0.87149, -0.214115, -0.11299],
        [1.00868, -0.220666, -0.1288999],
        [0.35951, -0.1604869, 0.03039598],
        [0.7291, -0.187771, 0.03039598],
        [0.4324, -0.184732, 0.1113179],
        [0.302576, -0.212697, -0.151439],
        [0.35617, -0.199383, -0.140394],
        [1.15464, -0.205856, -0.1514689],
        [0.97339, -0.19631, 0.111338],
    ]
)


def test_the_link_arm_capsules_envelop_the_link_arm_mesh():
    """Every sampled vertex of the mesh's span lies inside one of the link arm's two capsules
    (at any configuration: the same frame); the capsules reach no further than 5 cm beyond the
    plate's outer face (0.24 m off the arm's plane)."""
    caps = [c for c in CM.capsules if c.name in ("link_2", "link_2b")]
    assert len(caps) == 2 and all(c.joint == 2 for c in caps)
    inside = [min(_on_segment(p, c.p0, c.p1) - c.radius for c in caps) for p in LINK_ARM_MESH_POINTS]
    assert max(inside) <= 0.0, f"mesh points outside the link arm's capsules by {max(inside) * 1e3:.1f} mm"
    reach = max(float(-c.p0[1] + c.radius) for c in caps)
    assert 0.236 <= reach <= 0.29


def test_the_forearm_passes_beside_the_link_arm_over_a3s_whole_range():
    """A3 folds from −120° to +155° (KUKA's range) with the forearm passing beside the link arm:
    the two never meet, at any A2 and A4."""
    for a2 in np.radians([-140.0, -90.0, -5.0]):
        for a4 in np.radians([0.0, 90.0]):
            for a3 in np.radians(np.linspace(-120.0, 155.0, 23)):
                q = np.array([0.0, a2, a3, a4, 0.0, 0.0])
                for arm in ("link_2", "link_2b"):
                    _, _, d = closest_points(CM, q, (arm, "link_4"))
                    assert d >= 0.0, f"{arm} meets link_4 at A3 {np.degrees(a3):.0f}°: {d * 1e3:.1f} mm"
