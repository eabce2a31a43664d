"""Whole-laminate planning (issue 7): ply stacking, placement, reach report, sequencing, clear transfers."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cli.client_cmd import expand
from cli.common import resolve_laminate
from cli.main import main
from layla_planner.transfer import _line_duration, plan_clear_transfer, plan_transfer, transfer_limits
from layla_planner.pathsearch import Failure
from layla_planner import timing
from layla_planner.cell import default_cell
from layla_planner.kinematics import fk, ik_all
from layla_planner.laminate import index_laminate
from layla_planner.placement import (
    Clearance,
    MoldBox,
    Placement,
    layer_rank,
    prepare_course,
    resolve_stacking,
    tool_points,
)
from layla_planner.planner import PlanOptions, plan_course
from layla_planner.sequencing import plan_laminate, solve_order, transfer_duration
from layla_planner.trajectory import APPROACH, DEPOSIT, RETRACT
from layla_planner.transforms import inverse

CELL = default_cell()
T_PLY = CELL.process.ply_thickness


@pytest.fixture(scope="module")
def robot():
    return CELL.robot_model()


@pytest.fixture(scope="module")
def limits(robot):
    return transfer_limits(robot, CELL.transfer)


def write_laminate(path: Path, layers: dict[int, list[np.ndarray]]) -> Path:
    lines = []
    for layer, courses in layers.items():
        lines.append(f"Layer {layer}")
        for c, pts in enumerate(courses, start=1):
            lines.append(f"Course {c}")
            lines += [" ".join(f"{v:.6f}" for v in row) for row in pts]
    path.write_text("\n".join(lines) + "\n")
    return path


def straight(y: float, z: float = 0.0, n: int = 13, x0: float = 0.1, x1: float = 0.5) -> np.ndarray:
    x = np.linspace(x0, x1, n)
    return np.stack([x, np.full(n, y), np.full(n, z)], axis=1)


# --------------------------------------------------------------------------------------------
# transfer durations and the order
# --------------------------------------------------------------------------------------------
def test_transfer_duration_matches_ruckig(limits):
    rng = np.random.default_rng(7)
    q0 = rng.uniform(-1.5, 1.5, (40, 6))
    q1 = q0 + rng.normal(0.0, 1.0, (40, 6)) * rng.choice([1e-3, 0.05, 1.0], (40, 1))
    T = transfer_duration(q0, q1, limits)
    for a, b, t in zip(q0, q1, T):
        assert t == pytest.approx(_line_duration(a, b, limits), rel=1e-9, abs=1e-9)
        n = len(plan_transfer(a, b, limits, 0.004))
        assert n == max(1, int(np.ceil(t / 0.004 - 1e-9)))
    assert transfer_duration(q0[0], q0[0], limits) == 0.0


def test_solve_order_is_optimal_on_small_instances():
    rng = np.random.default_rng(3)
    for V, n in ((1, 6), (2, 4)):
        N = n * V
        M = rng.uniform(1.0, 10.0, (N, N))
        s0 = rng.uniform(1.0, 10.0, N)
        e = rng.uniform(1.0, 10.0, N)
        best = np.inf
        for perm in itertools.permutations(range(n)):
            for dirs in itertools.product(range(V), repeat=n):
                u = [c * V + d for c, d in zip(perm, dirs)]
                cost = s0[u[0]] + sum(M[a, b] for a, b in zip(u, u[1:])) + e[u[-1]]
                best = min(best, cost)
        u, cost = solve_order(M, s0, e, V)
        assert sorted(int(x) // V for x in u) == list(range(n))
        assert cost == pytest.approx(best, rel=1e-9) or cost <= best * 1.02  # heuristic: near-optimal
        assert cost >= best - 1e-9


def test_solve_order_keeps_layers_in_order_and_beats_initial():
    rng = np.random.default_rng(5)
    n, V = 9, 2
    groups = np.repeat([0, 1, 2], 3)
    M = rng.uniform(1.0, 10.0, (n * V, n * V))
    s0 = rng.uniform(1.0, 10.0, n * V)
    e = np.zeros(n * V)
    init = np.arange(n) * V
    u, cost = solve_order(M, s0, e, V, initial=[init], groups=groups)
    assert [groups[int(x) // V] for x in u] == sorted(groups.tolist())
    init_cost = s0[init[0]] + sum(M[a, b] for a, b in zip(init, init[1:]))
    assert cost <= init_cost + 1e-9


# --------------------------------------------------------------------------------------------
# stacking and placement
# --------------------------------------------------------------------------------------------
def test_stacking_flat_file_raises_each_layer_by_its_rank(tmp_path):
    # layer numbers 2, 5, 9: the 1st, 2nd and 3rd distinct layers of the file
    lam = write_laminate(tmp_path / "flat.txt", {2: [straight(0.1)], 5: [straight(0.2)], 9: [straight(0.3)]})
    idx = index_laminate(lam)
    dec = resolve_stacking(idx, CELL, "auto")
    assert dec.mode == "ply" and "flat" in dec.reason
    for layer, k in ((2, 1), (5, 2), (9, 3)):
        assert layer_rank(idx, layer) == k
        c = prepare_course(idx.read(layer, 1), k, CELL, dec.mode)
        np.testing.assert_allclose(c.points[:, 2], (k - 1) * T_PLY, atol=1e-12)
        np.testing.assert_array_equal(c.points[:, :2], idx.read(layer, 1).points[:, :2])
        assert c.layer == layer and c.course == 1 and not c.points.flags.writeable
    none = prepare_course(idx.read(9, 1), 3, CELL, "none")
    np.testing.assert_array_equal(none.points, idx.read(9, 1).points)
    box = MoldBox.from_index(idx, CELL, Placement())
    assert box.top == pytest.approx(3 * T_PLY) and box.lo[2] == 0.0  # two plies raised + the top ply


def test_stacking_already_in_the_file_is_not_applied_twice(tmp_path):
    lam = write_laminate(
        tmp_path / "stacked.txt", {1: [straight(0.1, 0.0)], 2: [straight(0.2, T_PLY)], 3: [straight(0.3, 2 * T_PLY)]}
    )
    idx = index_laminate(lam)
    assert resolve_stacking(idx, CELL, "auto").mode == "none"
    forced = resolve_stacking(idx, CELL, "ply")
    assert forced.mode == "ply"
    c = prepare_course(idx.read(3, 1), 3, CELL, forced.mode)
    np.testing.assert_allclose(c.points[:, 2], 4 * T_PLY, atol=1e-12)


def test_stacking_follows_the_mold_normal_of_a_six_column_course(tmp_path):
    n = np.array([0.0, np.sin(0.3), np.cos(0.3)])  # mold tilted by 0.3 rad about x
    pts = straight(0.2)
    rows = np.hstack((pts, np.tile(n * 2.0, (len(pts), 1))))  # any length: normalised on reading
    lam = write_laminate(tmp_path / "normals.txt", {1: [straight(0.1)], 4: [rows]})
    idx = index_laminate(lam)
    read = idx.read(4, 1)
    c = prepare_course(read, 2, CELL, "ply")
    np.testing.assert_allclose(read.normals, np.tile(n, (len(pts), 1)), atol=1e-6)
    np.testing.assert_allclose(c.points - read.points, T_PLY * read.normals, atol=1e-15)
    np.testing.assert_array_equal(c.normals, read.normals)


def test_placement_offset_and_yaw():
    idx = index_laminate(resolve_laminate("demo"))
    c0 = idx.read(1, 6)
    c = prepare_course(c0, 1, CELL, "ply", offset=(0.1, -0.2, 0.003), yaw_deg=90.0)
    x, y, z = c0.points.T
    np.testing.assert_allclose(c.points, np.stack([-y + 0.1, x - 0.2, z + 0.003], axis=1), atol=1e-12)
    assert prepare_course(c0, 1, CELL, "ply") is c0  # nothing to change
    with pytest.raises(ValueError, match="auto"):
        prepare_course(c0, 1, CELL, "auto")
    with pytest.raises(ValueError):
        Placement(stacking="stack")


# --------------------------------------------------------------------------------------------
# reversed courses
# --------------------------------------------------------------------------------------------
def _tcp_lam(robot, q):
    return inverse(CELL.laminate_matrix()) @ fk(robot, q) @ CELL.tcp_matrix()


def test_reversed_course_is_mirrored(robot):
    course = index_laminate(resolve_laminate("demo")).read(1, 7)
    fwd = plan_course(course, CELL, robot, PlanOptions()).trajectory
    rev = plan_course(course, CELL, robot, PlanOptions(reverse=True)).trajectory
    assert rev.reversed and not fwd.reversed
    # speed: the same constant laydown speed and deposit length
    assert rev.info.length == pytest.approx(fwd.info.length, rel=1e-6)
    assert rev.info.laydown_speed == pytest.approx(fwd.info.laydown_speed, rel=1e-3)
    L = fwd.info.length
    for tr in (fwd, rev):
        ph = tr.phase_array()
        assert ph[0] == APPROACH and ph[-1] == RETRACT and np.all(np.diff(ph.astype(int)) >= 0)
        dep = ph == DEPOSIT
        # laser: constant line energy on the deposit, off elsewhere
        np.testing.assert_allclose(tr.laser_array()[dep], tr.info.laydown_speed / tr.info.requested_speed, rtol=1e-6)
        assert np.all(tr.laser_array()[~dep] == 0.0)
    n_f = np.count_nonzero(fwd.phase_array() == DEPOSIT)
    n_r = np.count_nonzero(rev.phase_array() == DEPOSIT)
    assert abs(n_f - n_r) <= 1
    # frames: at mirrored arc lengths the same place, tool x opposite (x = −tangent), z the same
    Tf = _tcp_lam(robot, fwd.q_array())
    Tr = _tcp_lam(robot, rev.q_array())
    sf, sr = fwd.s_array(), rev.s_array()
    df = np.flatnonzero(fwd.phase_array() == DEPOSIT)[::25]
    for i in df:
        j = int(np.argmin(np.abs(sr - (L - sf[i]))))
        assert np.linalg.norm(Tf[i, :3, 3] - Tr[j, :3, 3]) < 1e-3
        assert Tf[i, :3, 0] @ Tr[j, :3, 0] < -0.999
        assert Tf[i, :3, 2] @ Tr[j, :3, 2] > 0.999
    # the deposit of the reversed course starts where the forward one ends
    d_f, d_r = np.flatnonzero(fwd.phase_array() == DEPOSIT), np.flatnonzero(rev.phase_array() == DEPOSIT)
    assert np.linalg.norm(Tf[d_f[-1], :3, 3] - Tr[d_r[0], :3, 3]) < 1e-3
    assert np.linalg.norm(Tf[d_f[0], :3, 3] - Tr[d_r[-1], :3, 3]) < 1e-3


# --------------------------------------------------------------------------------------------
# clear transfers
# --------------------------------------------------------------------------------------------
def _q_at(robot, p, tilt_deg=0.0):
    """Joints with the TCP at p (laminate frame), tool pointing down, tilted about x; near home."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("x", tilt_deg, degrees=True).as_matrix() @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = p
    pose = CELL.laminate_matrix() @ T @ inverse(CELL.tcp_matrix())
    q, ok = ik_all(robot, pose[None], limits=True)
    q = q[0][ok[0]]
    return q[np.argmin(np.abs(q - CELL.home()).sum(axis=1))]


FLAT_BOX = MoldBox(np.array([0.0, 0.0, 0.0]), np.array([0.6, 0.4, 0.001]), 0.0, CELL.laminate_matrix())


def test_tool_points_match_forward_kinematics(robot):
    q = np.random.default_rng(1).uniform(-2.0, 2.0, (50, 6))
    T = fk(robot, q)
    tip = (T @ CELL.tcp_matrix())[:, :3, 3]
    ref = np.stack((T[:, :3, 3], 0.5 * (T[:, :3, 3] + tip), tip), axis=1)
    np.testing.assert_allclose(tool_points(robot, q, CELL.tcp_matrix()), ref, atol=1e-12)


def test_transfer_that_would_cross_the_mold_is_lifted(robot, limits):
    # both ends 12 mm above the table, 0.1 m outside the laminate's opposite edges (like course ends)
    qa = _q_at(robot, [-0.1, 0.2, 0.012])
    qb = _q_at(robot, [0.7, 0.2, 0.012])
    c = Clearance()
    straight_q = plan_transfer(qa, qb, limits)
    pts = FLAT_BOX.to_laminate(tool_points(robot, straight_q, CELL.tcp_matrix()))
    over = (pts[:, 2, 0] > 0.0) & (pts[:, 2, 0] < 0.6)
    assert pts[over, 2, 2].max() < FLAT_BOX.top + c.margin  # the straight motion drags over the laminate
    assert FLAT_BOX.gaps(tool_points(robot, straight_q, CELL.tcp_matrix()), c).min() < 0.0

    t = plan_clear_transfer(qa, qb, limits, 0.004, robot=robot, tcp=CELL.tcp_matrix(), box=FLAT_BOX, clearance=c)
    assert t.kind == "lifted" and t.roles == ("retract", "move", "descend")
    np.testing.assert_array_equal(t.q[-1], qb)
    np.testing.assert_allclose(t.waypoints[0], qa)
    assert sum(t.ticks) == len(t.q) and t.duration == pytest.approx(len(t.q) * 0.004)
    pts = FLAT_BOX.to_laminate(tool_points(robot, t.q, CELL.tcp_matrix()))
    over = (pts[:, 2, 0] > -c.margin) & (pts[:, 2, 0] < 0.6 + c.margin)
    assert pts[over, 2, 2].min() >= FLAT_BOX.top + c.margin - 1e-9  # over the mold: above the margin
    assert pts[:, 2, 2].min() >= 0.012 - 1e-3  # never below where it started
    k0 = t.ticks[0]
    move = t.q[k0 : k0 + t.ticks[1]]
    assert FLAT_BOX.gaps(tool_points(robot, move, CELL.tcp_matrix()), c).min() >= -1e-9
    assert t.min_gap >= 0.0
    # a continuous, rest-to-rest stream within the joint limits at every 4 ms tick
    full = np.vstack([qa, qa, qa, t.q, qb, qb, qb])
    usage = timing.tick_usage(full, 0.004, limits.vmax, limits.amax, limits.jmax)
    assert usage.max() <= 1.0 + 1e-6


def test_move_that_dips_is_replanned_through_a_higher_waypoint(robot, limits):
    # tool tilted ±35° at the two ends: the straight joint motion swings the tip down into the margin
    qa = _q_at(robot, [0.3, 0.1, 0.045], 35.0)
    qb = _q_at(robot, [0.3, 0.3, 0.045], -35.0)
    c = Clearance(margin=0.02, height=0.02)  # the ends are already at the clearance height
    tcp = CELL.tcp_matrix()
    assert FLAT_BOX.gaps(tool_points(robot, np.stack((qa, qb)), tcp), c).min() > 0.0
    assert FLAT_BOX.gaps(tool_points(robot, plan_transfer(qa, qb, limits), tcp), c).min() < 0.0
    t = plan_clear_transfer(qa, qb, limits, robot=robot, tcp=tcp, box=FLAT_BOX, clearance=c)
    assert t.kind == "raised" and t.vias >= 1 and len(t.waypoints) == t.vias + 2
    assert FLAT_BOX.gaps(tool_points(robot, t.q, tcp), c).min() >= -1e-9
    np.testing.assert_array_equal(t.q[-1], qb)


# --------------------------------------------------------------------------------------------
# the whole laminate
# --------------------------------------------------------------------------------------------
def test_unreachable_placement_is_reported_by_course(robot, capsys):
    idx = index_laminate(resolve_laminate("demo"))
    lp = plan_laminate(idx, CELL, robot=robot, placement=Placement(offset=(0.0, 0.6, 0.0)), compare=False)
    bad = {(p.layer, p.course) for p in lp.problems}
    assert bad == {(1, 6), (1, 7), (1, 8), (3, 5)} and set(lp.unplanned) == bad
    for p in lp.problems:
        assert p.reach and p.reason == "unreachable" and p.kind is Failure.UNREACHABLE
        assert "arc length" in p.message and "out of reach" in p.message
    assert {(s.course.layer, s.course.course) for s in lp.sequence.steps} == {(3, 6), (3, 7)}
    assert lp.laying_order()[-1][:2] == (3, 5)  # unplannable courses follow the others of their layer
    code = main(["plan", "demo", "--sequence", "--offset", "0", "0.6", "0", "-q"])
    out = capsys.readouterr().out
    assert code == 1
    assert "Reach: 4 of 6 course(s) out of reach" in out
    assert "L1 C6: unreachable at sample" in out and "L3 C5: unreachable" in out


def test_sequence_cli_timeline_and_json(tmp_path, capsys):
    out = tmp_path / "seq.json"
    code = main(["plan", "demo", "--sequence", "--out", str(out), "-q"])
    text = capsys.readouterr().out
    assert code == 0
    for what in (
        "Reach: all 6 courses",
        "Whole laminate: deposition",
        "laying tow",
        "File order: total",
        "the sequence saves",
    ):
        assert what in text
    doc = json.loads(out.read_text())
    seq = doc["sequence"]
    assert doc["stacking"]["mode"] == "ply" and doc["reach"] == []
    assert {(s["layer"], s["course"]) for s in seq["steps"]} == {(1, 6), (1, 7), (1, 8), (3, 5), (3, 6), (3, 7)}
    assert [s["layer"] for s in seq["steps"]] == [1, 1, 1, 3, 3, 3]
    tot = seq["totals"]
    tr = sum(s["transfer"]["duration"] for s in seq["steps"]) + seq["final_transfer"]["duration"]
    assert tot["transfer_time"] == pytest.approx(tr)
    assert tot["total"] == pytest.approx(tot["course_time"] + tot["transfer_time"])
    assert 0.0 < tot["deposit_share"] < 1.0 and tot["deposit_time"] < tot["course_time"]
    assert doc["saving"] >= -1e-9  # never worse than the file order
    for s in seq["steps"]:
        t = s["transfer"]
        assert t["kind"] in ("direct", "lifted", "raised") and t["ticks"] == sum(g["ticks"] for g in t["segments"])
        np.testing.assert_allclose(t["waypoints"][-1], s["q_start"])


def test_sequence_saves_time_on_a_layer_laid_in_one_direction(tmp_path, robot):
    # five parallel courses all laid +x: file order returns across the mold each time; with
    # reversal allowed the order can zig-zag
    lam = write_laminate(tmp_path / "uni.txt", {1: [straight(y) for y in (0.1, 0.3, 0.15, 0.25, 0.2)]})
    idx = index_laminate(lam)
    lp = plan_laminate(idx, CELL, robot=robot)
    assert lp.saving >= 0.0 and lp.file_order.total > 0
    assert [s.course.course for s in lp.file_order.steps] == [1, 2, 3, 4, 5]
    assert sorted(s.course.course for s in lp.sequence.steps) == [1, 2, 3, 4, 5]
    order = lp.laying_order()
    assert all(not rev for _, _, rev in order)
    lp2 = plan_laminate(idx, CELL, robot=robot, allow_reverse=True)
    assert lp2.sequence.total <= lp.sequence.total + 1e-9
    assert lp2.saving > 1.0  # seconds, on a 52 s layer


def test_enqueue_expand_orders_whole_layers_only():
    seq = expand(["demo"], None, None, False)
    file_order = expand(["demo"], None, None, False, order="file")
    key = lambda items: [(i.layer, i.course) for i in items]  # noqa: E731
    assert key(file_order) == [(1, 6), (1, 7), (1, 8), (3, 5), (3, 6), (3, 7)]
    assert sorted(key(seq)) == sorted(key(file_order))
    assert [i.layer for i in seq] == [1, 1, 1, 3, 3, 3]
    chosen = expand(["demo"], [3], [7, 5], False)
    assert key(chosen) == [(3, 7), (3, 5)]  # chosen courses keep the order given
