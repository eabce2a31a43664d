"""The daemon's own safety checks, whatever it was sent.

Two checks, both pure functions over arrays:

* :func:`validate_trajectory` — a course trajectory from the bus, before it is accepted: shape
  and byte lengths, RSI cycle, finite values, phase and laser codes, arc length, joint position
  limits, the velocity / acceleration / jerk a controller sees at the 4 ms ticks (backward
  differences, :func:`layla_planner.timing.tick_usage`, the course starting and ending at rest)
  and, optionally, that it starts where the robot is. Returns every problem found as text for
  people (degrees, °/s, °/s², °/s³), each naming the tick and the joint.
* :func:`check_commands` — a precomputed block of joint commands (a transfer, a stop, a slice of
  a course) before it is queued for streaming: position limits, the RSI AXISCORR window around
  the RSI start position, and velocity / acceleration / jerk by backward differences continuing
  from the last three commanded positions. Returns the first bad tick.

Joint values are controller axis values (A1..A6) in rad in and out; degrees only in messages.
Limits are compared with a relative tolerance of :data:`RATE_TOL` (ruckig profiles sampled at
4 ms reach their bounds to ≈ 10⁻⁹) and positions with :data:`POSITION_TOL` rad.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from layla_planner.robot import AXES, RobotModel
from layla_planner.timing import tick_usage
from layla_planner.trajectory import PHASES, Trajectory

__all__ = [
    "SafetyFault",
    "CommandCheck",
    "validate_trajectory",
    "check_commands",
    "AXES",
    "RATE_TOL",
    "POSITION_TOL",
    "SUPPORTED_VERSIONS",
]

#: Relative tolerance on the velocity, acceleration and jerk limits.
RATE_TOL = 1e-6
#: Tolerance on position limits and the AXISCORR window, rad.
POSITION_TOL = 1e-9
#: Tolerance on the arc length being non-decreasing, m.
S_TOL = 1e-9
#: Trajectory message versions this daemon understands.
SUPPORTED_VERSIONS = frozenset({1})
#: At most this many messages per kind of problem (the rest are counted in one line).
MAX_PER_KIND = 5

_KINDS = ("velocity", "acceleration", "jerk")
_UNITS = ("°/s", "°/s²", "°/s³")


class SafetyFault(RuntimeError):
    """A safety check failed; the message says what, where and by how much.

    Attributes:
        problems: every problem found (one string each).
        tick: the first bad tick (index into the checked array) if known.
    """

    def __init__(self, message: str, problems: list[str] | None = None, tick: int | None = None):
        super().__init__(message)
        self.problems = list(problems) if problems is not None else [message]
        self.tick = tick


@dataclass(frozen=True, slots=True)
class CommandCheck:
    """Result of :func:`check_commands`."""

    ok: bool
    first_bad: int | None = None
    """Index (row of the checked block) of the first bad command, None when ok."""
    message: str = ""
    """What is wrong at ``first_bad`` ('' when ok)."""
    joint: int | None = None
    """0-based joint of the problem at ``first_bad``."""

    def raise_if_bad(self) -> None:
        """Raise :class:`SafetyFault` with the message unless ok."""
        if not self.ok:
            raise SafetyFault(self.message, tick=self.first_bad)


def _limited(messages: list[str], kind: str, count: int) -> list[str]:
    if count > len(messages):
        messages = messages + [f"… and {count - len(messages)} more {kind} problems"]
    return messages


def _per_tick_joint(mask: np.ndarray, fmt, kind: str) -> list[str]:
    """Messages for the first MAX_PER_KIND True cells of a (n, 6) mask, in tick order."""
    idx = np.argwhere(mask)
    return _limited([fmt(int(k), int(j)) for k, j in idx[:MAX_PER_KIND]], kind, len(idx))


def validate_trajectory(
    traj: Trajectory, robot: RobotModel, *, dt: float = 0.004, start: np.ndarray | None = None, start_tol: float = 1e-3
) -> list[str]:
    """Every problem of a course trajectory that makes it unsafe or unusable (empty list = ok).

    Args:
        traj: the trajectory as received (msgspec Struct; its arrays are raw bytes).
        robot: the cell's robot (position limits rad; vel_max rad/s, acc_max rad/s²,
            jerk_max rad/s³).
        dt: the RSI cycle, s; the trajectory must be sampled at it.
        start: where the robot is (6,) rad; if given, q[0] must be within ``start_tol`` (rad) of
            it on every joint.

    Checks: supported version, robot name (when set), n ≥ 2, byte lengths consistent with n,
    dt, finite q / s / laser, phase codes in {0, 1, 2}, laser in [0, 1], s non-decreasing,
    positions within the limits, 4 ms velocity / acceleration / jerk within the limits with the
    robot at rest before the first and after the last tick, and the start. Messages name the
    tick, the joint (A1..A6), the value and the limit in degrees (°, °/s, °/s², °/s³); at most
    :data:`MAX_PER_KIND` per kind of problem (plus a count of the rest).
    """
    problems: list[str] = []
    if not isinstance(traj, Trajectory):
        return [f"not a trajectory: got {type(traj).__name__}"]
    if traj.version not in SUPPORTED_VERSIONS:
        problems.append(
            f"trajectory version {traj.version} is not supported (known: "
            f"{', '.join(map(str, sorted(SUPPORTED_VERSIONS)))})"
        )
    if traj.robot and traj.robot != robot.name:
        problems.append(f"trajectory was planned for robot '{traj.robot}', this cell has '{robot.name}'")
    if not (isinstance(traj.dt, (int, float)) and abs(float(traj.dt) - dt) <= 1e-9):
        problems.append(f"sampling step dt = {traj.dt!r} s is not the RSI cycle {dt} s")
    n = traj.n
    if not isinstance(n, int) or n < 2:
        problems.append(f"n = {n!r}: a trajectory needs at least 2 ticks")
        return problems
    sizes = {
        "q": (len(traj.q), n * 6 * 8),
        "phase": (len(traj.phase), n),
        "s": (len(traj.s), n * 8),
        "laser": (len(traj.laser), n * 8),
    }
    bad_sizes = [
        f"{name} has {got} bytes, expected {want} for n = {n}" for name, (got, want) in sizes.items() if got != want
    ]
    if bad_sizes:
        return problems + bad_sizes  # the arrays cannot be read; nothing else can be checked

    q = traj.q_array()
    s = traj.s_array()
    phase = traj.phase_array()
    laser = traj.laser_array()

    finite_q = np.isfinite(q)
    problems += _per_tick_joint(
        ~finite_q, lambda k, j: f"tick {k} {AXES[j]}: joint value {q[k, j]!r} is not finite", "joint value"
    )
    for name, arr in (("arc length s", s), ("laser", laser)):
        bad = np.flatnonzero(~np.isfinite(arr))
        problems += _limited([f"tick {k}: {name} {arr[k]!r} is not finite" for k in bad[:MAX_PER_KIND]], name, len(bad))
    bad = np.flatnonzero(phase > 2)
    problems += _limited(
        [
            f"tick {k}: phase code {int(phase[k])} is not one of 0, 1, 2 ({', '.join(PHASES)})"
            for k in bad[:MAX_PER_KIND]
        ],
        "phase",
        len(bad),
    )
    with np.errstate(invalid="ignore"):
        bad = np.flatnonzero((laser < 0.0) | (laser > 1.0))
    problems += _limited(
        [f"tick {k}: laser {laser[k]:g} is outside [0, 1]" for k in bad[:MAX_PER_KIND]], "laser", len(bad)
    )
    with np.errstate(invalid="ignore"):
        ds = np.diff(s)
        bad = np.flatnonzero(ds < -S_TOL) + 1
    problems += _limited(
        [
            f"tick {k}: arc length s goes back from {s[k - 1] * 1e3:.4f} mm to {s[k] * 1e3:.4f} mm"
            for k in bad[:MAX_PER_KIND]
        ],
        "arc length",
        len(bad),
    )

    lo, hi = robot.lower, robot.upper
    with np.errstate(invalid="ignore"):
        below = q < lo - POSITION_TOL
        above = q > hi + POSITION_TOL
    deg = np.degrees
    problems += _per_tick_joint(
        below | above,
        lambda k, j: (
            f"tick {k} {AXES[j]}: position {deg(q[k, j]):.4f}° is beyond the "
            f"{'lower' if below[k, j] else 'upper'} limit "
            f"{deg(lo[j] if below[k, j] else hi[j]):.4f}°"
        ),
        "position",
    )

    if finite_q.all():
        limits = (np.asarray(robot.vel_max, float), np.asarray(robot.acc_max, float), np.asarray(robot.jerk_max, float))
        usage = tick_usage(q, dt, *limits)  # (3, n, 6), |x| / limit at the newest sample
        for i in range(3):
            over = usage[i] > 1.0 + RATE_TOL
            if not over.any():
                continue
            problems += _per_tick_joint(
                over,
                lambda k, j, i=i: (
                    f"tick {k} {AXES[j]}: {_KINDS[i]} "
                    f"{deg(usage[i, k, j] * limits[i][j]):.4g} {_UNITS[i]} exceeds the limit "
                    f"{deg(limits[i][j]):.4g} {_UNITS[i]} ({100 * usage[i, k, j]:.0f} %)"
                ),
                _KINDS[i],
            )
    else:
        problems.append("velocity, acceleration and jerk not checked: joint values are not all finite")

    if start is not None:
        st = np.asarray(start, float).reshape(6)
        off = np.abs(q[0] - st)
        bad = np.flatnonzero(~(off <= start_tol))
        problems += [
            f"tick 0 {AXES[j]}: starts at {deg(q[0, j]):.4f}° but the robot is at "
            f"{deg(st[j]):.4f}° ({deg(off[j]):.4f}° apart, tolerance {deg(start_tol):.4f}°)"
            for j in bad
        ]
    return problems


def check_commands(
    q_cmd: np.ndarray,
    q_prev: np.ndarray,
    robot: RobotModel,
    rsi_start: np.ndarray,
    axiscorr_rad: float | np.ndarray,
    dt: float = 0.004,
) -> CommandCheck:
    """Check a block of joint commands before it is queued for streaming.

    Args:
        q_cmd: (K, 6) commands for the next K ticks, rad.
        q_prev: (3, 6) the last three commanded positions, oldest first, rad (at the start of a
            stream from rest: the current position three times).
        robot: position limits (rad) and vel_max / acc_max / jerk_max (rad/s, rad/s², rad/s³).
        rsi_start: (6,) joint position when RSI started, rad; the correction ``q − rsi_start``
            must stay within the AXISCORR window.
        axiscorr_rad: half-width of the AXISCORR window, rad (one value or six).
        dt: RSI cycle, s.

    Returns:
        :class:`CommandCheck` — ``first_bad`` is the first row of ``q_cmd`` that is not finite,
        beyond a position limit, outside the AXISCORR window, or whose backward-difference
        velocity, acceleration or jerk (over the rows before it, continuing from ``q_prev``)
        exceeds its limit; ``message`` says which joint, value and limit (degrees).
    """
    q = np.asarray(q_cmd, float)
    prev = np.asarray(q_prev, float)
    if q.ndim != 2 or q.shape[1] != 6 or prev.shape != (3, 6):
        return CommandCheck(
            False, 0, f"bad command block shapes: q_cmd {q.shape}, q_prev {prev.shape} (need (K, 6) and (3, 6))"
        )
    if len(q) == 0:
        return CommandCheck(True)
    start = np.asarray(rsi_start, float).reshape(6)
    win = np.broadcast_to(np.asarray(axiscorr_rad, float), (6,))
    qq = np.concatenate((prev, q))
    with np.errstate(invalid="ignore"):
        v = np.diff(qq, axis=0) / dt  # rows 2.. (K+2): v[r] ends at qq[r+1]
        a = np.diff(v, axis=0) / dt  # a[r] ends at qq[r+2]
        j = np.diff(a, axis=0) / dt  # j[r] ends at qq[r+3] = q[r]
        v, a = v[2:], a[1:]
        corr = q - start
        deg = np.degrees
        lo, hi = robot.lower, robot.upper
        vmax, amax, jmax = (np.asarray(x, float) for x in (robot.vel_max, robot.acc_max, robot.jerk_max))
        # checks in order of precedence at one tick; each (K, 6) bool and a message maker
        checks = (
            (
                ~np.isfinite(q) | ~np.isfinite(v) | ~np.isfinite(a) | ~np.isfinite(j),
                lambda k, i: f"command {k} {AXES[i]}: value {q[k, i]!r} is not finite",
            ),
            (
                q < lo - POSITION_TOL,
                lambda k, i: f"command {k} {AXES[i]}: {deg(q[k, i]):.4f}° is below the lower limit {deg(lo[i]):.4f}°",
            ),
            (
                q > hi + POSITION_TOL,
                lambda k, i: f"command {k} {AXES[i]}: {deg(q[k, i]):.4f}° is above the upper limit {deg(hi[i]):.4f}°",
            ),
            (
                np.abs(corr) > win + POSITION_TOL,
                lambda k, i: (
                    f"command {k} {AXES[i]}: correction {deg(corr[k, i]):+.4f}° from the RSI "
                    f"start {deg(start[i]):.4f}° is outside the AXISCORR window ±{deg(win[i]):.4f}°"
                ),
            ),
            (
                np.abs(v) > vmax * (1.0 + RATE_TOL),
                lambda k, i: (
                    f"command {k} {AXES[i]}: velocity {deg(v[k, i]):.4g} °/s exceeds the limit {deg(vmax[i]):.4g} °/s"
                ),
            ),
            (
                np.abs(a) > amax * (1.0 + RATE_TOL),
                lambda k, i: (
                    f"command {k} {AXES[i]}: acceleration {deg(a[k, i]):.4g} °/s² exceeds "
                    f"the limit {deg(amax[i]):.4g} °/s²"
                ),
            ),
            (
                np.abs(j) > jmax * (1.0 + RATE_TOL),
                lambda k, i: (
                    f"command {k} {AXES[i]}: jerk {deg(j[k, i]):.4g} °/s³ exceeds the limit {deg(jmax[i]):.4g} °/s³"
                ),
            ),
        )
    first = None
    for mask, _ in checks:
        rows = np.flatnonzero(mask.any(axis=1))
        if rows.size and (first is None or rows[0] < first):
            first = int(rows[0])
    if first is None:
        return CommandCheck(True)
    for mask, fmt in checks:
        if mask[first].any():
            i = int(np.flatnonzero(mask[first])[0])
            return CommandCheck(False, first, fmt(first, i), i)
    raise AssertionError("unreachable")  # pragma: no cover
