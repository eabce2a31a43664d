"""Jerk-limited transfers, stops and path-consistent stops (layla_planner.transfer)."""

from __future__ import annotations

import numpy as np
import pytest

from layla_planner.cell import TransferConfig, default_cell
from layla_planner.kinematics import fk
from layla_planner.laminate import read_course
from layla_planner.planner import plan_course
from layla_planner.timing import tick_usage
from layla_planner.trajectory import DEPOSIT
from layla_planner.transfer import (
    TransferError,
    plan_path_stop,
    plan_stop,
    plan_transfer,
    path_stop_bounds,
    tick_state,
    transfer_limits,
)

CELL = default_cell()
ROBOT = CELL.robot_model()
LIM = transfer_limits(ROBOT, CELL.transfer)
DT = 0.004
HOME = CELL.home()
TCP = CELL.tcp_matrix()
RATE_TOL = 1e-6  # ruckig samples reach their bounds to ~1e-9


def usage_max(q: np.ndarray, limits=LIM) -> np.ndarray:
    """Peak share (3,) of the velocity/acceleration/jerk limits, at rest before and after q."""
    return tick_usage(q, DT, *limits).max(axis=(1, 2))


def robot_limits():
    return ROBOT.vel_max, ROBOT.acc_max, ROBOT.jerk_max


def random_configs(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo, hi = ROBOT.lower, ROBOT.upper
    margin = 0.1 * (hi - lo)
    return rng.uniform(lo + margin, hi - margin, (n, 6))


@pytest.fixture(scope="module")
def course():
    """Layer 1 course 1 of the shipped simplePath laminate, planned for the default cell."""
    c = read_course("layla_planner/data/laminates/simplePath.txt", 1, 1)
    return plan_course(c, CELL, ROBOT).trajectory


def tcp_points(q: np.ndarray) -> np.ndarray:
    return (fk(ROBOT, q) @ TCP)[:, :3, 3]


def polyline_distance(p: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance (m) of points p (m, 3) to the polyline through line (n, 3)."""
    a, b = line[:-1], line[1:]
    ab = b - a
    L = np.einsum("ij,ij->i", ab, ab)
    L[L == 0.0] = 1.0
    t = np.clip(np.einsum("mij,ij->mi", p[:, None, :] - a, ab) / L, 0.0, 1.0)
    c = a + t[..., None] * ab
    return np.linalg.norm(p[:, None, :] - c, axis=-1).min(axis=1)


# --- limits ---------------------------------------------------------------------------------


def test_transfer_limits_scale_and_cap():
    vmax, amax, jmax = transfer_limits(ROBOT, TransferConfig(velocity_scale=0.25, acc_max=5.0, jerk_max=10.0))
    np.testing.assert_allclose(vmax, 0.25 * ROBOT.vel_max)
    np.testing.assert_allclose(amax, np.minimum(5.0, ROBOT.acc_max))  # capped by the robot (2 rad/s²)
    np.testing.assert_allclose(jmax, 10.0)
    assert np.all(amax == 2.0)
    with pytest.raises(TransferError):
        transfer_limits(ROBOT, TransferConfig(velocity_scale=1.5))


def test_tick_state_exact_on_cubic():
    t = np.arange(10) * DT
    c = np.array([0.3, -0.2, 1.5, 7.0])  # p0, v0, a0, j
    p = c[0] + c[1] * t + c[2] * t**2 / 2 + c[3] * t**3 / 6
    q, v, a = tick_state(p[:, None], DT)
    T = t[-1]
    assert q[0] == pytest.approx(p[-1])
    assert v[0] == pytest.approx(c[1] + c[2] * T + c[3] * T**2 / 2, rel=1e-9)
    assert a[0] == pytest.approx(c[2] + c[3] * T, rel=1e-9)
    q, v, a = tick_state(np.array([[1.0, 2.0]]), DT)  # one sample: at rest
    assert np.all(v == 0) and np.all(a == 0)


# --- transfers ------------------------------------------------------------------------------


def check_line(q0, q1, Q):
    d = q1 - q0
    lam = (Q - q0) @ d / (d @ d)
    assert np.abs(Q - q0 - lam[:, None] * d).max() < 1e-6, "left the straight joint-space line"
    assert np.all(np.diff(lam) >= -1e-12), "went back along the line"
    assert 0.0 <= lam.min() and lam.max() <= 1.0 + 1e-12


def test_transfer_home_to_course_start(course):
    q0, q1 = HOME, course.q_array()[0]
    Q = plan_transfer(q0, q1, LIM, DT, robot=ROBOT)
    assert Q.shape[1] == 6 and len(Q) > 10
    assert np.array_equal(Q[-1], q1), "last command must be the target exactly"
    # starts next to q0: the first 4 ms of a jerk-limited start from rest move ≤ j·dt³/6
    assert np.all(np.abs(Q[0] - q0) <= LIM.jmax * DT**3 / 6 + 1e-12)
    assert np.all(usage_max(np.vstack([q0, Q])) <= 1.0 + RATE_TOL)
    # the scaled velocity limit is really reached (time-optimal), not just respected
    assert usage_max(np.vstack([q0, Q]))[0] > 0.99
    check_line(q0, q1, Q)
    # joints arrive together: every moving joint is still moving in the last ticks
    moving = np.abs(q1 - q0) > 1e-3
    still = np.abs(Q[-3] - q1) > 0
    assert np.all(still[moving])


@pytest.mark.parametrize("seed", range(4))
def test_random_transfers_within_limits_and_straight(seed):
    qs = random_configs(6, seed)
    for q0, q1 in zip(qs[:-1], qs[1:]):
        Q = plan_transfer(q0, q1, LIM, DT, robot=ROBOT)
        assert np.array_equal(Q[-1], q1)
        assert np.all(usage_max(np.vstack([q0, Q])) <= 1.0 + RATE_TOL)
        check_line(q0, q1, Q)
        # time-optimal along the line: some joint reaches its limit of some kind
        assert usage_max(np.vstack([q0, Q])).max() > 0.99


def test_transfer_from_moving_state_continues_smoothly():
    q0, q1, q2 = random_configs(3, 11)
    Q = plan_transfer(q0, q1, LIM, DT)
    for k in (5, len(Q) // 3, len(Q) // 2):  # accelerating, cruising
        qk, vk, ak = tick_state(np.vstack([q0, Q[:k]]), DT)
        assert np.abs(vk).max() > 0
        Q2 = plan_transfer(qk, q2, LIM, DT, v0=vk, a0=ak, robot=ROBOT)
        assert np.array_equal(Q2[-1], q2)
        stream = np.vstack([q0, Q[:k], Q2])
        assert np.all(usage_max(stream) <= 1.0 + RATE_TOL), f"cut at tick {k}"
        # not on the line q_k → q2 (the state was moving elsewhere), but all joints arrive together
        moving = np.abs(q2 - qk) > 1e-3
        assert np.all((np.abs(Q2[-3] - q2) > 0)[moving])


def test_transfer_collinear_moving_state_stays_on_line():
    q0, q_far = random_configs(2, 5)
    q1 = q0 + 0.5 * (q_far - q0)
    Q = plan_transfer(q0, q1, LIM, DT)
    for k in (10, len(Q) // 4):
        qk, vk, ak = tick_state(np.vstack([q0, Q[:k]]), DT)
        Q2 = plan_transfer(qk, q_far, LIM, DT, v0=vk, a0=ak, robot=ROBOT)  # further along the line
        assert np.array_equal(Q2[-1], q_far)
        check_line(q0, q_far, np.vstack([Q[:k], Q2]))
        assert np.all(usage_max(np.vstack([q0, Q[:k], Q2])) <= 1.0 + RATE_TOL)


def test_transfer_errors_and_trivial_case():
    q0 = HOME
    bad = HOME.copy()
    bad[2] = ROBOT.upper[2] + 0.01
    with pytest.raises(TransferError, match="A3"):
        plan_transfer(q0, bad, LIM, DT, robot=ROBOT)
    with pytest.raises(TransferError):
        plan_transfer(q0, np.full(6, np.nan), LIM, DT)
    with pytest.raises(TransferError):
        plan_transfer(q0, HOME, (LIM.vmax, -1.0, LIM.jmax), DT)
    with pytest.raises(TransferError):
        plan_transfer(q0[:5], HOME, LIM, DT)
    same = plan_transfer(q0, q0, LIM, DT)
    assert same.shape == (1, 6) and np.array_equal(same[0], q0)


def test_transfer_overshoot_past_limit_is_refused():
    # moving fast towards the A1 upper limit while asked to stop right next to it
    q1 = HOME.copy()
    q1[0] = ROBOT.upper[0] - 1e-3
    q0 = q1.copy()
    q0[0] -= 0.01
    v0 = np.zeros(6)
    v0[0] = LIM.vmax[0]
    with pytest.raises(TransferError, match="A1 position limit"):
        plan_transfer(q0, q1, LIM, DT, v0=v0, robot=ROBOT)


# --- stops ----------------------------------------------------------------------------------


def stop_ticks_expected(v: np.ndarray, amax: np.ndarray, jmax: np.ndarray) -> int:
    """Ticks of a time-optimal stop from speed |v| with zero acceleration (per joint, max)."""
    v = np.abs(v)
    T = np.where(v >= amax**2 / jmax, v / amax + amax / jmax, 2.0 * np.sqrt(v / jmax))
    return int(np.ceil(T.max() / DT - 1e-9))


def test_plan_stop_from_cruise_is_minimal_and_within_limits():
    q0, q1 = random_configs(2, 3)
    Q = plan_transfer(q0, q1, LIM, DT)
    k = len(Q) // 2  # cruising: a = 0
    qk, vk, ak = tick_state(np.vstack([q0, Q[:k]]), DT)
    assert np.abs(ak).max() < 1e-6
    S = plan_stop(qk, vk, ak, LIM, DT)
    stream = np.vstack([q0, Q[:k], S])
    assert np.all(usage_max(stream) <= 1.0 + RATE_TOL)
    assert abs(len(S) - stop_ticks_expected(vk, LIM.amax, LIM.jmax)) <= 1
    # ends at rest: the last step is negligible, and the stop is shorter than the transfer's rest
    assert np.abs(S[-1] - S[-2]).max() < 1e-8
    assert len(S) < len(Q) - k


def test_plan_stop_while_accelerating_and_at_rest():
    q0, q1 = random_configs(2, 4)
    Q = plan_transfer(q0, q1, LIM, DT)
    k = 20
    qk, vk, ak = tick_state(np.vstack([q0, Q[:k]]), DT)
    assert np.abs(ak).max() > 0.1
    S = plan_stop(qk, vk, ak, LIM, DT)
    assert np.all(usage_max(np.vstack([q0, Q[:k], S])) <= 1.0 + RATE_TOL)
    rest = plan_stop(q0, np.zeros(6), np.zeros(6), LIM, DT)
    assert rest.shape == (1, 6) and np.array_equal(rest[0], q0)


# --- path-consistent stop -------------------------------------------------------------------


def synthetic_path(v: float = 0.1, L: float = 0.6):
    """Smooth curved joint path q(s) (analytic) sampled at constant speed v: (q, s, q_of_s)."""
    q_c = np.radians([60.0, -80.0, 100.0, 5.0, 70.0, -60.0])
    amp = np.array([0.4, 0.15, -0.2, 0.3, 0.25, -0.5])
    freq = np.array([2.0, 3.0, 1.5, 4.0, 2.5, 3.5])

    def q_of_s(s):
        s = np.asarray(s, float)[:, None]
        return q_c + amp * np.sin(freq * s) + 0.05 * s**2

    s = np.arange(0.0, L, v * DT)
    return q_of_s(s), s, q_of_s


def test_path_stop_synthetic_on_path_and_monotone():
    q, s, q_of_s = synthetic_path()
    assert np.diff(s).max() <= 0.5e-3
    k = len(s) // 2
    A, J = 0.5, 5.0
    q_stop, s_stop = plan_path_stop(q, s, k, DT, A, J)
    assert len(q_stop) == len(s_stop) >= 2
    # interpolation of q over s from the ticks: error against the exact path
    err = np.abs(q_stop - q_of_s(s_stop)).max()
    assert err < 1e-9, f"interpolation error {err:.2e} rad"
    # path speed decreases monotonically from the course speed to rest
    sp = np.diff(np.concatenate([[s[k]], s_stop])) / DT
    assert sp[0] == pytest.approx(0.1, rel=1e-3)
    assert np.all(np.diff(sp) <= 1e-12)
    assert 0 <= sp[-1] <= J * DT**2 and s_stop[-1] > s[k]  # last step: v = J·τ²/2, τ ≤ dt
    # the stop takes about as long as the bounds allow: v/A + A/J
    assert len(s_stop) == pytest.approx((0.1 / A + A / J) / DT, abs=2)
    d = polyline_distance(tcp_points(q_stop), tcp_points(q))
    assert d.max() < 0.05e-3


def test_path_stop_on_planned_course(course):
    q, s = course.q_array(), course.s_array()
    phase = course.phase_array()
    A, J = path_stop_bounds(q, s, ROBOT, DT)
    assert 0 < A <= 1.0 and 0 < J <= 10.0
    line = tcp_points(q)
    dep = np.flatnonzero(phase == DEPOSIT)
    k_ramp = int(np.flatnonzero(np.diff(s) / DT > 0.05)[0]) + 1  # accelerating in the approach
    _, v_ramp, a_ramp = tick_state(s[k_ramp - 3 : k_ramp + 1], DT)
    assert 0.03 < v_ramp < 0.08 and a_ramp > 0.05
    for k in (dep[5], dep[len(dep) // 2], dep[-1], k_ramp, len(s) - 40):
        q_stop, s_stop = plan_path_stop(q, s, int(k), DT, A, J)
        stream = np.vstack([q[: k + 1], q_stop])
        u = usage_max(stream, robot_limits())
        assert np.all(u <= 1.0 + RATE_TOL), f"stop at tick {k} exceeds a limit: {u}"
        d = polyline_distance(tcp_points(q_stop), line)
        assert d.max() < 0.05e-3, f"stop at tick {k} leaves the path by {d.max() * 1e3:.4f} mm"
        assert s[k] <= s_stop[0] and s_stop[-1] <= s[-1]
        assert np.all(np.diff(s_stop) >= -1e-12)
        assert np.abs(stream[-1] - stream[-2]).max() < 1e-7, "not at rest at the end"
        if phase[k] == DEPOSIT:
            sp = np.diff(np.concatenate([[s[k]], s_stop])) / DT
            assert np.all(np.diff(sp) <= 1e-9), "deceleration is not monotone"
            assert len(s_stop) < 0.5 * (len(s) - k) or k == dep[-1]


def test_path_stop_past_the_end_follows_the_planned_retract(course):
    q, s = course.q_array(), course.s_array()
    A, J = path_stop_bounds(q, s, ROBOT, DT)
    n = len(s)
    # late in the retract ramp: the planned course reaches rest sooner than a stop would
    # (and with tiny bounds the stop would have to back up, braking less than it already is)
    for k, bounds in ((n - 15, (A, J)), (n - 15, (1e-3, 1e-2)), (n - 200, (1e-3, 1e-2))):
        q_stop, s_stop = plan_path_stop(q, s, k, DT, *bounds)
        assert np.array_equal(q_stop, q[k + 1 :]) and np.array_equal(s_stop, s[k + 1 :])
    # in the middle of the deposit with bounds too weak to stop before the end: also the tail
    k = int(np.flatnonzero(course.phase_array() == DEPOSIT)[-1]) - 50
    q_stop, s_stop = plan_path_stop(q, s, k, DT, 0.01, 0.1)
    assert np.array_equal(q_stop, q[k + 1 :])
    q_last, s_last = plan_path_stop(q, s, len(s) - 1, DT, 0.1, 1.0)
    assert q_last.shape == (1, 6) and s_last[0] == s[-1]


def test_path_stop_errors():
    q, s, _ = synthetic_path(L=0.05)
    with pytest.raises(TransferError):
        plan_path_stop(q, s, len(s), DT, 0.5, 5.0)
    with pytest.raises(TransferError):
        plan_path_stop(q, s, 3, DT, 0.0, 5.0)
    s_bad = s.copy()
    s_bad[10] = s_bad[9] - 1e-3
    with pytest.raises(TransferError, match="non-decreasing"):
        plan_path_stop(q, s_bad, 20, DT, 0.5, 5.0)


def test_rejoin_after_a_hold_starts_from_rest_and_meets_the_plan():
    """The robot held at tick h of a course: the ramp starts from rest there, stays on the
    course's path, ends exactly on a later planned tick with its speed, and the commands from
    the hold through the rest of the course are within the limits."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from oracle import fd_usage

    from layla_planner.transfer import joint_arc, path_stop_bounds, plan_rejoin
    from layla_planner.cell import default_cell
    from layla_planner.laminate import index_laminate
    from layla_planner.placement import course_as_laid
    from layla_planner.planner import plan_course
    from layla_tools.localcell import DEMO

    cell = default_cell()
    robot = cell.robot_model()
    t = plan_course(course_as_laid(index_laminate(DEMO), 3, 7, cell), cell, robot).trajectory
    q = t.q_array()
    u = joint_arc(q)
    A, J = path_stop_bounds(q, u, robot)
    for h in (60, len(q) // 2, len(q) - 80):
        qr, j = plan_rejoin(q, h, 0.004, A, J)
        assert h < j < len(q) and np.array_equal(qr[-1], q[j])
        full = np.concatenate((qr, q[j + 1 :]))
        use = fd_usage(
            full, 0.004, robot.vel_max, robot.acc_max, robot.jerk_max, history=np.repeat(q[h][None], 3, axis=0)
        )
        assert use.within(1e-6), str(use)
        ur = joint_arc(np.concatenate((q[h : h + 1], qr))) + u[h]
        assert np.all(np.diff(ur) >= -1e-12) and ur[-1] == pytest.approx(u[j], abs=1e-9)
        # on the path: each ramp sample within 1e-6 rad of the planned ticks' polyline in joint space
        from layla_planner.verify import polyline_distance

        d = polyline_distance(np.c_[qr[:, :3]], q[max(h - 2, 0) : j + 2, :3])
        assert d.max() < 1e-6


def test_rejoin_works_anywhere_on_a_transfer_that_clears_the_mold():
    """A hold anywhere along a transfer with retract / vias / descend (rest at each knot): the
    daemon's rejoin (prepare.rejoin: bounds, ramp, and its own safety check) always finds one,
    meeting the plan before or at the next knot."""
    from layla_daemon import prepare
    from layla_tools.localcell import DEMO
    from layla_planner.transfer import transfer_limits
    from layla_planner.cell import default_cell
    from layla_planner.laminate import index_laminate
    from layla_planner.placement import MoldBox, Placement, course_as_laid
    from layla_planner.planner import plan_course

    cell = default_cell()
    robot = cell.robot_model()
    spec = prepare.robot_spec(robot)
    idx = index_laminate(DEMO)
    box = MoldBox.from_index(idx, cell, Placement())
    home = cell.home()
    t = plan_course(course_as_laid(idx, 3, 5, cell), cell, robot).trajectory
    tr, _ = prepare.course_transfer(
        spec,
        transfer_limits(robot, cell.transfer),
        0.004,
        home,
        t.q_array(),
        t.s_array(),
        box,
        cell.tcp_matrix(),
        np.repeat(home[None], 3, 0),
        home,
        np.inf,
    )
    for h in range(3, len(tr) - 2, 7):
        qr, j = prepare.rejoin(spec, 0.004, tr, h, home, np.inf)
        assert h < j < len(tr) and np.array_equal(qr[-1], tr[j])
