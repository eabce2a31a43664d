"""Cell obstacles given as meshes (``[[obstacle]] mesh = "…"``): checked as oriented boxes whose
union holds every triangle — one box for a convex solid, several for a non-convex one, so the
space an L-shaped fence surrounds (where the robot works) is not taken for the fence."""

from __future__ import annotations

from pathlib import Path

import msgspec
import numpy as np
import trimesh

from layla_planner.cell import default_cell, load_cell
from layla_planner.collision import MESH_MAX_BOXES, cell_collision_model, check_samples
from layla_planner.kinematics import fk_tcp
from layla_planner.laminate import index_laminate
from layla_planner.placement import MoldBox, Placement, course_as_laid
from layla_planner.planner import plan_course
from layla_planner.transfer import plan_transfer, transfer_limits

DEMO = Path(__file__).resolve().parents[1] / "layla_planner" / "data" / "laminates" / "demo.txt"
CELL = default_cell()
ROBOT = CELL.robot_model()
NAME = "obstacle 'fence'"


def _wall(lo, hi) -> trimesh.Trimesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    w = trimesh.creation.box(extents=hi - lo)
    w.apply_translation(0.5 * (lo + hi))
    return w


def _fence_cell(tmp_path: Path, walls: list[trimesh.Trimesh]):
    trimesh.util.concatenate(walls).export(tmp_path / "fence.stl")
    f = tmp_path / "cell.toml"
    f.write_text('[[obstacle]]\nname = "fence"\nmesh = "fence.stl"\n')
    return msgspec.structs.replace(CELL, obstacle=load_cell(f).obstacle)


def _inside_any(boxes, p: np.ndarray) -> np.ndarray:
    """(n,) whether each point of ``p`` (n, 3) is inside one of ``boxes``."""
    return np.any([np.all(np.abs((p - b.c) @ b.R) <= b.h, axis=1) for b in boxes], axis=0)


def _demo_motion():
    """The demo's transfer home → course 1/6's start and that course (4 ms samples)."""
    idx = index_laminate(DEMO)
    traj = plan_course(course_as_laid(idx, 1, 6, CELL), CELL, ROBOT).trajectory
    q = plan_transfer(CELL.home(), traj.q_array()[0], transfer_limits(ROBOT, CELL.transfer), 0.004)
    return MoldBox.from_index(idx, CELL, Placement()), q, traj.q_array()


def test_an_l_shaped_fence_round_the_cell_is_not_taken_for_the_space_it_surrounds(tmp_path):
    """An L of two 3.5 m walls behind and beside the demo's work (base frame): one box around it
    holds the robot, the mold and every motion; checked as several boxes the course and the
    transfer to it are clear, 0.4 m and more from the fence, and every point of the fence's
    triangles is inside one of its boxes."""
    walls = [_wall((-1.5, -2.92, 0.0), (2.0, -2.9, 1.8)), _wall((2.0, -2.92, 0.0), (2.02, 0.6, 1.8))]
    cell = _fence_cell(tmp_path, walls)
    box, transfer, course = _demo_motion()
    cm = cell_collision_model(cell, box, ROBOT)
    fence = [b for b in cm.boxes if b.name == NAME]
    assert 2 <= len(fence) <= MESH_MAX_BOXES
    # every triangle inside the union: its vertices and points across it
    mesh = trimesh.load(tmp_path / "fence.stl")
    pts = np.concatenate((mesh.vertices, trimesh.sample.sample_surface(mesh, 4000, seed=1)[0]))
    assert _inside_any(fence, pts).all()
    # the fence's one oriented box holds the robot's base and the TCP at home (the old check
    # found every motion in collision); none of its boxes does
    to_origin, extents = trimesh.bounds.oriented_bounds(mesh.vertices)
    work = np.array([[0.0, 0.0, 0.5], fk_tcp(ROBOT, CELL.home(), CELL.tcp_matrix())[:3, 3]])
    assert np.all(np.abs(trimesh.transform_points(work, to_origin)) <= 0.5 * extents)
    assert not _inside_any(fence, work).any()
    for q in (transfer, course):
        rep = check_samples(cm, q)
        assert rep.ok, rep.describe()
        # the walls stand 0.8 m and more from the TCP: every body at least 0.4 m from the fence
        assert _fence_distances(cm, q).min() > 0.4


def _fence_distances(cm, q: np.ndarray) -> np.ndarray:
    """The smallest coal distance of any moving body to any of the fence's boxes, per sample."""
    from layla_planner.collision import REPORT_RANGE, _distances

    V = _distances(cm, q, None, REPORT_RANGE, 8, None)[0]
    cols = [j for j in range(V.shape[1]) if cm.pair_of(j)[1] == NAME]
    return V[:, cols].min(axis=1)


def test_a_wall_of_an_l_shaped_fence_across_a_transfer_is_found_with_its_pair(tmp_path):
    """The same kind of fence with one wall standing across the transfer's path (0.6 m square,
    20 mm thick, at the head's middle sample): the transfer collides with the fence, named, at
    or before that sample, and the samples before the first contact are clear."""
    box, q, _ = _demo_motion()
    k = len(q) // 2
    tip = fk_tcp(ROBOT, q[k], CELL.tcp_matrix())
    mid = tip[:3, 3] - 0.3 * tip[:3, 2]  # on the head's axis
    walls = [
        _wall((mid[0] - 0.01, mid[1] - 0.3, mid[2] - 0.3), (mid[0] + 0.01, mid[1] + 0.3, mid[2] + 0.3)),
        _wall((mid[0] - 0.01, mid[1] - 0.32, mid[2] - 0.3), (mid[0] + 1.5, mid[1] - 0.3, mid[2] + 0.3)),
    ]
    cm = cell_collision_model(_fence_cell(tmp_path, walls), box, ROBOT)
    assert sum(b.name == NAME for b in cm.boxes) >= 2
    rep = check_samples(cm, q)
    assert not rep.ok and rep.pair[1] == NAME and 0 < rep.index <= k, rep.describe()
    assert check_samples(cm, q[: rep.index]).ok
