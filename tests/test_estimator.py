"""Joint state estimation from quantised RSI feedback, TCP speed (layla_daemon.estimator)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from scipy.interpolate import CubicSpline

from layla_planner.cell import default_cell
from layla_planner.laminate import read_course
from layla_planner.planner import plan_course
from layla_planner.trajectory import DEPOSIT
from layla_daemon.estimator import (
    JointEstimator,
    _forward_filter,
    quantisation_variance,
    smooth_record,
    tcp_speed,
    tcp_speeds,
    tcp_velocities,
)
from layla_planner.transfer import plan_transfer, transfer_limits

CELL = default_cell()
ROBOT = CELL.robot_model()
TCP = CELL.tcp_matrix()
DT = 0.004
WARMUP = 50  # ticks excluded from error statistics while the filter converges


def quantise(q: np.ndarray) -> np.ndarray:
    """What RSI reports: degrees rounded to 4 decimals, back in rad."""
    return np.radians(np.round(np.degrees(q), 4))


def rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e[WARMUP:] ** 2)))


def run(est: JointEstimator, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    out = []
    for zi in z:
        est.update(zi)
        out.append(est.state)
    return tuple(np.array(x) for x in zip(*out))


def naive(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Backward finite differences of the measurements (what a display would do without a filter)."""
    v = np.vstack([np.zeros((1, 6)), np.diff(z, axis=0) / DT])
    a = np.vstack([np.zeros((2, 6)), np.diff(z, 2, axis=0) / DT**2])
    return v, a


@pytest.fixture(scope="module")
def planned():
    """A planned course (constant 0.1 m/s deposit) and its exact time derivatives at the ticks."""
    c = read_course("layla_planner/data/laminates/simplePath.txt", 1, 1)
    traj = plan_course(c, CELL, ROBOT).trajectory
    q = traj.q_array()
    spl = CubicSpline(traj.t_array(), q)  # the ticks are exact IK of a C² time law: interpolate
    return traj, q, spl(traj.t_array(), 1), spl(traj.t_array(), 2)


@pytest.fixture(scope="module")
def sinusoid():
    t = np.arange(2500) * DT
    A = np.array([0.3, 0.2, 0.25, 0.5, 0.4, 0.6])
    w = np.array([1.0, 1.5, 2.0, 2.5, 3.0, 3.5])
    ph = np.linspace(0, 2, 6)
    q = A * np.sin(w * t[:, None] + ph)
    qd = A * w * np.cos(w * t[:, None] + ph)
    qdd = -A * w * w * np.sin(w * t[:, None] + ph)
    return q, qd, qdd


def test_quantisation_variance():
    step = np.radians(1e-4)
    assert quantisation_variance(1e-4) == pytest.approx(step**2 / 12)
    err = quantise(np.linspace(0, 1, 100001)) - np.linspace(0, 1, 100001)
    assert np.var(err) == pytest.approx(quantisation_variance(1e-4), rel=0.05)


def test_sinusoid_velocity_far_better_than_differences(sinusoid):
    q, qd, qdd = sinusoid
    z = quantise(q)
    est = JointEstimator(ROBOT)
    qe, qde, qdde = run(est, z)
    v_fd, a_fd = naive(z)
    assert rms(qde - qd) < 0.1 * rms(v_fd - qd)
    # this sinusoid's jerk (up to 26 rad/s³, always changing) exceeds what the model expects;
    # acceleration online is only somewhat better than the second difference
    assert rms(qdde - qdd) < 0.8 * rms(a_fd - qdd)
    assert rms(qe - q) < np.radians(1e-4)  # position within the reporting resolution
    assert est.steady  # switched to the constant gain


def test_planned_course_velocity_better_than_differences(planned):
    traj, q, qd, qdd = planned
    z = quantise(q)
    qe, qde, qdde = run(JointEstimator(ROBOT), z)
    v_fd, a_fd = naive(z)
    assert rms(qde - qd) < 0.5 * rms(v_fd - qd)
    assert rms(qdde - qdd) < 0.6 * rms(a_fd - qdd)
    # measured laydown speed on the deposit from the filter: within 1 % of 0.1 m/s
    dep = traj.phase_array() == DEPOSIT
    v = tcp_speeds(ROBOT, qe[dep], qde[dep], TCP)
    assert abs(v.mean() - 0.1) < 1e-4 and np.abs(v - 0.1).max() < 1e-3


def test_steady_state_gain_matches_full_filter(planned):
    _, q, _, _ = planned
    z = quantise(q[:600])
    full = run(JointEstimator(ROBOT, steady_state=False), z)
    fast = run(JointEstimator(ROBOT), z)
    for a, b in zip(full, fast):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)


def test_gap_is_bridged(sinusoid):
    q, qd, _ = sinusoid
    z = quantise(q)
    est = JointEstimator(ROBOT)
    errs = []
    k = 0
    while k < len(z):
        steps = 3 if k % 97 == 0 and k > 0 else 1  # drop two packets now and then
        k += steps - 1
        if k >= len(z):
            break
        est.update(z[k], steps=steps)
        if k > WARMUP:
            errs.append(est.state[1] - qd[k])
        k += 1
    assert np.sqrt(np.mean(np.square(errs))) < 1e-3


def test_reset_and_initialisation():
    est = JointEstimator(ROBOT)
    q0 = np.radians([10, -80, 90, 5, 30, -20])
    est.update(q0)
    q, qd, qdd = est.state
    np.testing.assert_allclose(q, q0, atol=1e-12)
    assert np.all(qd == 0) and np.all(qdd == 0)
    est.reset(q0 + 0.1)
    q, _, _ = est.state
    np.testing.assert_allclose(q, q0 + 0.1)
    assert not est.steady
    sq, sv, sa = est.std
    assert np.all(sv > 0) and np.all(sq > 0)


def test_smoother_better_than_forward_filter(planned, sinusoid):
    for q, qd, qdd in (planned[1:], sinusoid):
        z = quantise(q)
        qs, qds, qdds = smooth_record(z, DT, ROBOT)
        fwd = _forward_filter(z, DT, ROBOT)
        assert rms(qds - qd) < 0.6 * rms(fwd[:, :, 1] - qd)
        assert rms(qdds - qdd) < 0.7 * rms(fwd[:, :, 2] - qdd)
        assert rms(qs - q) < rms(fwd[:, :, 0] - q)
    # the forward pass is the online estimator
    _, q, _, _ = planned
    z = quantise(q[:300])
    np.testing.assert_allclose(
        _forward_filter(z, DT, ROBOT)[:, :, 1], run(JointEstimator(ROBOT), z)[1], rtol=1e-6, atol=1e-9
    )


def test_tcp_speed_of_planned_deposit(planned):
    traj, q, qd, _ = planned
    dep = traj.phase_array() == DEPOSIT
    v = tcp_speeds(ROBOT, q[dep], qd[dep], TCP)
    assert np.all(np.abs(v - 0.1) <= 0.005 * 0.1), (v.min(), v.max())
    k = int(np.flatnonzero(dep)[100])
    assert tcp_speed(ROBOT, q[k], qd[k], TCP) == pytest.approx(v[100], rel=1e-12)


def test_tcp_velocity_matches_pinocchio_and_fk():
    rng = np.random.default_rng(7)
    model = ROBOT.pin_model
    data = model.createData()
    q = rng.uniform(ROBOT.lower, ROBOT.upper, (5, 6))
    qd = rng.normal(0, 1, (5, 6))
    ours = tcp_velocities(ROBOT, q, qd, TCP)
    for i in range(5):
        J = pin.computeFrameJacobian(model, data, q[i], ROBOT.tool0_frame_id, pin.LOCAL_WORLD_ALIGNED)
        twist = J @ qd[i]  # tool0 origin velocity and angular velocity, base-aligned
        R = data.oMf[ROBOT.tool0_frame_id].rotation
        ref = twist[:3] + np.cross(twist[3:], R @ TCP[:3, 3])
        np.testing.assert_allclose(ours[i], ref, atol=1e-12)


def test_estimated_speed_on_a_transfer():
    q0 = CELL.home()
    q1 = q0 + np.radians([20, 10, -15, 30, 20, -40])
    Q = np.vstack(
        [
            np.repeat(q0[None], 20, axis=0),
            plan_transfer(q0, q1, transfer_limits(ROBOT, CELL.transfer), DT),
            np.repeat(q1[None], 50, axis=0),
        ]
    )
    t = np.arange(len(Q)) * DT
    qd = CubicSpline(t, Q)(t, 1)
    _, qde, _ = run(JointEstimator(ROBOT), quantise(Q))
    v_fd, _ = naive(quantise(Q))
    assert rms(qde - qd) < 0.5 * rms(v_fd - qd)
    assert np.abs(qde[-1]).max() < 1e-3  # at rest again
