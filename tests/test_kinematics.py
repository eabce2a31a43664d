"""Forward and analytic inverse kinematics (OPW) of the KR 210 R2700 extra and synthetic variants."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from layla_planner.kinematics import (
    LIMIT_TOL,
    branch_label,
    branch_of,
    fk,
    fk_pinocchio,
    ik,
    ik_all,
    ik_variant_counts,
    joint_frames,
    joint_points,
    opw_fk,
    opw_parameters,
    wrap_angle,
)
from layla_planner.robot import RobotModel, load_robot

ROBOT = load_robot()
POS_TOL = 1e-9  # m
ROT_TOL = 1e-9  # rad
HOME = np.radians([90.0, -59.6, 59.6, 0.0, 90.0, 0.0])

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def joints_in_limits(robot: RobotModel = ROBOT) -> st.SearchStrategy[np.ndarray]:
    """Joint vectors (6,) rad inside the robot's position limits."""
    return st.tuples(
        *[st.floats(float(lo), float(hi), allow_nan=False) for lo, hi in zip(robot.lower, robot.upper)]
    ).map(np.array)


any_joints = st.tuples(*[st.floats(-2 * np.pi, 2 * np.pi, allow_nan=False)] * 6).map(np.array)


def pose_errors(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position error (m) and rotation angle error (rad, small-angle) between poses (…, 4, 4)."""
    dp = np.linalg.norm(A[..., :3, 3] - B[..., :3, 3], axis=-1)
    dr = np.linalg.norm(A[..., :3, :3] - B[..., :3, :3], axis=(-2, -1)) / np.sqrt(2.0)
    return dp, dr


def angle_dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Max over joints of the wrapped angle difference (rad)."""
    return np.abs(wrap_angle(np.asarray(a) - np.asarray(b))).max(axis=-1)


def opw_singularity_measures(robot: RobotModel, q: np.ndarray) -> np.ndarray:
    """min(|sin θ5|, |x1|, |sin β|) — small near wrist, shoulder and elbow singularities."""
    p = opw_parameters(robot)
    th = p.to_opw(q)
    beta = th[..., 2] + np.arctan2(p.a2, p.c3)
    x1 = p.a1 + p.c2 * np.sin(th[..., 1]) + np.hypot(p.a2, p.c3) * np.sin(th[..., 1] + beta)
    return np.minimum.reduce([np.abs(np.sin(th[..., 4])), np.abs(x1), np.abs(np.sin(beta))])


def random_rotation(rng: np.random.Generator, n: int) -> np.ndarray:
    qv = rng.normal(size=(n, 4))
    qv /= np.linalg.norm(qv, axis=1, keepdims=True)
    w, x, y, z = qv.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        1,
    )


def synthetic_robot() -> RobotModel:
    """A KR 210 variant exercising the data-driven derivation: A1 frame turned 30° (offset 1),
    A2 axis flipped (sign 2), A3 frame pitched 40° (offset 3), lateral offset b = 0.12 m and
    a2 = −0.05 m, A5 axis along z (offset 4 = ±90°), A6 axis +x (sign 6), and an arbitrary
    tool0 transform off axis 6."""
    O = ROBOT.joint_origins.copy()
    axes = ROBOT.joint_axes.copy()
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    O[0, :3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    axes[1] = [0.0, -1.0, 0.0]
    c, s = np.cos(np.radians(40)), np.sin(np.radians(40))
    O[2, :3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    O[3, :3, 3] = [0.0, 0.12, 0.05]
    axes[4] = [0.0, 0.0, -1.0]
    axes[5] = [1.0, 0.0, 0.0]
    tool = np.eye(4)
    ang = 0.7
    tool[:3, :3] = [[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]] @ np.array(
        [[1, 0, 0], [0, np.cos(1.1), -np.sin(1.1)], [0, np.sin(1.1), np.cos(1.1)]]
    )
    tool[:3, 3] = [0.02, -0.03, 0.01]
    return RobotModel(
        **{**ROBOT.__dict__, "name": "synthetic", "joint_origins": O, "joint_axes": axes, "flange_to_tool0": tool}
    )


SYNTH = synthetic_robot()


# --------------------------------------------------------------------------- forward kinematics


@SETTINGS
@given(any_joints)
def test_fk_matches_pinocchio(q: np.ndarray) -> None:
    dp, dr = pose_errors(fk(ROBOT, q), fk_pinocchio(ROBOT, q)[0])
    assert dp < 1e-12 and dr < 1e-12


@pytest.mark.parametrize("robot", [ROBOT, SYNTH], ids=["KR 210 (axis-aligned chain)", "synthetic (general)"])
def test_joint_frames_are_the_chain_of_joint_transforms(robot: RobotModel) -> None:
    """Every joint frame is the product origin_1 Rot_1(q1) … origin_n Rot_n(qn), written out here
    with Rodrigues' formula (the KR 210 takes the column-rotation shortcut, the synthetic arm's
    tilted axes the general product)."""
    q = np.random.default_rng(7).uniform(-3.0, 3.0, (200, 6))
    F = joint_frames(robot, q)
    for k in range(len(q)):
        T = np.eye(4)
        for i in range(6):
            a = robot.joint_axes[i]
            A = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
            rot = np.eye(4)
            rot[:3, :3] = np.eye(3) + np.sin(q[k, i]) * A + (1.0 - np.cos(q[k, i])) * (A @ A)
            T = T @ robot.joint_origins[i] @ rot
            assert np.abs(F[k, i] - T).max() < 1e-14


@pytest.mark.parametrize("robot", [ROBOT, SYNTH], ids=["KR 210 (axis-aligned chain)", "synthetic (general)"])
def test_joint_points_are_the_joint_frames_times_the_points(robot: RobotModel) -> None:
    """Points fixed in joint frames (some joints with several, some with none, not in order) are
    placed as joint_frames' frames place them, bit for bit (the collision check's capsule ends
    must not move when only their computation changes); the chain stops at the last joint asked
    for."""
    rng = np.random.default_rng(11)
    q = rng.uniform(-3.0, 3.0, (50, 6))
    joint = np.array([5, 1, 3, 1, 5, 0])
    H = rng.uniform(-1.0, 1.0, (len(joint), 3))
    F = joint_frames(robot, q)[:, joint]
    want = F[..., :3, 0] * H[:, None, 0] + F[..., :3, 1] * H[:, None, 1] + F[..., :3, 2] * H[:, None, 2] + F[..., :3, 3]
    got = joint_points(robot, q, joint, H)
    assert got.shape == (50, len(joint), 3)
    assert np.array_equal(got, want)
    # only points of the first three joints asked for: joints 4–6 do not matter
    q2 = q.copy()
    q2[:, 3:] = rng.uniform(-3.0, 3.0, (50, 3))
    assert np.array_equal(joint_points(robot, q2, joint[[1, 3, 5]], H[[1, 3, 5]]), want[:, [1, 3, 5]])
    assert joint_points(robot, q, np.zeros(0, int), np.zeros((0, 3))).shape == (50, 0, 3)


def test_fk_batch_shapes() -> None:
    q = np.zeros((5, 6))
    assert fk(ROBOT, q).shape == (5, 4, 4)
    assert fk(ROBOT, q[0]).shape == (4, 4)


# --------------------------------------------------------------------------- OPW parameters


def test_kr210_opw_parameters() -> None:
    """Matches the published ROS-Industrial OPW set of the KR 210 (a2 = 0.041 etc.), with the
    A2 offset of π/2 because this URDF's zero is the KUKA controller zero (upper arm
    horizontal), not the ROS-I zero (upper arm vertical)."""
    p = opw_parameters(ROBOT)
    got = [p.a1, p.a2, p.b, p.c1, p.c2, p.c3, p.c4]
    np.testing.assert_allclose(got, [0.35, 0.041, 0.0, 0.675, 1.15, 1.2, 0.215], atol=1e-12)
    np.testing.assert_array_equal(p.sign, [-1, 1, 1, -1, 1, -1])
    np.testing.assert_allclose(p.offset, [0, np.pi / 2, 0, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(p.tool, np.eye(4), atol=1e-12)
    assert opw_parameters(ROBOT) is p  # cached


@SETTINGS
@given(any_joints)
def test_opw_fk_matches_fk(q: np.ndarray) -> None:
    for robot in (ROBOT, SYNTH):
        dp, dr = pose_errors(opw_fk(opw_parameters(robot), q), fk(robot, q))
        assert dp < 1e-12 and dr < 1e-12


def test_synthetic_parameters_are_derived() -> None:
    p = opw_parameters(SYNTH)
    assert p.b == pytest.approx(0.12, abs=1e-12)
    assert p.a2 == pytest.approx(-0.05, abs=1e-12)
    assert p.sign[1] == -1 and p.sign[5] == 1
    assert p.offset[0] == pytest.approx(np.radians(30), abs=1e-12)
    assert abs(abs(p.offset[3]) - np.pi / 2) < 1e-12
    assert not np.allclose(p.tool, np.eye(4))


def _modified(**changes) -> RobotModel:
    return RobotModel(**{**ROBOT.__dict__, **changes})


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda O, A: A.__setitem__(0, [0.0, 0.1, -1.0]), "axis 1"),
        (lambda O, A: O.__setitem__((0, 0, 3), 0.05), "axis 1"),
        (lambda O, A: A.__setitem__(1, [0.0, 1.0, 0.1]), "axis 2"),
        (lambda O, A: A.__setitem__(2, [0.1, 1.0, 0.0]), "axes 2 and 3"),
        (lambda O, A: A.__setitem__(3, [-1.0, 0.2, 0.0]), "axis 4"),
        (lambda O, A: O.__setitem__((4, 2, 3), 0.01), "intersect"),
        (lambda O, A: O.__setitem__((5, 1, 3), 0.01), "intersect"),
        (lambda O, A: A.__setitem__(5, [-1.0, 0.0, 0.3]), "intersect"),
        (lambda O, A: A.__setitem__(5, [-1.0, 0.3, 0.0]), "4 ⟂ 5 and 5 ⟂ 6"),
    ],
)
def test_non_opw_chain_rejected(edit, match) -> None:
    O = ROBOT.joint_origins.copy()
    A = ROBOT.joint_axes.copy()
    edit(O, A)
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    with pytest.raises(ValueError, match=match):
        opw_parameters(_modified(joint_origins=O, joint_axes=A))


# --------------------------------------------------------------------------- inverse kinematics


def _check_roundtrip(robot: RobotModel, q0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T = fk(robot, q0)
    q, valid = ik(robot, T)
    assert q.shape == (1, 8, 6) and valid.shape == (1, 8)
    assert valid.any()
    assert np.all(np.isfinite(q))
    assert np.all((q > -np.pi - 1e-15) & (q <= np.pi + 1e-15))
    dp, dr = pose_errors(fk(robot, q[valid]), T)
    assert dp.max() < POS_TOL and dr.max() < ROT_TOL
    return q[0], valid[0]


@SETTINGS
@given(joints_in_limits())
def test_ik_roundtrip_and_contains_original(q0: np.ndarray) -> None:
    q, valid = _check_roundtrip(ROBOT, q0)
    d = angle_dist(q[valid], q0)
    if opw_singularity_measures(ROBOT, q0) > 1e-6:
        assert d.min() < 1e-7
        # the original sits on its own branch
        b = int(branch_of(ROBOT, q0))
        assert valid[b] and d[list(np.flatnonzero(valid)).index(b)] < 1e-7
    else:  # A4/A6 (or A1) not individually determined: compare the determined joints
        assert angle_dist(q[valid][:, [1, 2]], q0[[1, 2]]).min() < 1e-6


@SETTINGS
@given(any_joints)
def test_ik_roundtrip_synthetic_robot(q0: np.ndarray) -> None:
    q, valid = _check_roundtrip(SYNTH, q0)
    if opw_singularity_measures(SYNTH, q0) > 1e-6:
        assert angle_dist(q[valid], q0).min() < 1e-7


def test_ik_batch_all_branches() -> None:
    """A fixed-seed batch: every valid branch reproduces the pose, branch_of agrees with the
    slot, the original is recovered, and branches are distinct."""
    rng = np.random.default_rng(7)
    q0 = rng.uniform(ROBOT.lower, ROBOT.upper, size=(2000, 6))
    T = fk(ROBOT, q0)
    q, valid = ik(ROBOT, T)
    assert q.shape == (2000, 8, 6)
    dp, dr = pose_errors(fk(ROBOT, q.reshape(-1, 6)).reshape(2000, 8, 4, 4), T[:, None])
    assert dp[valid].max() < POS_TOL and dr[valid].max() < ROT_TOL
    assert np.all(q[~valid] == 0.0)
    # front branches of reachable poses exist in full; the original is among the solutions
    assert valid[:, :4].all()
    assert (angle_dist(q, q0[:, None]).min(axis=1) < 1e-7).all()
    regular = opw_singularity_measures(ROBOT, q) > 1e-6
    b = branch_of(ROBOT, q)
    assert np.all(b[valid & regular] == np.broadcast_to(np.arange(8), b.shape)[valid & regular])
    # the two wrist solutions of one arm solution differ
    assert (angle_dist(q[:, 0::2], q[:, 1::2])[valid[:, 0::2] & regular[:, 0::2]] > 1e-3).all()


def test_single_pose_input() -> None:
    q, valid = ik(ROBOT, fk(ROBOT, HOME))
    assert q.shape == (1, 8, 6) and valid.shape == (1, 8)
    qa, va = ik_all(ROBOT, fk(ROBOT, HOME))
    assert qa.shape[0] == 1 and va.shape == qa.shape[:2]


def test_home_pose_reproduced() -> None:
    T = fk(ROBOT, HOME)
    q, valid = ik(ROBOT, T)
    assert branch_label(int(branch_of(ROBOT, HOME))) == "front/elbow-up/no-flip"
    np.testing.assert_allclose(q[0, 0], HOME, atol=1e-10)
    assert valid[0, 0]
    qa, va = ik_all(ROBOT, T)
    inside = qa[0, va[0]]
    assert (angle_dist(inside, HOME) < 1e-10).sum() >= 1
    assert np.min(np.abs(inside - HOME).max(axis=1)) < 1e-10  # home itself, unshifted


def test_unreachable_poses_invalid() -> None:
    rng = np.random.default_rng(3)
    n = 500
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = random_rotation(rng, n)
    d = rng.normal(size=(n, 3))
    T[:, :3, 3] = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(4.0, 50.0, size=(n, 1))
    T[:, 3, 3] = 1.0
    q, valid = ik(ROBOT, T)
    assert not valid.any()
    assert np.all(np.isfinite(q))
    _, va = ik_all(ROBOT, T)
    assert not va.any()


def test_partially_reachable_pose() -> None:
    """Wrist centre 2.5 m in front at shoulder height: reachable from the front only."""
    T = np.eye(4)
    T[:3, 3] = [2.5 + 0.215, 0.0, 0.675]
    T[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]  # tool0 z along base x
    q, valid = ik(ROBOT, T)
    assert valid[0, :4].all() and not valid[0, 4:].any()


def test_wrist_singularity_convention() -> None:
    q0 = np.radians([10.0, -60.0, 50.0, 33.0, 0.0, 20.0])
    q, valid = _check_roundtrip(ROBOT, q0)
    # only A4 + A6 is determined (s4 = s6 on the KR 210): A4 := 0 on no-flip branches
    assert np.all(q[valid][0::2, 3] == 0.0)
    np.testing.assert_allclose(np.abs(q[valid][1::2, 3]), np.pi, atol=1e-12)
    ok = angle_dist(q[valid][:, [0, 1, 2, 4]], q0[[0, 1, 2, 4]]) < 1e-9
    assert ok.any()
    first = np.flatnonzero(ok)[0]
    assert abs(wrap_angle(q[valid][first, 3] + q[valid][first, 5] - (q0[3] + q0[5]))) < 1e-9


def test_shoulder_singularity_convention() -> None:
    """Wrist centre on the A1 axis: A1 := 0 on the front branches, pose still reproduced."""
    p = opw_parameters(ROBOT)
    k = np.hypot(p.a2, p.c3)
    # θ2 = 0 (upper arm vertical), forearm leaning back so that x1 = a1 + k sin(θ3 + ψ3) = 0
    th3 = -np.arcsin(p.a1 / k) - np.arctan2(p.a2, p.c3)
    q0 = p.from_opw(np.array([p.offset[0] + 0.4, 0.0, th3, 0.3, 0.8, -0.2]))
    assert ROBOT.within_limits(q0)
    C = fk(ROBOT, q0)[:3, 3] - p.c4 * fk(ROBOT, q0)[:3, 2]
    assert np.hypot(C[0], C[1]) < 1e-12
    q, valid = _check_roundtrip(ROBOT, q0)
    assert np.all(q[:4, 0][valid[:4]] == 0.0)


# --------------------------------------------------------------------------- ik_all


def _in_limit_variants(robot: RobotModel, q: np.ndarray, tol: float = 0.0) -> list[np.ndarray]:
    """Brute force: every q + 2πn (n ∈ −3..3 per joint) inside the limits ± tol (rad)."""
    per_joint = []
    for j in range(6):
        c = q[j] + 2 * np.pi * np.arange(-3, 4)
        per_joint.append(c[(c >= robot.lower[j] - tol) & (c <= robot.upper[j] + tol)])
    return [np.array(v) for v in itertools.product(*per_joint)]


@SETTINGS
@given(joints_in_limits())
def test_ik_all_limits_and_variants(q0: np.ndarray) -> None:
    T = fk(ROBOT, q0)
    qa, va = ik_all(ROBOT, T)
    M = qa.shape[1]
    assert M == 8 * int(np.prod(ik_variant_counts(ROBOT)))
    sols = qa[0, va[0]]
    assert len(sols) > 0
    # nothing outside the limits, every solution reproduces the pose
    assert ROBOT.within_limits(sols).all()
    dp, dr = pose_errors(fk(ROBOT, sols), T)
    assert dp.max() < POS_TOL and dr.max() < ROT_TOL
    # exactly the in-limit 2π variants of the valid ik branches, and nothing else
    q8, v8 = ik(ROBOT, T)
    expected = [v for b in np.flatnonzero(v8[0]) for v in _in_limit_variants(ROBOT, q8[0, b], LIMIT_TOL)]
    assert len(sols) == len(expected)
    for v in expected:
        assert np.abs(sols - v).max(axis=1).min() <= LIMIT_TOL
    # every in-limit variant of the original configuration is there (regular poses)
    if opw_singularity_measures(ROBOT, q0) > 1e-6:
        for v in _in_limit_variants(ROBOT, q0):
            assert np.abs(sols - v).max(axis=1).min() < 1e-7
    # slot m belongs to branch m // (M // 8)
    slots = np.flatnonzero(va[0])
    regular = opw_singularity_measures(ROBOT, sols) > 1e-6
    assert np.all(branch_of(ROBOT, sols)[regular] == (slots // (M // 8))[regular])


def test_ik_all_sliver_and_wide_joints() -> None:
    """A1 near +180° has a second in-limit variant near −180° (±185° limits); A4/A6 near 0
    have variants ±2π inside ±350°, so that pose has 2 · 2 · 2 = 8 variants of its branch."""
    q0 = np.radians([182.0, -60.0, 50.0, 100.0, 40.0, -170.0])
    T = fk(ROBOT, q0)
    qa, va = ik_all(ROBOT, T)
    sols = qa[0, va[0]]
    same = sols[angle_dist(sols, q0) < 1e-9]
    assert len(same) == 8
    assert np.any(np.abs(same[:, 0] - q0[0]) < 1e-9)
    assert np.any(np.abs(same[:, 0] - (q0[0] - 2 * np.pi)) < 1e-9)
    assert set(np.round(np.degrees(same[:, 3])).astype(int)) == {100, -260}
    assert set(np.round(np.degrees(same[:, 5])).astype(int)) == {-170, 190}


def test_ik_all_without_limits() -> None:
    T = fk(ROBOT, HOME)
    qa, va = ik_all(ROBOT, T, limits=False)
    assert qa.shape[1] == 8 * 3 * 3 * 3  # A1, A4, A6 have 3 candidate windows
    assert not ROBOT.within_limits(qa[0, va[0]]).all()
    q8, v8 = ik(ROBOT, T)
    assert va.sum() == 27 * v8.sum()


def test_branch_labels() -> None:
    labels = [branch_label(i) for i in range(8)]
    assert labels[0] == "front/elbow-up/no-flip"
    assert labels[7] == "back/elbow-down/flip"
    assert len(set(labels)) == 8
    with pytest.raises(ValueError):
        branch_label(8)
