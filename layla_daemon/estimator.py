"""Joint state estimation from the quantised RSI axis feedback (filterpy Kalman filter and RTS smoother).

The robot reports its actual axis positions (``AIPos``) every 4 ms, rounded to 10⁻⁴° (RSI
precision 4). Differencing them directly gives velocities with ≈ 1.8·10⁻⁴ rad/s (RMS) of quantisation
noise and accelerations with ≈ 0.08 rad/s² — useless for the second derivative. A linear Kalman
filter with a constant-acceleration model per joint does much better:

* state x (18,) = [q₁, q̇₁, q̈₁, q₂, q̇₂, q̈₂, …] (rad, rad/s, rad/s²), joints in A1..A6 order;
* transition F = blockdiag(F₃) with F₃ = [[1, dt, dt²/2], [0, 1, dt], [0, 0, 1]];
* process noise: continuous white jerk of spectral density q_j = (κ·j_max,j)²·dt (rad²/s⁵) per
  joint (``filterpy.common.Q_continuous_white_noise``), κ = :data:`JERK_SCALE` = 0.3 — one
  standard deviation of the acceleration change per tick is then ≈ κ·j_max·dt. Planned motions
  hold their jerk at ±j_max or 0 for many ticks, so they are far from white jerk at the limit:
  κ = 0.3 gave the lowest velocity error over a planned course, a ruckig transfer and a
  sinusoid (scanned 0.01 … 1; κ = 1 follows jerk switches faster but leaves a 60 % larger
  velocity error on a course);
* measurement z = q (6,), noise R = (step² / 12 + σ_enc²)·I, step = 10⁻⁴° in rad (uniform
  rounding error) plus optional encoder noise σ_enc (rad).

What is estimated is the *actual* axis state as fed back, which lags the command by the servo
delay; compare it with the command of the matching earlier tick for the tracking error (the
filter itself adds no lag for motions of constant acceleration). A missed packet is bridged by predicting
over the gap (``update(q, steps=2)``).

:func:`tcp_speed` / :func:`tcp_speeds` turn joint velocities into the TCP laydown speed with the
geometric Jacobian of :func:`layla_planner.kinematics.joint_frames` (the same kinematics as
``fk``; checked against pinocchio's frame Jacobian in the tests). :func:`smooth_record` is the
offline counterpart for course reports: forward filter over a whole record, then the
Rauch–Tung–Striebel smoother (``KalmanFilter.rts_smoother``), which uses the samples after each
tick as well and removes the filter's lag.

Cost (2-core reference machine, CPython 3.11, filterpy 2.0; ``python -m layla_daemon.estimator``):
:meth:`JointEstimator.update` + :attr:`~JointEstimator.state` ≈ 15–25 µs per call once the gain
has converged (≈ 20 updates after a reset: filterpy's ``predict_steadystate`` /
``update_steadystate`` with the converged gain, identical results), ≈ 40–85 µs with the full
covariance update (the first updates and those after a gap). At 250 Hz off the reply path that
is ≈ 0.5 % of one core. :func:`smooth_record` ≈ 0.12 ms per tick; :func:`tcp_speeds` ≈ 6 µs
per sample.
"""

from __future__ import annotations

import numpy as np
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter
from scipy.linalg import block_diag

from layla_planner.kinematics import joint_frames
from layla_planner.robot import RobotModel

__all__ = [
    "JointEstimator",
    "tcp_speed",
    "tcp_speeds",
    "tcp_velocities",
    "smooth_record",
    "make_filter",
    "JERK_SCALE",
    "quantisation_variance",
]

#: κ in q_j = (κ·j_max)²·dt: white-jerk process noise as a fraction of the jerk limit.
JERK_SCALE = 0.3
#: Relative change of every Kalman gain entry between updates below which the filter switches to its
#: steady-state form (constant gain, filterpy ``predict_steadystate`` / ``update_steadystate``).
STEADY_TOL = 1e-9
#: Default limits used by :func:`smooth_record` without a robot (KR 210 cell defaults).
_DEFAULT_VEL = 3.0  # rad/s
_DEFAULT_ACC = 2.0  # rad/s²
_DEFAULT_JERK = 20.0  # rad/s³


def quantisation_variance(precision_deg: float) -> float:
    """Variance (rad²) of rounding to a step of ``precision_deg`` degrees: step² / 12."""
    step = np.radians(precision_deg)
    return float(step * step / 12.0)


def make_filter(
    dt: float,
    jerk_max: np.ndarray | float,
    meas_var: float,
    vel_std: np.ndarray | float = _DEFAULT_VEL,
    acc_std: np.ndarray | float = _DEFAULT_ACC,
    jerk_scale: float = JERK_SCALE,
) -> KalmanFilter:
    """The 18-state constant-acceleration :class:`filterpy.kalman.KalmanFilter` described above.

    Args:
        dt: sample step, s.
        jerk_max: joint jerk limits (rad/s³), one value or six.
        meas_var: measurement noise variance per joint, rad².
        vel_std, acc_std: initial standard deviation of velocity (rad/s) and acceleration
            (rad/s²), one value or six — the prior when the state is (re)set from a position.
        jerk_scale: κ of the process noise.
    """
    jerk = np.broadcast_to(np.asarray(jerk_max, float), (6,))
    vs = np.broadcast_to(np.asarray(vel_std, float), (6,))
    as_ = np.broadcast_to(np.asarray(acc_std, float), (6,))
    kf = KalmanFilter(dim_x=18, dim_z=6)
    f3 = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    kf.F = block_diag(*[f3] * 6)
    H = np.zeros((6, 18))
    H[np.arange(6), 3 * np.arange(6)] = 1.0
    kf.H = H
    kf.R = np.eye(6) * meas_var
    kf.Q = block_diag(*[Q_continuous_white_noise(3, dt, (jerk_scale * jerk[i]) ** 2 * dt) for i in range(6)])
    kf.P = np.diag(np.ravel(np.column_stack([np.full(6, meas_var), vs**2, as_**2])))
    kf.x = np.zeros((18, 1))
    return kf


class JointEstimator:
    """Online joint position / velocity / acceleration estimate from quantised axis feedback.

    Args:
        robot: supplies the jerk limits (process noise) and the speed/acceleration limits (prior
            uncertainty after :meth:`reset`).
        dt: feedback period, s (the RSI cycle).
        precision_deg: resolution of the reported axis values, degrees (RSI precision 4 → 1e-4).
        encoder_noise: additional white measurement noise, rad (standard deviation).
        jerk_scale: κ of the white-jerk process noise (:data:`JERK_SCALE`).

    Usage: ``est.update(q_meas)`` once per ``<Rob>`` packet (q_meas (6,) rad, i.e. AIPos
    converted to rad), then ``q, qd, qdd = est.state``. The first update after construction
    (or :meth:`reset` without arguments) initialises the position from the measurement.
    """

    def __init__(
        self,
        robot: RobotModel,
        dt: float = 0.004,
        precision_deg: float = 1e-4,
        encoder_noise: float = 0.0,
        jerk_scale: float = JERK_SCALE,
        steady_state: bool = True,
    ):
        if not dt > 0:
            raise ValueError(f"dt must be positive, got {dt}")
        self.dt = float(dt)
        self.meas_var = quantisation_variance(precision_deg) + float(encoder_noise) ** 2
        self._vel_std = np.asarray(robot.vel_max, float)
        self._acc_std = np.asarray(robot.acc_max, float)
        self.kf = make_filter(self.dt, robot.jerk_max, self.meas_var, self._vel_std, self._acc_std, jerk_scale)
        self._P0 = self.kf.P.copy()
        self._initialised = False
        self._allow_steady = bool(steady_state)
        self._steady = False
        self._K_prev: np.ndarray | None = None
        self.updates = 0

    def reset(self, q: np.ndarray | None = None, qd: np.ndarray | None = None) -> None:
        """Restart the estimate at joints q (6,) rad (velocity qd (6,) rad/s if known, else 0 with
        the prior uncertainty); without q the next measurement initialises it."""
        self.kf.P = self._P0.copy()
        self.kf.x = np.zeros((18, 1))
        self._steady = False
        self._K_prev = None
        self._initialised = q is not None
        if q is not None:
            x = self.kf.x.reshape(6, 3)
            x[:, 0] = np.asarray(q, float).reshape(6)
            if qd is not None:
                x[:, 1] = np.asarray(qd, float).reshape(6)
                self.kf.P[1::3, 1::3] = np.diag(np.full(6, 1e-6))

    def update(self, q_meas: np.ndarray, steps: int = 1) -> None:
        """Fold in one measurement q_meas (6,) rad taken ``steps`` ticks after the previous one."""
        z = np.asarray(q_meas, float).reshape(6, 1)
        kf = self.kf
        self.updates += 1
        if not self._initialised:
            self.reset(z[:, 0])
        elif self._steady and steps == 1:
            kf.predict_steadystate()
            kf.update_steadystate(z)
            return
        else:
            if steps > 1:  # a gap: the covariance grows, the gain must re-converge
                self._steady = False
                self._K_prev = None
            for _ in range(max(1, int(steps))):
                kf.predict()
        kf.update(z)
        if self._allow_steady:
            K = kf.K
            if self._K_prev is not None and np.all(np.abs(K - self._K_prev) <= STEADY_TOL * np.abs(K)):
                self._steady = True
            self._K_prev = K.copy()

    @property
    def steady(self) -> bool:
        """True once the gain has converged and updates use the constant steady-state gain."""
        return self._steady

    @property
    def state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q rad, q̇ rad/s, q̈ rad/s²), each (6,), the posterior after the last update."""
        x = self.kf.x.reshape(6, 3)
        return x[:, 0].copy(), x[:, 1].copy(), x[:, 2].copy()

    @property
    def std(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One-sigma uncertainty of (q, q̇, q̈), each (6,), from the filter covariance."""
        d = np.sqrt(np.maximum(np.diag(self.kf.P), 0.0)).reshape(6, 3)
        return d[:, 0].copy(), d[:, 1].copy(), d[:, 2].copy()


def tcp_velocities(robot: RobotModel, q: np.ndarray, qd: np.ndarray, tcp: np.ndarray) -> np.ndarray:
    """Linear velocity (n, 3) of the TCP in the robot base frame, m/s.

    q (n, 6) rad, qd (n, 6) rad/s, tcp (4, 4) the TCP in ``tool0`` (``CellConfig.tcp_matrix()``).
    Geometric Jacobian of the revolute chain: v = Σᵢ q̇ᵢ · wᵢ × (p − oᵢ), wᵢ and oᵢ the world axis
    and origin of joint i, p the TCP position.
    """
    q = np.atleast_2d(np.asarray(q, float))
    qd = np.atleast_2d(np.asarray(qd, float))
    T = joint_frames(robot, q)  # (n, 6, 4, 4)
    w = np.einsum("nikl,il->nik", T[:, :, :3, :3], robot.joint_axes)  # (n, 6, 3) world axes
    o = T[:, :, :3, 3]  # (n, 6, 3)
    flange_tcp = robot.flange_to_tool0 @ np.asarray(tcp, float)
    p = T[:, 5, :3, :3] @ flange_tcp[:3, 3] + T[:, 5, :3, 3]  # (n, 3)
    return np.einsum("nik,ni->nk", np.cross(w, p[:, None, :] - o), qd)


def tcp_speeds(robot: RobotModel, q: np.ndarray, qd: np.ndarray, tcp: np.ndarray) -> np.ndarray:
    """|linear TCP velocity| (n,) in m/s for joint states q (n, 6) rad, qd (n, 6) rad/s."""
    return np.linalg.norm(tcp_velocities(robot, q, qd, tcp), axis=-1)


def tcp_speed(robot: RobotModel, q: np.ndarray, qd: np.ndarray, tcp: np.ndarray) -> float:
    """|linear TCP velocity| in m/s for one joint state q (6,) rad, qd (6,) rad/s."""
    return float(tcp_speeds(robot, np.reshape(q, (1, 6)), np.reshape(qd, (1, 6)), tcp)[0])


def smooth_record(
    q_meas: np.ndarray,
    dt: float = 0.004,
    robot: RobotModel | None = None,
    *,
    precision_deg: float = 1e-4,
    encoder_noise: float = 0.0,
    jerk_scale: float = JERK_SCALE,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Offline estimate of (q, q̇, q̈), each (n, 6) in rad, rad/s, rad/s², from a record of measured
    joints q_meas (n, 6) rad at step dt (s): forward Kalman filter (``batch_filter``) then the RTS
    smoother (``rts_smoother``). Same model as :class:`JointEstimator`; the robot (optional)
    supplies the jerk limits, otherwise 20 rad/s³ on every joint."""
    z = np.asarray(q_meas, float)
    if z.ndim != 2 or z.shape[1] != 6 or len(z) < 2:
        raise ValueError(f"q_meas must be (n, 6) with n ≥ 2, got {z.shape}")
    meas_var = quantisation_variance(precision_deg) + float(encoder_noise) ** 2
    if robot is None:
        kf = make_filter(dt, _DEFAULT_JERK, meas_var, _DEFAULT_VEL, _DEFAULT_ACC, jerk_scale)
    else:
        kf = make_filter(dt, robot.jerk_max, meas_var, robot.vel_max, robot.acc_max, jerk_scale)
    kf.x.reshape(6, 3)[:, 0] = z[0]
    mu, cov, _, _ = kf.batch_filter(z[:, :, None], update_first=True)
    xs, _, _, _ = kf.rts_smoother(mu, cov)
    x = xs.reshape(len(z), 6, 3)
    return x[:, :, 0].copy(), x[:, :, 1].copy(), x[:, :, 2].copy()


def _forward_filter(q_meas: np.ndarray, dt: float, robot: RobotModel | None = None, **kw) -> np.ndarray:
    """Forward-only batch estimate (n, 6, 3) — the smoother's first pass (for comparisons)."""
    z = np.asarray(q_meas, float)
    meas_var = quantisation_variance(kw.get("precision_deg", 1e-4)) + float(kw.get("encoder_noise", 0.0)) ** 2
    jerk = _DEFAULT_JERK if robot is None else robot.jerk_max
    kf = make_filter(dt, jerk, meas_var, jerk_scale=kw.get("jerk_scale", JERK_SCALE))
    kf.x.reshape(6, 3)[:, 0] = z[0]
    mu, _, _, _ = kf.batch_filter(z[:, :, None], update_first=True)
    return mu.reshape(len(z), 6, 3)


if __name__ == "__main__":  # manual benchmark: python -m layla_daemon.estimator
    import time

    from layla_planner.robot import load_robot

    est = JointEstimator(load_robot())
    rng = np.random.default_rng(0)
    qs = np.cumsum(rng.normal(0, 1e-4, (5000, 6)), axis=0)
    for q in qs[:100]:
        est.update(q)
    t0 = time.perf_counter()
    for q in qs[100:]:
        est.update(q)
        est.state
    dt_us = (time.perf_counter() - t0) / (len(qs) - 100) * 1e6
    print(f"JointEstimator.update + state: {dt_us:.1f} µs per call")
