"""Jerk-limited joint-space motions the daemon computes from the robot's actual state (ruckig).

Everything here returns a precomputed block of joint commands, one row per 4 ms RSI tick, for
the ticks *after* the current one (row 0 is the command for ``t = dt``, row ``K-1`` for
``t = K·dt``); the daemon appends such a block to its stream. Joint values are controller axis
values (KUKA A1..A6) in rad; velocities rad/s, accelerations rad/s², jerks rad/s³; arc length
along a course in m and its derivatives m/s, m/s², m/s³.

Three motions:

* :func:`plan_transfer` — home → course start, course end → next course start, … → home:
  time-optimal, jerk-limited, all joints arriving together. From rest (or from a state moving
  along the line) the motion is a straight line in joint space: one 1-DOF ruckig profile on the
  line parameter with the tightest of the per-joint limits, which is exactly what ruckig's
  phase synchronisation would produce when it applies (ruckig 0.19 falls back to time
  synchronisation whenever the joints' limit ratios differ, as the KR 210's axis speeds do).
  From any other moving state it is a multi-DOF, time-synchronised ruckig motion.
* :func:`plan_stop` — a jerk-limited stop to rest from a moving state, each joint
  independently time-optimal (ruckig velocity interface, target velocity 0). For faults off a
  course; it leaves the path.
* :func:`plan_path_stop` — the path-consistent stop for ``abort`` during a course: a 1-DOF ruckig
  stop on the arc length s, with the joints interpolated over s from the course's own ticks, so
  the tool stays on the course while it decelerates.

Why the sampled commands stay within the limits: ruckig's profiles are C² (continuous
acceleration) with piecewise-constant jerk, bounded by the limits at every instant. The k-th
backward difference of samples at step dt, divided by dt^k, is a weighted mean (B-spline kernel,
non-negative, unit mass) of the k-th derivative, so the 4 ms velocity/acceleration/jerk that a
controller sees (:func:`layla_planner.timing.tick_usage`) never exceed the continuous bounds —
provided the block continues the commands before it with the same position, velocity and
acceleration. :func:`tick_state` derives that state from the last commanded ticks.

Cost (2-core reference machine, CPython 3.11, ruckig 0.19, measured under load): ruckig's
calculation is ≈ 12 µs (1-DOF line profile) to ≈ 30 µs (6-DOF); sampling it, vectorised
(:mod:`layla_planner.jerk_profile`), costs ≈ 0.5 µs per tick for six DOFs and 0.1 µs for one
(CPU time; ruckig's ``at_time``, point by point: ≈ 1.0 and 0.6 µs), so a 4 s transfer (≈ 1000 ticks) takes ≈ 1 ms in all, a stop
≈ 0.3 ms, a path stop ≈ 1 ms and :func:`path_stop_bounds` ≈ 2.5 ms for a 2200-tick course.
Run them off the reply path.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.interpolate import CubicSpline

from .cell import TransferConfig
from .jerk_profile import (
    ControlInterface,
    InputParameter,
    RuckigError,
    Synchronization,
    Trajectory,
    calculate,
    sample_ticks,
)
from .robot import AXES, RobotModel
from .timing import path_derivatives, ramp_bounds

__all__ = [
    "TransferError",
    "TransferLimits",
    "transfer_limits",
    "tick_state",
    "plan_transfer",
    "plan_stop",
    "plan_path_stop",
    "path_stop_bounds",
    "AXES",
    "PATH_SPLINE_MIN_SPACING",
]

#: Ticks closer than this along s (m) are merged before interpolating q(s) (near rest the ticks
#: of a ramp are nm apart; a spline through them would amplify the IK round-off).
PATH_SPLINE_MIN_SPACING = 1e-5
#: Relative tolerance of "v0, a0 lie on the line q0 → q1".
_COLLINEAR_TOL = 1e-9


class TransferError(ValueError):
    """A motion that cannot be planned (ruckig failed, target outside the limits, bad input)."""


class TransferLimits(NamedTuple):
    """Per-joint kinematic limits of a motion, arrays (6,)."""

    vmax: np.ndarray
    """rad/s."""
    amax: np.ndarray
    """rad/s²."""
    jmax: np.ndarray
    """rad/s³."""


def transfer_limits(robot: RobotModel, cfg: TransferConfig) -> TransferLimits:
    """Limits of transfer motions: ``velocity_scale`` × the axis speeds, and the configured
    acceleration (rad/s²) and jerk (rad/s³) capped by the robot's own limits. Arrays (6,)."""
    if not (0.0 < cfg.velocity_scale <= 1.0):
        raise TransferError(f"transfer.velocity_scale = {cfg.velocity_scale} is not in (0, 1]")
    if not (cfg.acc_max > 0.0 and cfg.jerk_max > 0.0):
        raise TransferError("transfer.acc_max and transfer.jerk_max must be positive")
    vmax = cfg.velocity_scale * np.asarray(robot.vel_max, float)
    amax = np.minimum(float(cfg.acc_max), np.asarray(robot.acc_max, float))
    jmax = np.minimum(float(cfg.jerk_max), np.asarray(robot.jerk_max, float))
    return TransferLimits(vmax.copy(), amax.copy(), jmax.copy())


def tick_state(hist: np.ndarray, dt: float = 0.004) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity and acceleration at the newest of the sampled commands ``hist``.

    ``hist`` is (m, D) or (m,) — the last m ≥ 1 commanded samples, oldest first, at step dt (s).
    The cubic through the last four samples is evaluated at the newest one (with fewer than four,
    the robot is taken to have been at rest at the oldest). This is exact for piecewise-cubic
    motions (ruckig profiles, constant-speed course segments) unless a profile segment boundary
    lies within the last three ticks, so a block planned from this state continues the stream
    without a jump in the 4 ms acceleration or jerk. Units: those of ``hist`` per s, per s².
    """
    h = np.asarray(hist, float)
    if h.shape[0] < 1:
        raise TransferError("tick_state needs at least one sample")
    if h.shape[0] < 4:
        h = np.concatenate((np.repeat(h[:1], 4 - h.shape[0], axis=0), h))
    p3, p2, p1, p0 = h[-4], h[-3], h[-2], h[-1]
    v = (11.0 * p0 - 18.0 * p1 + 9.0 * p2 - 2.0 * p3) / (6.0 * dt)
    a = (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3) / (dt * dt)
    return p0.copy(), v, a


def _as6(x, name: str, default: float | None = None) -> np.ndarray:
    if x is None:
        if default is None:
            raise TransferError(f"{name} is required")
        return np.full(6, default)
    a = np.asarray(x, float)
    if a.shape != (6,):
        raise TransferError(f"{name} must have shape (6,), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise TransferError(f"{name} has non-finite values: {a.tolist()}")
    return a


def _check_limits(limits) -> TransferLimits:
    try:
        vmax, amax, jmax = (np.broadcast_to(np.asarray(x, float), (6,)) for x in limits)
    except (TypeError, ValueError):
        raise TransferError("limits must be (vmax, amax, jmax), each one number or six") from None
    for name, x in (("vmax", vmax), ("amax", amax), ("jmax", jmax)):
        if not np.all(np.isfinite(x)) or np.any(x <= 0.0):
            raise TransferError(f"limit {name} must be positive and finite, got {np.asarray(x).tolist()}")
    return TransferLimits(vmax, amax, jmax)


def _n_ticks(duration: float, dt: float) -> int:
    """Ticks t = dt, 2dt, …, K·dt up to the first at or past ``duration`` (≥ 1)."""
    return max(1, int(np.ceil(duration / dt - 1e-9)))


def _calculate(inp: InputParameter, what: str) -> Trajectory:
    try:
        return calculate(inp)
    except RuckigError as e:
        raise TransferError(f"ruckig could not plan the {what} ({e})") from None


def plan_transfer(
    q0: np.ndarray,
    q1: np.ndarray,
    limits,
    dt: float = 0.004,
    v0: np.ndarray | None = None,
    a0: np.ndarray | None = None,
    *,
    robot: RobotModel | None = None,
) -> np.ndarray:
    """Time-optimal jerk-limited joint motion from state (q0, v0, a0) to rest at q1.

    Args:
        q0: current commanded joints (6,), rad — the command of the current tick.
        q1: target joints (6,), rad.
        limits: ``(vmax, amax, jmax)`` per joint (rad/s, rad/s², rad/s³), e.g. from
            :func:`transfer_limits`.
        dt: RSI cycle, s.
        v0, a0: current joint velocity (rad/s) and acceleration (rad/s²); default rest. Take them
            from the last commands with :func:`tick_state` so the stream stays smooth.
        robot: if given, q1 must lie within its position limits and the motion may not go past
            them (further than q0 already is).

    Returns:
        (K, 6) commands for t = dt, 2dt, …, K·dt; K ≥ 1 and the last row equals q1 exactly (the
        robot is at rest there). From rest, or when v0 and a0 point along q1 − q0, every row lies
        on the straight line from q0 to q1 (1-DOF profile on the line parameter); otherwise all
        joints are time-synchronised to arrive together (ruckig ``Synchronization.Time``).

    Raises:
        TransferError: bad input, q1 outside the position limits, or ruckig failed.
    """
    q0 = _as6(q0, "q0")
    q1 = _as6(q1, "q1")
    v0 = _as6(v0, "v0", 0.0)
    a0 = _as6(a0, "a0", 0.0)
    vmax, amax, jmax = _check_limits(limits)
    if not dt > 0.0:
        raise TransferError(f"dt must be positive, got {dt}")
    if robot is not None:
        bad = np.flatnonzero((q1 < robot.lower) | (q1 > robot.upper))
        if bad.size:
            j = int(bad[0])
            raise TransferError(
                f"transfer target {AXES[j]} = {np.degrees(q1[j]):.4f}° is outside the position "
                f"limits [{np.degrees(robot.lower[j]):.4f}°, {np.degrees(robot.upper[j]):.4f}°]"
            )

    d = q1 - q0
    dd = float(d @ d)
    moving = bool(np.any(v0 != 0.0) or np.any(a0 != 0.0))
    line = False
    if dd > 0.0:
        lam_v = float(v0 @ d) / dd
        lam_a = float(a0 @ d) / dd
        scale = 1.0 + float(np.abs(d).max())
        line = np.abs(v0 - lam_v * d).max() <= _COLLINEAR_TOL * (scale + np.abs(v0).max()) and np.abs(
            a0 - lam_a * d
        ).max() <= _COLLINEAR_TOL * (scale + np.abs(a0).max())
    elif not moving:
        return q1[None, :].copy()

    if line:
        # q = q0 + λ d with λ from 0 to 1: per-joint limits become limits on λ̇, λ̈, λ⃛.
        ad = np.abs(d)
        nz = ad > 0.0
        inp = InputParameter(1)
        inp.current_position = [0.0]
        inp.current_velocity = [lam_v]
        inp.current_acceleration = [lam_a]
        inp.target_position = [1.0]
        inp.target_velocity = [0.0]
        inp.target_acceleration = [0.0]
        inp.max_velocity = [float(np.min(vmax[nz] / ad[nz]))]
        inp.max_acceleration = [float(np.min(amax[nz] / ad[nz]))]
        inp.max_jerk = [float(np.min(jmax[nz] / ad[nz]))]
        traj = _calculate(inp, "transfer")
        lam = sample_ticks(traj, dt, _n_ticks(traj.duration, dt))[:, 0]
        q = q0 + lam[:, None] * d
    else:
        inp = InputParameter(6)
        inp.current_position = q0
        inp.current_velocity = v0
        inp.current_acceleration = a0
        inp.target_position = q1
        inp.target_velocity = np.zeros(6)
        inp.target_acceleration = np.zeros(6)
        inp.max_velocity = vmax
        inp.max_acceleration = amax
        inp.max_jerk = jmax
        inp.synchronization = Synchronization.Time
        traj = _calculate(inp, "transfer")
        q = sample_ticks(traj, dt, _n_ticks(traj.duration, dt))
    q[-1] = q1
    if robot is not None:
        lo = np.minimum(robot.lower, q0)
        hi = np.maximum(robot.upper, q0)
        over = (q < lo - 1e-12) | (q > hi + 1e-12)
        if over.any():
            k, j = (int(x) for x in np.argwhere(over)[0])
            raise TransferError(
                f"transfer from the current state would pass the {AXES[j]} position limit "
                f"(tick {k + 1}: {np.degrees(q[k, j]):.4f}°, limits [{np.degrees(robot.lower[j]):.4f}°, "
                f"{np.degrees(robot.upper[j]):.4f}°]); reduce the speed before transferring"
            )
    return q


def plan_stop(q0: np.ndarray, v0: np.ndarray, a0: np.ndarray, limits, dt: float = 0.004) -> np.ndarray:
    """Jerk-limited stop to rest from the moving state (q0, v0, a0), each joint time-optimal.

    Ruckig's velocity interface with target velocity and acceleration 0; the joints are not
    synchronised (each stops as soon as it can), so the tool leaves any path — use
    :func:`plan_path_stop` on a course. Position limits are not enforced here (a stop is the
    shortest motion to rest there is); the daemon's command check reports if one is reached.

    Args:
        q0 (6,) rad, v0 (6,) rad/s, a0 (6,) rad/s²: state at the current tick (:func:`tick_state`).
        limits: ``(vmax, amax, jmax)`` (rad/s, rad/s², rad/s³); vmax only bounds ruckig's input.
        dt: RSI cycle, s.

    Returns:
        (K, 6) commands for t = dt … K·dt, K the first tick at or after the moment every joint is
        at rest (K ≥ 1; ``[q0]`` when already at rest). The last row is the rest position.
    """
    q0 = _as6(q0, "q0")
    v0 = _as6(v0, "v0")
    a0 = _as6(a0, "a0")
    vmax, amax, jmax = _check_limits(limits)
    if not dt > 0.0:
        raise TransferError(f"dt must be positive, got {dt}")
    if not (np.any(v0 != 0.0) or np.any(a0 != 0.0)):
        return q0[None, :].copy()
    inp = InputParameter(6)
    inp.control_interface = ControlInterface.Velocity
    inp.synchronization = Synchronization.No
    inp.current_position = q0
    inp.current_velocity = v0
    inp.current_acceleration = a0
    inp.target_velocity = np.zeros(6)
    inp.target_acceleration = np.zeros(6)
    inp.max_velocity = np.maximum(vmax, np.abs(v0))
    inp.max_acceleration = amax
    inp.max_jerk = jmax
    traj = _calculate(inp, "stop")
    k = _n_ticks(traj.duration, dt)
    q = sample_ticks(traj, dt, k)
    q[-1] = np.asarray(traj.at_time(traj.duration)[0], float)
    return q


# --------------------------------------------------------------------------------------------
# Path-consistent stop on a course
# --------------------------------------------------------------------------------------------


def _thin(s: np.ndarray, min_spacing: float) -> np.ndarray:
    """Indices of samples of a non-decreasing s (n,) at least ``min_spacing/2`` apart (m), always
    with the first and the last sample.

    Vectorised: the first sample of every ``min_spacing`` bin; of two kept samples closer than
    half a bin (they straddle a bin boundary — never two such pairs in a row) the later goes;
    the last sample replaces the last kept one if they are that close.
    """
    n = len(s)
    if n <= 2:
        return np.arange(n)
    b = np.floor((s - s[0]) / min_spacing).astype(np.int64)
    keep = np.flatnonzero(np.diff(b, prepend=b[0] - 1) > 0)
    close = np.flatnonzero(np.diff(s[keep]) < 0.5 * min_spacing) + 1
    keep = np.delete(keep, close)
    if keep[-1] != n - 1:
        if s[n - 1] - s[keep[-1]] < 0.5 * min_spacing and len(keep) > 1:
            keep[-1] = n - 1
        elif s[n - 1] > s[keep[-1]]:
            keep = np.append(keep, n - 1)
    return keep


def _path_spline(q_ticks: np.ndarray, s_ticks: np.ndarray, lo: int = 0, hi: int | None = None) -> CubicSpline:
    """Not-a-knot cubic spline q(s) through ticks [lo, hi) (thinned to distinct s)."""
    s = s_ticks[lo:hi]
    idx = _thin(s, PATH_SPLINE_MIN_SPACING)
    if len(idx) < 2:
        raise TransferError("the path has no length to interpolate along")
    if len(idx) < 4:
        # CubicSpline needs ≥ 2 points; with 2–3 it degrades gracefully (linear/parabolic).
        return CubicSpline(s[idx], q_ticks[lo:hi][idx], axis=0, bc_type="natural")
    return CubicSpline(s[idx], q_ticks[lo:hi][idx], axis=0)


def _check_path(q_ticks, s_ticks) -> tuple[np.ndarray, np.ndarray]:
    q = np.asarray(q_ticks, float)
    s = np.asarray(s_ticks, float)
    n = len(s)
    if q.ndim != 2 or q.shape != (n, 6) or n < 2:
        raise TransferError(f"need q_ticks (n, 6) and s_ticks (n,) with n ≥ 2, got {q.shape} and {s.shape}")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(s))):
        raise TransferError("the path has non-finite values")
    if np.any(np.diff(s) < -1e-12):
        raise TransferError("arc length s must be non-decreasing along the ticks")
    return q, s


def plan_path_stop(
    q_ticks: np.ndarray, s_ticks: np.ndarray, k: int, dt: float, s_acc_max: float, s_jerk_max: float
) -> tuple[np.ndarray, np.ndarray]:
    """Path-consistent stop from tick k of a course: decelerate along the same path to rest.

    The path state at tick k — s, ṡ, s̈ (m, m/s, m/s²) — comes from the last commanded ticks
    (:func:`tick_state` on s[k-3..k]: at constant speed ṡ = (s[k] − s[k−1])/dt and s̈ = 0
    exactly; in a ramp the cubic fit keeps the 4 ms jerk of the joined stream continuous). A
    time-optimal 1-DOF ruckig profile (velocity interface, target ṡ = s̈ = 0) with
    |s̈| ≤ s_acc_max, |s⃛| ≤ s_jerk_max brings s to rest; the joints follow from a not-a-knot
    cubic spline q(s) through the course's own ticks (ticks closer than
    :data:`PATH_SPLINE_MIN_SPACING` merged). Interpolation error: ≤ 5/384 · h⁴ · max|q⁗| per
    joint for tick spacing h — with h ≤ 0.5 mm and |q⁗| ≲ 10⁴ rad/m⁴ below 10⁻¹² rad, i.e. far
    below the 1.7·10⁻⁶ rad (10⁻⁴°) resolution of the controller; where q(s) is only C² (segment
    joints of the tool path) the local error is O(h³·Δq‴) ≈ 10⁻⁹ rad. The tests measure it.

    If braking within the bounds would run past the end of the path, or would have to back up
    (the course is already braking harder than s_jerk_max lets a stop unwind — in its retract
    ramp), or the course itself comes to rest no later, the rest of the planned course is
    returned instead: it ends at rest at the path end within the robot's limits, by construction
    of the time law. The caller turns the laser off either way.

    Args:
        q_ticks (n, 6) rad, s_ticks (n,) m: the course's commanded ticks (``Trajectory.q_array()``,
            ``s_array()``); s non-decreasing.
        k: index of the current tick (already commanded), 0 ≤ k < n.
        dt: RSI cycle, s.
        s_acc_max (m/s²), s_jerk_max (m/s³): path bounds, e.g. from :func:`path_stop_bounds`.

    Returns:
        ``(q_stop (m, 6), s_stop (m,))`` for the ticks k+1 … k+m; m ≥ 1, the last row is at rest.
    """
    q, s = _check_path(q_ticks, s_ticks)
    n = len(s)
    k = int(k)
    if not 0 <= k < n:
        raise TransferError(f"tick {k} is not on the course (0 … {n - 1})")
    if not (s_acc_max > 0.0 and s_jerk_max > 0.0 and np.isfinite(s_acc_max) and np.isfinite(s_jerk_max)):
        raise TransferError(f"path stop bounds must be positive: s̈ ≤ {s_acc_max}, s⃛ ≤ {s_jerk_max}")
    if k == n - 1:
        return q[-1:].copy(), s[-1:].copy()
    sk, vk, ak = (float(x) for x in tick_state(s[max(0, k - 3) : k + 1], dt))
    scale = max(abs(vk), 1e-3)
    if abs(vk) <= 1e-9 * scale and abs(ak) * dt <= 1e-9 * scale:
        return q[k : k + 1].copy(), s[k : k + 1].copy()

    inp = InputParameter(1)
    inp.control_interface = ControlInterface.Velocity
    inp.current_position = [sk]
    inp.current_velocity = [vk]
    inp.current_acceleration = [ak]
    inp.target_velocity = [0.0]
    inp.target_acceleration = [0.0]
    inp.max_velocity = [max(abs(vk), 1e-6) * 2.0]
    inp.max_acceleration = [float(s_acc_max)]
    inp.max_jerk = [float(s_jerk_max)]
    traj = _calculate(inp, "path stop")
    s_final = float(traj.at_time(traj.duration)[0][0])
    s_end = float(s[-1])
    m = _n_ticks(traj.duration, dt)
    if s_final > s_end + 1e-9 or n - 1 - k <= m:
        # past the end, or the planned course reaches rest as soon: its own ramp is the stop
        return q[k + 1 :].copy(), s[k + 1 :].copy()
    s_stop = sample_ticks(traj, dt, m)[:, 0]
    s_stop[-1] = s_final
    if s_stop.min() < sk - 1e-9:
        # it would back up (braking harder than the jerk bound can unwind, late in a ramp)
        return q[k + 1 :].copy(), s[k + 1 :].copy()
    s_stop = np.clip(s_stop, s[0], s_end)
    # spline only over the ticks the stop covers (and a few either side)
    lo = max(0, int(np.searchsorted(s, s_stop.min(), side="left")) - 4)
    hi = min(n, int(np.searchsorted(s, s_stop.max(), side="right")) + 4)
    lo = min(lo, max(0, k - 3))
    spl = _path_spline(q, s, lo, hi)
    return spl(s_stop), s_stop


def path_stop_bounds(
    q_ticks: np.ndarray,
    s_ticks: np.ndarray,
    robot: RobotModel,
    dt: float = 0.004,
    spacing: float = 1e-3,
    s_range: tuple[float, float] | None = None,
) -> tuple[float, float]:
    """Conservative path acceleration (m/s²) and jerk (m/s³) bounds for a stop along a course.

    q(s) is resampled on a uniform s-grid of ``spacing`` (m) with the same cubic spline as
    :func:`plan_path_stop`; :func:`layla_planner.timing.path_derivatives` gives q′, q″, q‴ there and
    :func:`layla_planner.timing.ramp_bounds` the bounds for a ramp at speeds up to the course's
    highest path speed (max Δs/dt of the ticks): with those, |q̈| ≤ |q″|ṡ² + |q′||s̈| and
    |q⃛| ≤ |q‴|ṡ³ + 3|q″|ṡ|s̈| + |q′||s⃛| stay within 95 % of the robot's joint limits anywhere on
    the path (or on ``s_range`` = (s_lo, s_hi), m, when given). Compute once per course, when
    it is loaded.

    Raises:
        TransferError: the course leaves no acceleration or jerk for braking at its speed (its
            constant-speed part already uses ≥ 95 % of a limit); continuing to the planned end is
            then the only stop within the limits.
    """
    q, s = _check_path(q_ticks, s_ticks)
    spl = _path_spline(q, s)
    lo, hi = (
        (float(s[0]), float(s[-1]))
        if s_range is None
        else (max(float(s[0]), s_range[0]), min(float(s[-1]), s_range[1]))
    )
    if not hi > lo:
        raise TransferError(f"empty arc-length range [{lo}, {hi}] m")
    n = max(int(np.ceil((hi - lo) / spacing)) + 1, 5)
    su = np.linspace(lo, hi, n)
    d1, d2, d3 = path_derivatives(su, spl(su))
    v = float(np.max(np.diff(s))) / dt
    A, J = ramp_bounds(d1, d2, d3, v, np.asarray(robot.acc_max, float), np.asarray(robot.jerk_max, float))
    if not (A > 0.0 and J > 0.0):
        raise TransferError(
            f"no path acceleration/jerk left for a stop at {v:.4f} m/s (s̈ ≤ {A:.4g} m/s², s⃛ ≤ {J:.4g} m/s³): "
            "the course uses nearly all of a joint limit at constant speed"
        )
    return A, J


# --------------------------------------------------------------------------------------------
# Transfers that clear the mold (issue 7)
# --------------------------------------------------------------------------------------------


class ClearTransfer(NamedTuple):
    """A transfer between two rest configurations that keeps the tool clear of the mold box.

    It is a chain of rest-to-rest straight joint-space motions (:func:`plan_transfer`) through
    ``waypoints``; each segment has a role: ``"retract"`` (straight up from a course end to the
    clearance height), ``"move"`` (checked against the box and the table with the margins) or
    ``"descend"`` (straight down into the next course's approach).
    """

    q: np.ndarray
    """(K, 6) commands for t = dt … K·dt, rad; the last row is the target (at rest)."""
    waypoints: np.ndarray
    """(m, 6) the knots, rad, from q0 to q1 (the robot is at rest at each)."""
    roles: tuple[str, ...]
    """Role of each of the m − 1 segments."""
    ticks: tuple[int, ...]
    """Ticks of each segment."""
    kind: str
    """``direct`` (one move), ``lifted`` (retract/descend at either end), ``raised`` (vias added, or
    the retract/descend taken higher than the clearance height)."""
    vias: int
    """Intermediate waypoints inserted above a move that dipped below the margin."""
    min_gap: float
    """Smallest clearance beyond the margins over the samples of the moves, m (≥ 0); the retract
    and descend are checked not to dip below their lower end instead."""
    dt: float
    clearance: float = float("inf")
    """With a collision model: the smallest distance between any checked pair over every
    sample, m (inf without one)."""
    closest: tuple[str, ...] = ()
    """… that pair's body names."""
    closest_tick: int = -1
    """… and the row of ``q`` where it is."""

    @property
    def duration(self) -> float:
        return len(self.q) * self.dt


#: A retract/descend may go this much below its lower end (m) before it counts as a dip.
VERTICAL_TOL = 1e-3
#: Points of a move's joint-space line checked before its ticks are sampled, and the dip (m) there
#: that rejects it without sampling (a shallower one is decided by the ticks).
PRECHECK_POINTS = 24
PRECHECK_DIP = 5e-4
#: Extra lift heights (m, above the clearance height) tried when no candidate can be made clear.
HIGHER_LIFTS = (0.1, 0.2, 0.3)
#: How far above an obstacle's top plus the minimum clearance a via or lift takes the TCP, m.
OBSTACLE_EXTRA = 0.02
#: Distances to the collision bodies are computed exactly up to this far beyond the minimum
#: clearance (m); further ones are bounds (enough to know they are clear).
DISTANCE_RANGE = 0.05


def _line_duration(q0: np.ndarray, q1: np.ndarray, limits: TransferLimits) -> float:
    """Duration (s) of the rest-to-rest straight joint motion q0 → q1 (one ruckig calculation)."""
    d = np.abs(np.asarray(q1, float) - np.asarray(q0, float))
    if not d.any():
        return 0.0
    nz = d > 0.0
    inp = InputParameter(1)
    inp.current_position = [0.0]
    inp.current_velocity = [0.0]
    inp.current_acceleration = [0.0]
    inp.target_position = [1.0]
    inp.target_velocity = [0.0]
    inp.target_acceleration = [0.0]
    inp.max_velocity = [float(np.min(limits.vmax[nz] / d[nz]))]
    inp.max_acceleration = [float(np.min(limits.amax[nz] / d[nz]))]
    inp.max_jerk = [float(np.min(limits.jmax[nz] / d[nz]))]
    return float(_calculate(inp, "transfer").duration)


def plan_clear_transfer(
    q0: np.ndarray,
    q1: np.ndarray,
    limits,
    dt: float = 0.004,
    *,
    robot: RobotModel,
    tcp: np.ndarray,
    box,
    clearance=None,
    collision=None,
    min_clearance: float = 0.0,
) -> ClearTransfer:
    """Rest-to-rest transfer q0 → q1 whose every 4 ms sample keeps the tool clear of the mold.

    Checked points: the flange, the middle of the flange–TCP segment and the TCP (tool tip),
    by forward kinematics at every tick. A *move* must keep them ``clearance.margin`` outside
    ``box`` and ``clearance.table_margin`` above its table plane. A course's ends lie just above
    the mold (the lifts end ≈ 12 mm up), so the tool leaves and enters them vertically: a
    *retract* to ``clearance.height`` above the box top (same orientation, same IK branch) and
    a *descend* from there, checked not to dip more than :data:`VERTICAL_TOL` below their lower
    end nor below the table.

    Candidates, each a chain of rest-to-rest straight joint motions, tried shortest first:
    q0 → q1 (when both ends are clear); q0 → up(q1) → q1; q0 → up(q0) → q1;
    q0 → up(q0) → up(q1) → q1. The first whose samples all pass is returned. If none does, the
    moves are re-planned through higher waypoints: the sample with the smallest clearance is
    raised (along the laminate +z) by its shortfall plus (height − margin), to the clearance height,, solved by IK on the
    sample's branch, and the move split there — up to ``clearance.max_vias`` times; failing that,
    the retract and descend go :data:`HIGHER_LIFTS` higher.

    Args:
        q0, q1: start and target joints (6,), rad, at rest.
        limits: ``(vmax, amax, jmax)`` as for :func:`plan_transfer` (:func:`transfer_limits`).
        dt: RSI cycle, s.
        robot: the robot model (FK/IK; the motion stays within its position limits).
        tcp: (4, 4) TCP in ``tool0`` (``cell.tcp_matrix()``).
        box: a :class:`layla_planner.placement.MoldBox` (e.g. ``MoldBox.from_index(index, cell)``).
        clearance: :class:`layla_planner.placement.Clearance` (default margins 20 mm from the box,
            5 mm above the table, retract to 50 mm above the box top).
        collision: the cell's :class:`~layla_planner.collision.CollisionModel` (the whole arm, the
            head, table, mold box, obstacles): every sample also keeps ``min_clearance`` (m,
            ``[safety] min_clearance``) between every checked pair — except that a segment
            leaving or entering an end (a course's start or end, often closer by design) need
            not be clearer than that end. A move that comes closer is split at its worst sample,
            raised by the shortfall or, when the pair is an obstacle, to the obstacle's top
            (laminate z) + ``min_clearance`` + :data:`OBSTACLE_EXTRA`; the retract and descend
            are also tried to that height. The result's ``clearance``/``closest`` say how close
            it comes and which pair.

    Raises:
        TransferError: no clear transfer (a lifted pose out of reach or limits, or still too low
            after the vias, or an end itself in collision) — the message says where and, with a
            collision model, which pair.
    """
    from layla_planner.placement import Clearance

    clearance = clearance or Clearance()
    q0 = _as6(q0, "q0")
    q1 = _as6(q1, "q1")
    lim = _check_limits(limits)
    if not dt > 0.0:
        raise TransferError(f"dt must be positive, got {dt}")
    tcp = np.asarray(tcp, float)
    planner = ClearPlanner(robot, tcp, box, clearance, lim, dt, collision, min_clearance)
    return planner.plan(q0, q1)


class ClearPlanner:
    """The search of :func:`plan_clear_transfer` (one instance per call)."""

    def __init__(self, robot, tcp, box, clearance, limits, dt, collision=None, min_clearance: float = 0.0) -> None:
        self.robot, self.tcp, self.box, self.c, self.limits, self.dt = robot, tcp, box, clearance, limits, dt
        self.z_up = float(box.top) + float(clearance.height)
        self.ez = np.asarray(box.base_T_laminate, float)[:3, 2]
        self._samples: dict[tuple[bytes, bytes], np.ndarray] = {}
        self.cm = collision
        self.min_clear = float(min_clearance)
        self.end_d: dict[bytes, float] = {}  # distance at the transfer's ends (set by plan)
        self._dist: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        self._closest: dict[bytes, tuple[float, int, int]] = {}

    # -- collision bodies -------------------------------------------------------------------
    def distances(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(K,) smallest distance between checked pairs (m) and the pair (K,) at q (K, 6)."""
        from layla_planner.collision import sample_distances

        key = q.tobytes()  # a block is checked by its move, then again for the result
        out = self._dist.get(key)
        if out is None:
            out = self._dist[key] = sample_distances(self.cm, q, cutoff=self.min_clear + DISTANCE_RANGE)
        return out

    def need(self, qa: np.ndarray, qb: np.ndarray) -> float:
        """Distance a segment qa → qb keeps (m): the minimum clearance, or less if it leaves or
        enters a transfer end that is closer (less a millimetre)."""
        n = self.min_clear
        for qe in (qa, qb):
            d = self.end_d.get(np.asarray(qe).tobytes())
            if d is not None:
                n = min(n, d - VERTICAL_TOL)
        return n

    def col_min(self, q: np.ndarray, need: float) -> tuple[int, float, int, float]:
        """(tick, distance − tolerance − need, pair, distance) at the closest sample of q (K, 6):
        no sample is closer than the distance less :data:`~layla_planner.collision.CLOSEST_TOL`
        (the tolerance), so a move that keeps ``need`` by this keeps it at every tick."""
        from layla_planner.collision import CLOSEST_TOL, closest

        key = q.tobytes()  # a block is checked by its move, then again for the result
        out = self._closest.get(key)
        if out is None:
            out = self._closest[key] = closest(self.cm, q, cutoff=self.min_clear + DISTANCE_RANGE)
        d, j, k = out
        return k, d - CLOSEST_TOL - need, j, d

    def via_lift(self, qk: np.ndarray, gap: float, pair: int, need: float) -> float:
        """How far (m, laminate +z) to raise the TCP of a sample short of clearance by ``gap``
        (< 0): the shortfall plus (height − margin), or to above the obstacle of ``pair``."""
        from layla_planner.collision import box_top

        dz = -gap + max(self.c.height - self.c.margin, 0.01)
        b = None if pair < 0 or self.cm is None else self.cm.box_of(pair)
        if b is not None and b.name not in ("table", "mold"):
            top = box_top(b, np.asarray(self.box.base_T_laminate, float))
            dz = max(dz, top + need + OBSTACLE_EXTRA - float(self.tip_z(qk[None])[0]))
        return dz

    def obstacle_lifts(self) -> list[float]:
        """Extra lift heights above ``z_up`` (m) that take the TCP over each obstacle's top plus
        the minimum clearance (the obstacles above the clearance height)."""
        from layla_planner.collision import box_top

        if self.cm is None:
            return []
        T = np.asarray(self.box.base_T_laminate, float)
        tops = [
            box_top(b, T) + self.min_clear + OBSTACLE_EXTRA - self.z_up
            for b in self.cm.boxes
            if b.name not in ("table", "mold")
        ]
        return sorted({round(t, 6) for t in tops if t > 0.0})

    # -- geometry ---------------------------------------------------------------------------
    def points(self, q: np.ndarray) -> np.ndarray:
        from layla_planner.placement import tool_points

        return tool_points(self.robot, q, self.tcp)

    def gaps(self, q: np.ndarray) -> np.ndarray:
        """(K, 3) clearance beyond the margins of the tool points at q (K, 6)."""
        return self.box.gaps(self.points(q), self.c)

    def tip_z(self, q: np.ndarray) -> np.ndarray:
        return self.box.to_laminate(self.points(q)[:, 2])[:, 2]

    def raised(self, q: np.ndarray, dz: float) -> np.ndarray | None:
        """q with the tool raised by dz (m, laminate +z), same orientation and IK branch; None if
        out of reach or limits."""
        from layla_planner.kinematics import branch_of, fk, ik_branch

        if dz <= 0.0:
            return q
        T = fk(self.robot, q).copy()
        T[:3, 3] += dz * self.ez
        sol, ok = ik_branch(self.robot, T[None], int(branch_of(self.robot, q)))
        if not ok[0]:
            return None
        s = sol[0] + 2 * np.pi * np.round((q - sol[0]) / (2 * np.pi))
        if not self.robot.within_limits(s, 1e-9):
            return None
        return np.clip(s, self.robot.lower, self.robot.upper)

    def up(self, q: np.ndarray) -> np.ndarray | None:
        return self.raised(q, self.z_up - float(self.tip_z(q[None])[0]))

    # -- segments ---------------------------------------------------------------------------
    def sample(self, qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
        key = (qa.tobytes(), qb.tobytes())
        q = self._samples.get(key)
        if q is None:
            q = self._samples[key] = plan_transfer(qa, qb, self.limits, self.dt, robot=self.robot)
        return q

    def min_gap(self, q: np.ndarray) -> tuple[int, float]:
        """(tick, gap) of the smallest clearance over the samples q (K, 6); a coarse pass over
        every 8th tick first, so a candidate that fails is rejected at an eighth of the cost."""
        coarse = self.gaps(q[::8]).min(axis=1)
        k = int(np.argmin(coarse))
        if coarse[k] < -1e-9:
            return 8 * k, float(coarse[k])
        g = self.gaps(q).min(axis=1)
        k = int(np.argmin(g))
        return k, float(g[k])

    def check_vertical(self, qa, qb, q) -> bool:
        """A retract/descend: the tip not below its lower end (a course end may lie below the box
        bottom: the approach continues a descending course), flange and tool middle above the
        table."""
        ends = self.tip_z(np.stack((qa, qb)))
        p = self.box.to_laminate(self.points(q))
        if p[:, 2, 2].min() < ends.min() - VERTICAL_TOL:
            return False
        return bool(p[:, :2, 2].min() >= self.box.table_z)

    def move(
        self, qa: np.ndarray, qb: np.ndarray, budget: list[int]
    ) -> tuple[list[np.ndarray], list[np.ndarray], float]:
        """:meth:`move_box`, then (with a collision model) the move's samples against the
        collision bodies: one closer than the segment's :meth:`need` is split at its closest
        sample through a raised via (:meth:`via_lift`), up to the same via budget."""
        knots, blocks, g = self.move_box(qa, qb, budget)
        if self.cm is None:
            return knots, blocks, g
        need = self.need(qa, qb)
        out_k: list[np.ndarray] = []
        out_b: list[np.ndarray] = []
        prev = qa
        for kn, bl in zip(knots, blocks):
            k, gc, pair, dist = self.col_min(bl, need)
            if gc >= -1e-9:
                out_k.append(kn)
                out_b.append(bl)
            else:
                qk = bl[k]
                if budget[0] <= 0:
                    raise _Dip(gc, qk, "", pair, dist)
                via = self.raised(qk, self.via_lift(qk, gc, pair, need))
                if via is None:
                    raise _Dip(gc, qk, "the raised waypoint is out of reach or outside the joint limits", pair, dist)
                budget[0] -= 1
                k1, b1, g1 = self.move(prev, via, budget)
                k2, b2, g2 = self.move(via, kn, budget)
                out_k += k1 + k2
                out_b += b1 + b2
                g = min(g, g1, g2)
            prev = kn
        return out_k, out_b, g

    def move_box(
        self, qa: np.ndarray, qb: np.ndarray, budget: list[int]
    ) -> tuple[list[np.ndarray], list[np.ndarray], float]:
        """Knots after qa and sampled blocks for a clear move qa → qb (vias from ``budget``).

        Raises _Dip(k, gap, q_k) when it cannot be made clear. The ticks of a rest-to-rest motion
        lie on the straight joint-space line qa → qb, so the line is first checked at a few points
        without sampling: a dip deeper than :data:`PRECHECK_DIP` there rejects the motion at once;
        otherwise every tick is checked."""
        lam = np.linspace(0.0, 1.0, PRECHECK_POINTS + 2)[1:-1, None]
        ql = qa + lam * (qb - qa)
        gl = self.gaps(ql).min(axis=1)
        k = int(np.argmin(gl))
        if gl[k] < -PRECHECK_DIP:
            q, g, qk = None, float(gl[k]), ql[k]
        else:
            q = self.sample(qa, qb)
            k, g = self.min_gap(q)
            if g >= -1e-9:
                return [qb], [q], g
            if k % 8 == 0:  # found by the coarse pass: locate the deepest tick
                gg = self.gaps(q).min(axis=1)
                k = int(np.argmin(gg))
                g = float(gg[k])
            qk = q[k]
        if budget[0] <= 0:
            raise _Dip(g, qk)
        via = self.raised(qk, -g + max(self.c.height - self.c.margin, 0.01))
        if via is None:
            raise _Dip(g, qk, "the raised waypoint is out of reach or outside the joint limits")
        budget[0] -= 1
        k1, b1, g1 = self.move_box(qa, via, budget)
        k2, b2, g2 = self.move_box(via, qb, budget)
        return k1 + k2, b1 + b2, min(g1, g2)

    def plan(self, q0: np.ndarray, q1: np.ndarray) -> ClearTransfer:
        if self.cm is not None:
            d, j = self.distances(np.stack((q0, q1)))
            for i, what in enumerate(("start", "target")):
                if d[i] < self.cm.margin:
                    from layla_planner.collision import gap_text

                    a, b = self.cm.pair_of(int(j[i]))
                    raise TransferError(
                        f"no clear transfer: at its {what} (A1..A6 = {np.round(np.degrees((q0, q1)[i]), 1).tolist()}°) "
                        f"{a} collides with {b}: {gap_text(d[i])}"
                    )
            self.end_d = {q0.tobytes(): float(d[0]), q1.tobytes(): float(d[1])}
        g_ends = self.gaps(np.stack((q0, q1))).min(axis=1)
        clear0, clear1 = bool(g_ends[0] >= 0.0), bool(g_ends[1] >= 0.0)
        up0, up1 = self.up(q0), self.up(q1)
        cands: list[tuple[list[np.ndarray], list[str]]] = []
        if clear0 and clear1:
            cands.append(([q0, q1], ["move"]))
        if clear0 and up1 is not None:
            cands.append(([q0, up1, q1], ["move", "descend"]))
        if clear1 and up0 is not None:
            cands.append(([q0, up0, q1], ["retract", "move"]))
        if up0 is not None and up1 is not None:
            cands.append(([q0, up0, up1, q1], ["retract", "move", "descend"]))
        if not cands:
            which = " and ".join(w for w, u in (("start", up0), ("target", up1)) if u is None)
            raise TransferError(
                f"no clear transfer: the tool cannot be lifted to {self.z_up * 1e3:.0f} mm "
                f"(laminate frame) at the {which} (out of reach or joint limits)"
            )
        # drop zero-length segments (an end already at the clearance height), dedupe, order by time
        seen, ordered = set(), []
        for knots, roles in cands:
            ks, rs = [knots[0]], []
            for qn, r in zip(knots[1:], roles):
                if np.array_equal(qn, ks[-1]):
                    continue
                ks.append(qn)
                rs.append(r)
            key = tuple(np.concatenate(ks).round(12).tolist())
            if key in seen or not rs:
                continue
            seen.add(key)
            t = sum(_line_duration(a, b, self.limits) for a, b in zip(ks, ks[1:]))
            ordered.append((t, ks, rs))
        if not ordered:  # q0 == q1
            return self._result(q1[None, :].copy(), np.stack((q0, q1)), ("move",), (1,), "direct", 0, np.inf)
        ordered.sort(key=lambda c: c[0])
        worst: tuple[float, np.ndarray, str, int, float] | None = None

        def passes():
            """(vias allowed, candidate) in the order tried: every candidate as it is, then with
            vias, then lifted higher (wrist reorientations of a tilted tool swing the tip down)."""
            for vias_allowed in (0, self.c.max_vias):
                for _, ks, rs in ordered:
                    yield vias_allowed, ks, rs, False
            for extra in sorted(set(HIGHER_LIFTS) | set(self.obstacle_lifts())):
                h0 = self.raised(q0, self.z_up + extra - float(self.tip_z(q0[None])[0]))
                h1 = self.raised(q1, self.z_up + extra - float(self.tip_z(q1[None])[0]))
                if h0 is not None and h1 is not None:
                    yield self.c.max_vias, [q0, h0, h1, q1], ["retract", "move", "descend"], True

        for vias_allowed, ks, rs, higher in passes():
            budget = [vias_allowed]
            knots, blocks, roles, gmin = [ks[0]], [], [], np.inf
            try:
                for qa, qb, r in zip(ks, ks[1:], rs):
                    if r == "move":
                        kn, bl, g = self.move(qa, qb, budget)
                        knots += kn
                        blocks += bl
                        roles += ["move"] * len(bl)
                        gmin = min(gmin, g)
                    else:
                        q = self.sample(qa, qb)
                        if not self.check_vertical(qa, qb, q):
                            raise _Dip(
                                -np.inf, q[int(np.argmin(self.tip_z(q)))], f"the {r} would dip below its lower end"
                            )
                        if self.cm is not None:
                            k, gc, pair, dist = self.col_min(q, self.need(qa, qb))
                            if gc < -1e-9:
                                raise _Dip(gc, q[k], f"the {r} comes too close", pair, dist)
                        knots.append(qb)
                        blocks.append(q)
                        roles.append(r)
            except _Dip as d:
                if worst is None or d.gap > worst[0]:
                    worst = (d.gap, d.q, d.why, d.pair, d.dist)
                continue
            except TransferError as e:
                worst = worst or (-np.inf, qa, str(e), -1, np.nan)
                continue
            n_vias = vias_allowed - budget[0]
            kind = "raised" if (n_vias or higher) else ("direct" if len(rs) == 1 else "lifted")
            return self._result(
                np.concatenate(blocks),
                np.stack(knots),
                tuple(roles),
                tuple(len(b) for b in blocks),
                kind,
                n_vias,
                float(gmin),
            )
        gap, qw, why, pair, dist = worst if worst is not None else (-np.inf, q0, "", -1, np.nan)
        tip = self.box.to_laminate(self.points(qw[None])[0, 2])
        if pair >= 0 and self.cm is not None:
            from layla_planner.collision import gap_text

            a, b = self.cm.pair_of(pair)
            near = (
                f"{a} collides with {b} ({gap_text(dist)})"
                if dist < self.cm.margin
                else f"{a} would come {dist * 1e3:.1f} mm from {b} (safety.min_clearance {self.min_clear * 1e3:.0f} mm)"
            )
            what = f": {near}"
        else:
            what = f": the tool would come {-gap * 1e3:.1f} mm too close to the mold box" if np.isfinite(gap) else ""
        raise TransferError(
            "no clear transfer within the mold clearance"
            + (f" ({why})" if why else "")
            + what
            + f" near the tool tip at ({tip[0]:.3f}, {tip[1]:.3f}, {tip[2]:.3f}) m in the laminate frame "
            f"with A1..A6 = {np.round(np.degrees(qw), 1).tolist()}°"
        )

    def _result(self, q, knots, roles, ticks, kind, vias, gmin) -> ClearTransfer:
        """The ClearTransfer, with its closest pair over every sample when there is a model."""
        if self.cm is None:
            return ClearTransfer(q, knots, roles, ticks, kind, vias, gmin, self.dt)
        blocks = np.split(q, np.cumsum(ticks)[:-1])
        starts = np.concatenate(([0], np.cumsum(ticks)[:-1]))
        k, _, j, d = min((self.col_min(b, 0.0) for b in blocks), key=lambda r: r[3])
        at = int(starts[[n for n, b in enumerate(blocks) if self.col_min(b, 0.0)[3] == d][0]]) + k
        return ClearTransfer(q, knots, roles, ticks, kind, vias, gmin, self.dt, d, self.cm.pair_of(j), at)


class _Dip(Exception):
    def __init__(self, gap: float, q: np.ndarray, why: str = "", pair: int = -1, dist: float = np.nan) -> None:
        super().__init__(why)
        self.gap, self.q, self.why, self.pair, self.dist = gap, q, why, pair, dist


# --------------------------------------------------------------------------------------------
# Rejoining the plan after the robot held (issue 13)
# --------------------------------------------------------------------------------------------


def joint_arc(q_ticks: np.ndarray) -> np.ndarray:
    """Cumulative joint-space distance along sampled commands (n,), rad: a path parameter for
    any segment (a course's arc length s stands still on its lifts' rests, a transfer has none)."""
    q = np.asarray(q_ticks, float)
    return np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))))


def plan_rejoin(
    q_ticks: np.ndarray,
    h: int,
    dt: float,
    u_acc_max: float,
    u_jerk_max: float,
) -> tuple[np.ndarray, int]:
    """After the robot held at tick ``h`` of a segment (at rest there: several cycles without a
    reply it could take), a jerk-limited ramp along the same path from rest that rejoins the
    planned motion at a later tick ``j`` with its speed and acceleration; the segment then goes
    on with ticks ``j+1 …`` (delayed by the hold and the ramp, never faster than planned).

    The path parameter is the joint-space arc length u (:func:`joint_arc`); the ramp is a
    time-optimal 1-DOF ruckig profile from (u_h, 0, 0) to the plan's (u_j, u̇_j, ü_j)
    (:func:`tick_state`) with |ü| ≤ u_acc_max, |u⃛| ≤ u_jerk_max, stretched to whole ticks; the
    joints follow from the cubic spline q(u) through the segment's ticks. ``j`` is the first
    tick (at least h + 3) from which such a ramp moves monotonically along the path.

    Args:
        q_ticks (n, 6) rad: the segment's commands; h: tick the robot holds at (0 ≤ h < n − 1).
        dt: RSI cycle, s. u_acc_max (rad/s²), u_jerk_max (rad/s³): path bounds in u, e.g.
            :func:`path_stop_bounds` on (q, u).

    Returns:
        ``(q_ramp (m, 6), j)``: commands for the ticks after the hold, the last equal to q[j].

    Raises:
        TransferError: no tick of the segment can be rejoined within the bounds.
    """
    q = np.asarray(q_ticks, float)
    n = len(q)
    u = joint_arc(q)
    if not 0 <= h < n - 1 or u[-1] - u[h] <= 0.0:
        raise TransferError(f"nothing to rejoin after tick {h} of {n}")
    spl = None
    vmax = float(np.max(np.diff(u))) / dt * 1.0 + 1e-9
    # candidates: ticks further and further ahead, and last the next tick where the plan itself
    # is at rest (a via of a transfer, the segment's end), reached rest to rest
    step = np.diff(u)
    # at rest (a via of a transfer: rest-to-rest moves meet there), or nearly: a jerk-limited
    # start moves ~J·dt³/6 in its first tick, orders of magnitude below the cruising step
    rest = h + 1 + np.flatnonzero(step[h + 1 :] <= 1e-3 * float(step.max()))
    j_rest = int(rest[0]) if rest.size else n - 1
    cands = np.unique(np.clip(h + np.round(3 * 1.5 ** np.arange(30)).astype(int), h + 3, j_rest))
    for j in list(cands[cands < j_rest]) + [j_rest]:
        uj, vj, aj = (float(x) for x in tick_state(u[max(0, j - 3) : j + 1], dt))
        inp = InputParameter(1)
        inp.current_position, inp.current_velocity, inp.current_acceleration = [u[h]], [0.0], [0.0]
        inp.target_position, inp.target_velocity, inp.target_acceleration = [uj], [max(vj, 0.0)], [aj]
        inp.max_velocity = [max(vmax, vj * 1.001)]
        inp.max_acceleration = [max(u_acc_max, abs(aj) * 1.001)]
        inp.max_jerk = [u_jerk_max]
        try:
            traj = _calculate(inp, "rejoin")
            m = _n_ticks(traj.duration, dt)
            inp.minimum_duration = m * dt  # end on a tick
            traj = _calculate(inp, "rejoin")
        except TransferError:
            continue
        us = sample_ticks(traj, dt, m)[:, 0]
        us[-1] = uj
        if np.any(np.diff(np.concatenate(([u[h]], us))) < -1e-12) or us.max() > uj + 1e-12:
            continue  # it would back up or overshoot: rejoin later
        if spl is None:
            spl = _path_spline(q, u)
        qr = spl(us)
        qr[-1] = q[j]
        return qr, int(j)
    raise TransferError(f"no tick after {h} can be rejoined from rest within ü ≤ {u_acc_max:.4g}, u⃛ ≤ {u_jerk_max:.4g}")
