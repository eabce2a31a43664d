"""Quality bar of planned trajectories, measured by forward kinematics of the 4 ms samples.

A course either passes every check (speed, path, tool orientation, limits, laser) or fails to
plan with a PlanningError that names the course and the reason.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import pickle

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial import cKDTree

from layla_planner.cell import default_cell
from layla_planner.geometry import build_tool_path, tcp_frames
from layla_planner.fitting import fit_centerline
from layla_planner.kinematics import fk
from layla_planner.laminate import index_laminate, read_course
from layla_planner.pathsearch import REACH_FAILURES, Failure, PlanningError
from layla_planner.planner import PlanOptions, plan_course
from layla_planner.trajectory import DEPOSIT, decode, encode, read_csv, write_csv
from layla_planner.verify import Verification, verify

import synthetic

LAMINATES = Path(str(resources.files("layla_planner") / "data" / "laminates"))
CELL = default_cell()
ROBOT = CELL.robot_model()
DEG = np.pi / 180


#: Largest relative error of the deposit TCP speed (FK chord speed between neighbouring 4 ms
#: deposit ticks vs the planned laydown speed) on clean input. Measured: ≤ 1.02e-6 on every
#: clean course here (the noisy 0.1 mm synthetic course; the shipped ones ≤ 6.5e-7).
SPEED_ERR_MAX = 1.5e-6
#: The same on the shipped design output the fit has to smooth (staircase ±45° plies, up to
#: 0.49 mm off the waypoints); measured per laminate (maximum over its planned courses):
SHIPPED_SPEED_ERR = {
    "complexPath.txt": 1.5e-4,  # 1.078e-4 (L1 C43)
    "ExampleRik2.txt": 2.0e-4,  # 1.464e-4 (L5 C62)
    "ExampleRik3.txt": 2.0e-5,  # 1.392e-5 (L1 C83)
    "ExampleRik4.txt": 1.5e-4,  # 1.078e-4 (L1 C43)
}
#: The FK polyline of the 4 ms ticks is a chord approximation of the planned curve: measured
#: waypoint distances agree with the fit's own figure within 0.21 µm on every course here (the
#: largest: the chord sag of the 4 ms polyline of a slowed ExampleRik3 course), and exceed the
#: fit's tolerance by at most 0.01 µm (m).
DEV_SLACK = 0.3e-6


@dataclass(frozen=True)
class FkMeasure:
    """A trajectory measured by forward kinematics here, with no verify/planner helper."""

    speed_err: float
    """Largest |chord speed − planned laydown speed| / planned over deposit tick pairs."""
    waypoint_dev: float
    """Largest distance of a given waypoint from the FK polyline of the deposit ticks, m."""


def fk_tcp(q: np.ndarray) -> np.ndarray:
    """TCP positions (n, 3) in the laminate frame, m, of joint samples q (n, 6)."""
    return (np.linalg.inv(CELL.laminate_matrix()) @ fk(ROBOT, q) @ CELL.tcp_matrix())[:, :3, 3]


def distance_to_polyline(pts: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance (m,) of each point from the polyline ``line`` (n, 3): nearest vertex (k-d tree),
    then the nearer of the two segments at that vertex."""
    _, k = cKDTree(line).query(pts)
    best = np.full(len(pts), np.inf)
    for first in (k - 1, k):
        a = np.clip(first, 0, len(line) - 2)
        A, ab = line[a], line[a + 1] - line[a]
        t = np.clip(np.sum((pts - A) * ab, axis=1) / np.maximum(np.sum(ab * ab, axis=1), 1e-30), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(pts - (A + t[:, None] * ab), axis=1))
    return best


def fk_measure(traj, course) -> FkMeasure:
    p = fk_tcp(traj.q_array())
    dep = traj.phase_array() == DEPOSIT
    both = dep[1:] & dep[:-1]
    chord_speed = np.linalg.norm(np.diff(p, axis=0), axis=1)[both] / traj.dt
    v = traj.info.laydown_speed
    idx = np.flatnonzero(dep)
    path = p[max(idx[0] - 1, 0) : idx[-1] + 2]  # the deposit ends between ticks: one more each side
    pts = course.points[::-1] if traj.reversed else course.points
    return FkMeasure(float(np.abs(chord_speed - v).max() / v), float(distance_to_polyline(pts, path).max()))


def assert_quality(
    m: Verification, label: str, res=None, course=None, speed_err: float = SPEED_ERR_MAX
) -> FkMeasure | None:
    """The issue's quality bar; with ``res`` and ``course`` also measured by FK here: the deposit
    speed's largest relative error ≤ ``speed_err`` and every waypoint within the fit's tolerance."""
    assert m.speed_within_05pct == 1.0, f"{label}: only {m.speed_within_05pct:.4f} of deposit ticks within ±0.5 %"
    assert m.path_max_dev <= 0.5e-3, f"{label}: waypoint {m.path_max_dev * 1e3:.3f} mm from the path"
    assert m.tool_x_max_angle <= 1.0 * DEG, f"{label}: tool x {np.degrees(m.tool_x_max_angle):.3f}° off −tangent"
    assert max(m.limit_usage) <= 1.0 + 1e-9, f"{label}: limit usage {m.limit_usage}"
    assert m.laser_matches_deposit, f"{label}: laser not on exactly during deposit"
    assert m.deposit_ticks >= 1
    if res is None:
        return None
    f = fk_measure(res.trajectory, course)
    assert f.speed_err <= speed_err, f"{label}: deposit speed off by {100 * f.speed_err:.5f} % (FK)"
    assert f.waypoint_dev <= CELL.process.max_fit_deviation, (
        f"{label}: a waypoint {f.waypoint_dev * 1e3:.5f} mm from the FK path"
    )
    assert abs(f.waypoint_dev - res.trajectory.info.fit_max_dev) <= DEV_SLACK, (
        f"{label}: FK deviation {f.waypoint_dev * 1e3:.5f} mm, the planner says {res.trajectory.info.fit_max_dev * 1e3:.5f} mm"
    )
    return f


def plan_and_verify(course, **opts):
    res = plan_course(course, CELL, ROBOT, PlanOptions(**opts))
    return res, verify(res.trajectory, course, CELL, ROBOT)


# --- the reference courses --------------------------------------------------------------


@pytest.mark.parametrize("name", ["simplePath.txt", "circularPath.txt"])
def test_reference_courses_at_full_speed(name):
    course = read_course(LAMINATES / name, 1, 1)
    res, m = plan_and_verify(course)
    # measured: speed error 7.7e-8 (simplePath), 4.2e-7 (circularPath)
    f = assert_quality(m, name, res, course, speed_err=6e-7)
    info = res.trajectory.info
    assert info.laydown_speed == pytest.approx(0.1)  # both are gentle enough for 0.1 m/s
    assert info.speed_limited_by == ""
    assert m.laydown_speed == pytest.approx(0.1, rel=1e-3)  # FK-measured, not the planner's claim
    # clean input: the 0.15 mm target, by FK (measured 0.14991 mm simplePath, 0.12712 mm circularPath)
    assert f.waypoint_dev <= 0.15e-3 + DEV_SLACK


def test_s_course_length_and_duration():
    course = read_course(LAMINATES / "simplePath.txt", 1, 1)
    res, m = plan_and_verify(course)
    assert res.path.length == pytest.approx(0.652, abs=0.002)  # data README: 0.652 m
    dep_time = m.deposit_ticks * 0.004
    assert dep_time == pytest.approx(res.path.length / 0.1, abs=0.01)
    # tool frames are orthonormal and right-handed at every tick; tool z points into the mold
    T = fk(ROBOT, res.trajectory.q_array()) @ CELL.tcp_matrix()
    R = T[:, :3, :3]
    assert np.allclose(np.einsum("kji,kjl->kil", R, R), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)
    z_lam = (np.linalg.inv(CELL.laminate_matrix()[:3, :3]) @ R[:, :, 2].T).T
    assert z_lam[res.trajectory.phase_array() == DEPOSIT, 2].max() < -0.999


@pytest.mark.parametrize("name", ["simplePath.txt", "circularPath.txt"])
def test_speed_is_reached_before_the_tow_touches_and_held_after(name):
    """By FK of the 4 ms samples: the roller is on the (flat) mold — TCP height 0 within 1 nm —
    for at least the 30 mm extension before the tow touches and after it is cut, and the TCP
    moves at the laydown speed on all of it; the trajectory starts and ends at rest."""
    course = read_course(LAMINATES / name, 1, 1)
    traj = plan_course(course, CELL, ROBOT).trajectory
    p = fk_tcp(traj.q_array())
    v = traj.info.laydown_speed
    chord = np.linalg.norm(np.diff(p, axis=0), axis=1)  # chord[k]: tick k → k+1, m
    dep = np.flatnonzero(traj.phase_array() == DEPOSIT)
    on = np.abs(p[:, 2]) <= 1e-9
    assert on[dep].all()
    # the run of on-mold ticks around the deposit
    first = dep[0] - np.argmin(on[dep[0] :: -1]) + 1 if not on[: dep[0]].all() else 0
    last = dep[-1] + np.argmin(on[dep[-1] :]) - 1 if not on[dep[-1] :].all() else len(p) - 1
    ext = CELL.process.extension_length
    # measured: 30.8 mm before and 31.2 mm after (simplePath), 30.8 / 31.2 mm (circularPath)
    assert chord[first : dep[0]].sum() >= ext, (
        f"on the mold {chord[first : dep[0]].sum() * 1e3:.2f} mm before the tow touches"
    )
    assert chord[dep[-1] : last].sum() >= ext, f"on the mold {chord[dep[-1] : last].sum() * 1e3:.2f} mm after the cut"
    speed = chord[first:last] / traj.dt
    # measured 7.7e-8 (simplePath), 4.2e-7 (circularPath)
    assert np.abs(speed - v).max() <= 6e-7 * v, f"{np.abs(speed - v).max() / v:.3e}"
    # rest to rest: the first and last 4 ms steps are tiny (measured 27 µm/s and ≤ 15 µm/s)
    assert chord[0] / traj.dt < 1e-4 and chord[-1] / traj.dt < 1e-4
    assert np.abs(np.diff(traj.q_array()[[0, 1]], axis=0)).max() < 1e-6


def test_requested_speed_too_high_is_reduced_to_the_largest_feasible_and_said():
    course = read_course(LAMINATES / "simplePath.txt", 1, 1)
    res, m = plan_and_verify(course, speed=1.5)
    info = res.trajectory.info
    assert info.requested_speed == 1.5
    assert 0.1 < info.laydown_speed < 1.5
    assert info.speed_limited_by.split()[0] in {"A1", "A2", "A3", "A4", "A5", "A6"}
    assert_quality(m, "simplePath @1.5 m/s", res, course)
    # the largest: at 2 % more speed some limit would be exceeded at constant speed
    usage = np.array([info.peak_vel_pct, info.peak_acc_pct, info.peak_jerk_pct]).max()
    assert usage >= 85.0
    laser = res.trajectory.laser_array()[res.trajectory.phase_array() == DEPOSIT]
    assert np.allclose(laser, info.laydown_speed / 1.5)  # constant line energy


def test_reverse_course_mirrors_the_direction():
    course = read_course(LAMINATES / "simplePath.txt", 1, 1)
    fwd, _ = plan_and_verify(course)
    rev, m = plan_and_verify(course, reverse=True)
    assert_quality(m, "reversed simplePath", rev, course)
    p_f = (fk(ROBOT, fwd.trajectory.q_array()) @ CELL.tcp_matrix())[:, :3, 3]
    p_r = (fk(ROBOT, rev.trajectory.q_array()) @ CELL.tcp_matrix())[:, :3, 3]
    dep_f = p_f[fwd.trajectory.phase_array() == DEPOSIT]
    dep_r = p_r[rev.trajectory.phase_array() == DEPOSIT]
    assert np.linalg.norm(dep_f[0] - dep_r[-1]) < 0.5e-3
    assert np.linalg.norm(dep_f[-1] - dep_r[0]) < 0.5e-3


# --- every course of every shipped laminate ---------------------------------------------

SHIPPED = sorted(p.name for p in LAMINATES.glob("*.txt"))


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_course_passes_or_fails_with_a_reason(name):
    idx = index_laminate(LAMINATES / name)
    planned = failed = 0
    for entry in idx.entries:
        course = idx.read(entry)
        label = f"{name} L{entry.layer} C{entry.course}"
        try:
            res, m = plan_and_verify(course)
        except PlanningError as e:
            msg = str(e)
            assert msg.startswith(f"layer {entry.layer} course {entry.course}: "), msg
            assert e.reason and len(msg) > len(e.reason) + 20, msg  # a reason with detail
            failed += 1
            continue
        assert_quality(m, label, res, course, speed_err=SHIPPED_SPEED_ERR.get(name, SPEED_ERR_MAX))
        planned += 1
    assert planned + failed == len(idx.entries)
    if name in ("simplePath.txt", "circularPath.txt"):
        assert failed == 0


def test_clean_layers_of_the_flat_laminate_plan_completely():
    """Layers 1 and 3 of ExampleAndreFlat are clean design output: every course of more than
    four waypoints plans (layers 2 and 4 are refused as an export defect, see test_defects),
    at the laydown speed and within the fit's tolerance by FK."""
    idx = index_laminate(LAMINATES / "ExampleAndreFlat.txt")
    planned = []
    for layer in (1, 3):
        for entry in idx.select(layer):
            if entry.n_points <= 4:
                continue
            course = idx.read(entry)
            res, m = plan_and_verify(course)  # raises PlanningError if it does not plan
            label = f"L{entry.layer} C{entry.course}"
            # measured: speed error ≤ 6.5e-7 (L1 C21); every waypoint within the fit's
            # tolerance (0.15 mm, or 3 σ of the waypoint noise) + 0.01 µm
            f = assert_quality(m, label, res, course)
            assert f.waypoint_dev <= res.fit.tolerance + DEV_SLACK, f"{label}: {f.waypoint_dev * 1e3:.5f} mm"
            info = res.trajectory.info  # the default 0.1 m/s, or less and said why
            assert info.laydown_speed == pytest.approx(0.1) or (info.laydown_speed < 0.1 and info.speed_limited_by), (
                label
            )
            planned.append((entry.layer, entry.course))
    assert len(planned) == 60  # 32 of layer 1 and 28 of layer 3 have more than four waypoints


def test_clean_course_turning_too_tightly_is_named_so_not_jagged():
    """Clean waypoints of an S-course whose own radius (≈ 78 mm) is below the 200 mm a tow can be
    steered: 'course turns too tightly', with the radius, the waypoint and its line — not 'too
    jagged' with advice to check the export for defects it does not have."""
    from layla_planner.defects import waypoint_radius

    x = np.linspace(0.15, 0.45, 40)
    pts = np.column_stack((x, 0.2 + 0.03 * np.sin(2 * np.pi * (x - 0.15) / 0.3), np.zeros_like(x)))
    course = synthetic.as_course(pts, source="tight.txt")
    with pytest.raises(PlanningError) as ei:
        plan_course(course, CELL, ROBOT)
    msg = str(ei.value)
    assert ei.value.reason == "course turns too tightly" and ei.value.kind is Failure.SHAPE, msg
    assert "radius of about 7" in msg and "line" in msg and "tight.txt" in msg and "layla check" not in msg
    # the measure itself: a clean arc's radius, a straight course's none
    assert waypoint_radius(synthetic.circle_arc(0.5, 0.6, 25))[0] == pytest.approx(0.5, rel=1e-6)
    assert waypoint_radius(np.column_stack((x, 0.1 + 0 * x, 0 * x)))[0] > 1e6


def test_jagged_course_is_rejected_with_the_waypoint_and_line():
    pts = synthetic.noisy(synthetic.uneven_sample(synthetic.s_course_with_inflection(), 60), 0.6e-3, seed=3)
    course = synthetic.as_course(pts, source="jagged.txt")
    with pytest.raises(PlanningError) as ei:
        plan_course(course, CELL, ROBOT)
    msg = str(ei.value)
    assert "too jagged" in msg and "waypoint" in msg and "jagged.txt" in msg and "line" in msg
    assert ei.value.kind is Failure.SHAPE
    # far beyond a millimetre: no advice to accept it, but to check the export
    assert "--max-deviation" not in msg and "layla check" in msg
    # … and it plans, smoothed, when the user accepts the deviation anyway
    res = plan_course(course, CELL, ROBOT, PlanOptions(max_deviation=10e-3))
    assert res.trajectory.info.fit_max_dev > 1e-3


# --- courses the planner has not seen ------------------------------------------------------

UNSEEN = {
    "variable stiffness <0|30>": lambda: synthetic.grid_crossings(synthetic.variable_stiffness()),
    "S-course with inflection": lambda: synthetic.grid_crossings(synthetic.s_course_with_inflection()),
    "curvature jump": lambda: synthetic.grid_crossings(synthetic.curvature_jump()),
    "noisy, uneven": lambda: synthetic.noisy(synthetic.uneven_sample(synthetic.s_course_with_inflection(), 60), 40e-6),
    "noisy 0.1 mm, grid crossings": lambda: synthetic.noisy(
        synthetic.grid_crossings(synthetic.variable_stiffness()), 100e-6, 3
    ),
    "3D over a bump": lambda: synthetic.grid_crossings(synthetic.dome_3d()),
    "two waypoints": lambda: np.array([[0.1, 0.1, 0.0], [0.4, 0.2, 0.0]]),
    "three waypoints": lambda: np.array([[0.1, 0.1, 0.0], [0.25, 0.16, 0.0], [0.4, 0.2, 0.0]]),
}


@pytest.mark.parametrize("label", list(UNSEEN))
def test_unseen_courses(label):
    course = synthetic.as_course(UNSEEN[label]())
    res, m = plan_and_verify(course)
    f = assert_quality(m, label, res, course)
    # 0.15 mm on clean input, 3 σ of the noise we added (σ = 0.1 mm) on the noisy one; measured
    # 0.1492..0.14989 mm on the clean ones, 0.2468 mm on the 0.1 mm noisy one
    bound = 3 * 100e-6 if label == "noisy 0.1 mm, grid crossings" else 0.15e-3
    assert f.waypoint_dev <= bound + DEV_SLACK, f"{label}: {f.waypoint_dev * 1e3:.5f} mm"
    assert res.trajectory.info.laydown_speed >= 0.05, res.trajectory.info.speed_limited_by


def test_curvature_jump_is_smoothed_not_followed():
    pts = synthetic.grid_crossings(synthetic.curvature_jump())
    res = plan_course(synthetic.as_course(pts), CELL, ROBOT)
    assert res.fit.max_dev <= 0.5e-3
    # the planned curvature never exceeds the arc's 2 m⁻¹ by much
    s = np.linspace(0.0, res.path.length, 2000)
    assert np.linalg.norm(res.path.position(s, 2), axis=1).max() < 3.0


def test_unreachable_course_names_course_sample_and_why():
    far = synthetic.as_course(
        np.array([[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [0.4, 0.0, 0.0]]) + [0.0, 0.0, 2.5], layer=2, course=7
    )  # 2.5 m above the table
    with pytest.raises(PlanningError) as ei:
        plan_course(far, CELL, ROBOT)
    msg = str(ei.value)
    assert msg.startswith("layer 2 course 7: unreachable at sample")
    assert "arc length" in msg and ("out of reach" in msg or "joint limit" in msg)
    assert ei.value.kind is Failure.UNREACHABLE and ei.value.kind in REACH_FAILURES
    # the worker pool sends it back pickled: every field survives, the message is the same
    back = pickle.loads(pickle.dumps(ei.value))
    assert (back.kind, back.course, back.index, back.s, back.detail, str(back)) == (
        ei.value.kind,
        ei.value.course,
        ei.value.index,
        ei.value.s,
        ei.value.detail,
        msg,
    )
    # the message without the course's name is built from the fields, not cut from the text
    assert msg == f"{ei.value.course}: {ei.value.what}" and ei.value.what.startswith("unreachable" + ei.value.where)


def test_exact_mode_interpolates_the_waypoints():
    course = synthetic.as_course(synthetic.circle_arc())
    res, m = plan_and_verify(course, exact=True)
    assert_quality(m, "exact arc", res, course)
    fit = res.fit
    assert fit.method == "interpolation"
    assert np.abs(fit.spline(fit.u) - fit.points).max() < 1e-9


# --- messages and files -----------------------------------------------------------------


def test_trajectory_struct_and_csv_round_trip(tmp_path):
    course = read_course(LAMINATES / "circularPath.txt", 1, 1)
    traj = plan_course(course, CELL, ROBOT).trajectory
    back = decode(encode(traj))
    assert np.array_equal(back.q_array(), traj.q_array())
    assert back.info == traj.info
    # compact: the arrays as raw bytes (q, s, laser float64, phase uint8), no text; besides them
    # only the info's figures and words and the names (the source file's path is one: its length
    # is the checkout's) — as text the 4 ms samples alone would take 2–3× the bytes
    raw = traj.n * (6 * 8 + 8 + 8 + 1)
    names = len(traj.source) + len(traj.robot) + len(traj.cell)
    assert len(encode(traj)) <= raw + len(msgspec.msgpack.encode(traj.info)) + names + 256
    path = tmp_path / "c.csv"
    write_csv(traj, path)
    d = read_csv(path)
    assert np.array_equal(d["q"], traj.q_array())  # full precision survives the text file
    assert np.allclose(np.diff(d["t"]), 0.004)
    assert set(d["phase"]) == {"approach", "deposit", "retract"}
    with pytest.raises(msgspec.DecodeError):  # ValidationError is a DecodeError too
        decode(encode(traj)[:-10])


# --- property tests: frames ------------------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(
    amp=st.floats(0.0, 0.08),
    wl=st.floats(0.3, 1.2),
    phase=st.floats(0, 6.28),
    tilt=st.floats(-0.08, 0.08),
    yaw=st.floats(-1.5, 1.5),
)
def test_frames_property(amp, wl, phase, tilt, yaw):
    x = np.linspace(0.0, 0.4, 80)
    y = amp * np.sin(2 * np.pi * x / wl + phase)
    z = tilt * x
    c, s = np.cos(yaw), np.sin(yaw)
    pts = np.stack([0.1 + c * x - s * y, 0.2 + s * x + c * y, z], axis=1)
    fit = fit_centerline(pts)
    path = build_tool_path(fit)
    ss = np.linspace(path.s_start, path.s_end, 400)
    F = tcp_frames(path, ss)
    R = F[:, :3, :3]
    assert np.allclose(np.einsum("kji,kjl->kil", R, R), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert np.all(R[:, 2, 2] < -0.9)  # tool z into the mold, never flipped
    dep = (ss >= 0) & (ss <= path.length)
    t = path.position(ss[dep], 1)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    assert np.all(np.sum(-R[dep, :, 0] * t, axis=1) > np.cos(0.01 * DEG))  # x = −tangent
    # z is the laminate +z made orthogonal to the tangent (as upright as the tangent allows)
    up = np.array([0.0, 0.0, 1.0]) - t[:, 2:3] * t
    up /= np.linalg.norm(up, axis=1, keepdims=True)
    assert np.allclose(-R[dep, :, 2], up, atol=1e-6)
    # continuity: no frame jumps between neighbouring samples
    assert np.abs(np.diff(R, axis=0)).max() < 0.05


def test_given_surface_normals_orient_the_tool():
    """Six-column waypoints: on a mold tilted 8° about the travel direction, the tool's z
    follows −normal (not the laminate +z) and x stays −tangent."""
    tilt = np.radians(8.0)
    x = np.linspace(0.1, 0.45, 40)
    y = 0.2 + 0.01 * np.sin(6 * x)
    pts = np.stack([x, y * np.cos(tilt), y * np.sin(tilt) - 0.2 * np.sin(tilt)], axis=1)
    n = np.tile([0.0, -np.sin(tilt), np.cos(tilt)], (len(x), 1))
    course = synthetic.as_course(pts)
    course = msgspec.structs.replace(course, normals=n)
    res, m = plan_and_verify(course)
    assert_quality(m, "tilted mold with normals", res, course)
    T = np.linalg.inv(CELL.laminate_matrix()) @ fk(ROBOT, res.trajectory.q_array()) @ CELL.tcp_matrix()
    dep = res.trajectory.phase_array() == DEPOSIT
    z = T[dep, :3, 2]
    assert np.degrees(np.arccos(np.clip(-(z @ n[0]), -1, 1))).max() < 1.0
    # without the normals the tool would stand upright instead: 8° away
    res0 = plan_course(msgspec.structs.replace(course, normals=None), CELL, ROBOT)
    T0 = np.linalg.inv(CELL.laminate_matrix()) @ fk(ROBOT, res0.trajectory.q_array()) @ CELL.tcp_matrix()
    z0 = T0[res0.trajectory.phase_array() == DEPOSIT, :3, 2]
    assert np.degrees(np.arccos(np.clip(-(z0 @ n[0]), -1, 1))).min() > 5.0


def test_refit_speed_bound_is_the_whole_grids_limit():
    """A refit is skipped when a bound on a piece of its fine grid does not beat the current fit
    (planner._may_beat): the piece's joint values and stencils must be the whole grid's, so the
    bound is the grid's limit where the grid is limited and never below it elsewhere."""
    from layla_planner.pathsearch import follow
    from layla_planner.planner import FINE_SPACING, _may_beat, flange_poses
    from layla_planner.timing import max_constant_speed, path_derivatives
    from layla_planner.transforms import inverse

    res = plan_course(read_course(LAMINATES / "circularPath.txt", 1, 1), CELL, ROBOT)
    path, guide = res.path, res.joint_path
    frames = (CELL.laminate_matrix(), inverse(CELL.tcp_matrix()))
    s = np.linspace(path.s_start, path.s_end, int(np.ceil((path.s_end - path.s_start) / FINE_SPACING)) + 1)
    q = follow(ROBOT, flange_poses(path, s, *frames), s, guide)
    lim = max_constant_speed(s, *path_derivatives(s, q), ROBOT.vel_max, ROBOT.acc_max, ROBOT.jerk_max)
    assert not _may_beat(path, s, guide, ROBOT, frames, "c", lim.speed, lim.s)  # bound = limit there
    for where in (lim.s, path.s_start, 0.0, 0.5 * path.length, path.s_end):
        assert _may_beat(path, s, guide, ROBOT, frames, "c", lim.speed * (1 - 1e-12), where)


@pytest.mark.parametrize("k, shape", [(3, ()), (5, (6,)), (5, (3,)), (1, (2,))])
def test_interpolating_spline_is_scipys(k, shape):
    """The tool path's lean interpolation gives SciPy's make_interp_spline coefficients, bit for bit."""
    from scipy.interpolate import make_interp_spline

    from layla_planner.geometry import interpolating_spline

    rng = np.random.default_rng(k)
    x = np.cumsum(rng.uniform(1e-3, 2e-3, 400))
    y = rng.normal(size=(400, *shape))
    ours, theirs = interpolating_spline(x, y, k), make_interp_spline(x, y, k=k)
    assert np.array_equal(ours.t, theirs.t) and np.array_equal(ours.c, theirs.c) and ours.k == k
    with pytest.raises(ValueError):
        interpolating_spline(x[::-1], y, k)
