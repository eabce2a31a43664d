"""Time law s(t) along a fixed path: constant laydown speed, jerk-limited ramps (ruckig).

Along a fixed joint path q(s), at path speed ṡ, acceleration s̈ and jerk s⃛:

    q̇ = q′ ṡ,   q̈ = q″ ṡ² + q′ s̈,   q⃛ = q‴ ṡ³ + 3 q″ ṡ s̈ + q′ s⃛.

At constant speed v (s̈ = s⃛ = 0) velocity scales with v, acceleration with v², jerk with v³,
so the largest constant speed within the limits follows in closed form from the largest |q′|,
|q″|, |q‴| along the path — no trial and error. The ramps from rest to v (approach) and from v
to rest (retract) are time-optimal jerk-limited 1-DOF ruckig profiles on s, with path
acceleration and jerk bounds derived from what the joint limits leave over at speed v.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .jerk_profile import InputParameter, RuckigError, Trajectory, calculate, sample

#: Fraction of each joint limit the constant-speed part may use.
SPEED_MARGIN = 0.9
#: Fraction of each limit the ramps may use in total (the 4 ms check guards the rest).
RAMP_MARGIN = 0.95
#: Upper bounds for the path ramps (m/s², m/s³), so ramps stay gentle where limits are far.
RAMP_ACC_CAP = 1.0
RAMP_JERK_CAP = 10.0


class TimingError(ValueError):
    """No feasible time law (e.g. approach too short for the ramp)."""


@dataclass(frozen=True)
class SpeedLimit:
    """The largest constant speed within the limits, and what sets it."""

    speed: float
    """m/s."""
    joint: int
    """0-based index of the limiting joint."""
    kind: str
    """'velocity', 'acceleration' or 'jerk'."""
    s: float
    """Arc length where the limit is tightest, m."""


def path_derivatives(s: np.ndarray, q: np.ndarray, h: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """q′, q″, q‴ (n, 6) of joint samples q (n, 6) on a uniform arc-length grid s (n,).

    Compact central differences (second-order accurate, stencils of 3, 3 and 5 samples, so a
    peak is not smeared as repeated first differences would); the two samples at each end take
    the nearest interior value. The samples are exact IK of a C⁴ path, so this is accurate to
    O(h²) with h the grid step (m; default s[1] − s[0]: give the whole grid's when s is a piece
    of it, so that the interior values are the whole grid's).
    """
    h = float(s[1] - s[0]) if h is None else float(h)
    n = len(q)
    d1 = np.empty_like(q)
    d2 = np.empty_like(q)
    d3 = np.empty_like(q)
    d1[1:-1] = (q[2:] - q[:-2]) / (2 * h)
    d1[0], d1[-1] = (q[1] - q[0]) / h, (q[-1] - q[-2]) / h
    d2[1:-1] = (q[2:] - 2 * q[1:-1] + q[:-2]) / (h * h)
    d2[0], d2[-1] = d2[1], d2[-2]
    if n >= 5:
        d3[2:-2] = (q[4:] - 2 * q[3:-1] + 2 * q[1:-3] - q[:-4]) / (2 * h**3)
        d3[:2], d3[-2:] = d3[2], d3[-3]
    else:
        d3[:] = 0.0
    return d1, d2, d3


def max_constant_speed(
    s: np.ndarray,
    d1: np.ndarray,
    d2: np.ndarray,
    d3: np.ndarray,
    vel_max: np.ndarray,
    acc_max: np.ndarray,
    jerk_max: np.ndarray,
    margin: float = SPEED_MARGIN,
) -> SpeedLimit:
    """Largest v with |q′|v ≤ m·v̄, |q″|v² ≤ m·ā, |q‴|v³ ≤ m·j̄ at every sample (closed form)."""
    tiny = 1e-12
    cand = np.stack(
        [
            margin * vel_max / np.maximum(np.abs(d1), tiny),
            np.sqrt(margin * acc_max / np.maximum(np.abs(d2), tiny)),
            np.cbrt(margin * jerk_max / np.maximum(np.abs(d3), tiny)),
        ]
    )  # (3, n, 6)
    flat = int(np.argmin(cand))
    kind, i, j = np.unravel_index(flat, cand.shape)
    return SpeedLimit(float(cand[kind, i, j]), int(j), ("velocity", "acceleration", "jerk")[kind], float(s[i]))


def ramp_bounds(
    d1: np.ndarray,
    d2: np.ndarray,
    d3: np.ndarray,
    v: float,
    acc_max: np.ndarray,
    jerk_max: np.ndarray,
    margin: float = RAMP_MARGIN,
) -> tuple[float, float]:
    """Path acceleration A (m/s²) and jerk J (m/s³) bounds for a ramp up to speed v on a segment.

    With ṡ ≤ v, |s̈| ≤ A, |s⃛| ≤ J the joint acceleration is at most |q″|v² + |q′|A and the
    jerk at most |q‴|v³ + 3|q″|vA + |q′|J. A takes what the acceleration limits leave, but at
    most half of what the jerk limits leave (the other half is J's); both are capped by
    RAMP_ACC_CAP / RAMP_JERK_CAP. A non-positive result means v is too high for this segment.
    """
    a1 = np.maximum(np.abs(d1).max(axis=0), 1e-12)
    a2 = np.abs(d2).max(axis=0)
    a3 = np.abs(d3).max(axis=0)
    acc_left = margin * acc_max - a2 * v * v
    jerk_left = margin * jerk_max - a3 * v**3
    A = float(np.min(acc_left / a1))
    A = min(A, float(np.min(0.5 * jerk_left / np.maximum(3.0 * a2 * v, 1e-12))), RAMP_ACC_CAP)
    J = float(np.min((jerk_left - 3.0 * a2 * v * max(A, 0.0)) / a1))
    return A, min(J, RAMP_JERK_CAP)


def _ramp(distance: float, v0: float, v1: float, vmax: float, A: float, J: float) -> Trajectory:
    """Time-optimal 1-DOF profile covering ``distance`` from speed v0 to v1 (rest-to-rest ok)."""
    inp = InputParameter(1)
    inp.current_position = [0.0]
    inp.current_velocity = [v0]
    inp.current_acceleration = [0.0]
    inp.target_position = [distance]
    inp.target_velocity = [v1]
    inp.target_acceleration = [0.0]
    inp.max_velocity = [vmax]
    inp.max_acceleration = [A]
    inp.max_jerk = [J]
    try:
        traj = calculate(inp)
    except RuckigError as e:
        raise TimingError(f"ruckig could not compute the ramp ({e})") from None
    ext = traj.position_extrema[0]
    if ext.min < -1e-9 or ext.max > distance + 1e-9:
        raise TimingError("the approach/retract segment is too short for the speed ramp")
    return traj


@dataclass(frozen=True)
class TimeLaw:
    """s(t) on [s_start, s_end]: ramp up (approach), constant speed, ramp down (retract)."""

    s_start: float
    s_end: float
    s_cruise0: float
    """Where the approach ramp ends (m); ramp-up profile covers [s_start, s_cruise0]."""
    s_cruise1: float
    """Where the retract ramp starts."""
    speed: float
    up: Trajectory
    down: Trajectory

    @property
    def t_cruise0(self) -> float:
        return float(self.up.duration)

    @property
    def t_cruise1(self) -> float:
        return self.t_cruise0 + (self.s_cruise1 - self.s_cruise0) / self.speed

    @property
    def duration(self) -> float:
        return self.t_cruise1 + float(self.down.duration)

    def sample(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t, s, ṡ) at t = 0, dt, 2 dt, … up to and including the first tick at or past the end
        (which holds the final state)."""
        n = int(np.ceil(self.duration / dt - 1e-9)) + 1
        t = np.arange(n) * dt
        s = np.empty(n)
        sd = np.empty(n)
        t0, t1 = self.t_cruise0, self.t_cruise1
        up = t < t0
        down = t > t1
        mid = ~(up | down)
        s[mid] = self.s_cruise0 + self.speed * (t[mid] - t0)
        sd[mid] = self.speed
        s[up], sd[up] = (x[:, 0] for x in sample(self.up, t[up])[:2])
        s[up] += self.s_start
        s[down], sd[down] = (x[:, 0] for x in sample(self.down, np.minimum(t[down] - t1, self.down.duration))[:2])
        s[down] += self.s_cruise1
        s[-1] = min(s[-1], self.s_end)
        return t, s, sd


def plan_time_law(
    s_start: float,
    s_cruise0: float,
    s_cruise1: float,
    s_end: float,
    speed: float,
    ramp_up: tuple[float, float],
    ramp_down: tuple[float, float],
) -> TimeLaw:
    """Time law with constant ``speed`` on [s_cruise0, s_cruise1] and ruckig ramps outside.

    Args:
        ramp_up, ramp_down: (A, J) path acceleration and jerk bounds of the ramps.
    Raises:
        TimingError: a ramp segment is too short for these bounds.
    """
    if min(ramp_up + ramp_down) <= 0:
        raise TimingError("no acceleration left for the speed ramps at this laydown speed")
    up = _ramp(s_cruise0 - s_start, 0.0, speed, speed, *ramp_up)
    down = _ramp(s_end - s_cruise1, speed, 0.0, speed, *ramp_down)
    return TimeLaw(s_start, s_end, s_cruise0, s_cruise1, speed, up, down)


def tick_usage(q: np.ndarray, dt: float, vel_max: np.ndarray, acc_max: np.ndarray, jerk_max: np.ndarray) -> np.ndarray:
    """Share of each limit used at every tick: (3, n, 6) for velocity, acceleration, jerk.

    Backward differences of the samples q (n, 6) at step dt, as a controller monitoring the
    commanded positions sees them, with the robot at rest before the first and after the last
    sample (the differences that reach into that rest are folded onto the first/last tick).
    """
    n = len(q)
    qp = np.concatenate((np.repeat(q[:1], 3, axis=0), q, np.repeat(q[-1:], 3, axis=0)))
    out = np.empty((3, n, q.shape[1]))
    x = qp
    for order, lim in enumerate((vel_max, acc_max, jerk_max)):
        x = np.diff(x, axis=0) / dt  # row r of the order-th difference ends at padded sample r+order+1
        u = np.abs(x) / lim
        off = 2 - order  # row of the difference ending at q[0]
        out[order] = u[off : off + n]
        if off > 0:
            out[order, 0] = np.maximum(out[order, 0], u[:off].max(axis=0))
        out[order, -1] = np.maximum(out[order, -1], u[off + n :].max(axis=0))
    return out


def finite_difference_peaks(q: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-joint peak |velocity|, |acceleration|, |jerk| of samples q (n, 6) at step dt
    (backward differences, as a controller monitoring commanded positions sees them)."""
    v = np.diff(q, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    j = np.diff(a, axis=0) / dt
    z = np.zeros(q.shape[1])
    return (
        np.abs(v).max(axis=0) if len(v) else z,
        np.abs(a).max(axis=0) if len(a) else z,
        np.abs(j).max(axis=0) if len(j) else z,
    )
