"""An independent limit oracle for tests: peak velocity, acceleration and jerk by plain np.diff.

Deliberately shares no code with :mod:`layla_planner.timing` (whose ``tick_usage`` the planner,
``verify``, the daemon's safety checks and ``layla report`` all use), so a test that judges a
stream with :func:`fd_usage` does not inherit a mistake made there.

Convention (as a controller monitoring commanded positions sees them): the backward difference
of order m ending at sample k uses samples k-m .. k, at step dt. ``history`` rows are samples
sent before ``q``; differences that reach into them count, differences wholly inside them do not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KINDS = ("velocity", "acceleration", "jerk")
_UNITS = ("°/s", "°/s²", "°/s³")


@dataclass(frozen=True)
class FdUsage:
    """What :func:`fd_usage` found.

    Attributes:
        peak: (3, J) per joint the peak |velocity| (rad/s), |acceleration| (rad/s²) and
            |jerk| (rad/s³) over the differences that count.
        usage: (3,) the largest share of its limit any joint uses, per kind (1.0 = at the limit).
        tick: (3,) row of ``q`` where that share is reached (the newest sample of the stencil),
            -1 when no difference of that order counts.
        joint: (3,) 0-based joint index of that share, -1 when none.
        limits: (3, J) the limits used, rad/s, rad/s², rad/s³.
    """

    peak: np.ndarray
    usage: np.ndarray
    tick: np.ndarray
    joint: np.ndarray
    limits: np.ndarray

    def within(self, rel_tol: float = 1e-6) -> bool:
        """True if no limit is exceeded by more than ``rel_tol`` (relative)."""
        return bool(np.all(self.usage <= 1.0 + rel_tol))

    def __str__(self) -> str:
        parts = []
        for i, kind in enumerate(KINDS):
            if self.tick[i] < 0:
                parts.append(f"{kind}: no difference")
                continue
            j = int(self.joint[i])
            parts.append(
                f"{kind} {100 * self.usage[i]:.2f} % of the limit at tick {int(self.tick[i])} "
                f"A{j + 1} ({np.degrees(self.usage[i] * self.limits[i, j]):.5g} {_UNITS[i]} "
                f"vs {np.degrees(self.limits[i, j]):.5g})"
            )
        return "; ".join(parts)


def fd_usage(q, dt: float, vmax, amax, jmax, history=None, ignore=None) -> FdUsage:
    """Peak |v|, |a|, |j| of joint samples by backward finite differences (np.diff only).

    Args:
        q: (n, J) joint positions at step ``dt``, rad (e.g. the commanded axes of the
            emulator's tick log, converted to rad).
        dt: sample step, s (0.004 for RSI).
        vmax, amax, jmax: (J,) or scalar limits, rad/s, rad/s², rad/s³.
        history: optional (h, J) samples before ``q[0]``, oldest first (e.g. the last three
            commands already sent, or ``q[0]`` three times for "at rest before"). Differences
            ending at a row of ``q`` reach into it; differences ending inside it are not counted.
        ignore: optional (n,) bool, True for rows of ``q`` to leave out (e.g. cycles the robot
            itself held): every difference whose stencil touches such a row is not counted.

    Returns:
        :class:`FdUsage`; ``str()`` of it names tick, joint and value of each peak.
    """
    q = np.asarray(q, float)
    if q.ndim != 2:
        raise ValueError(f"q must be (n, J), got shape {q.shape}")
    h = np.zeros((0, q.shape[1])) if history is None else np.asarray(history, float).reshape(-1, q.shape[1])
    x = np.concatenate((h, q))
    skip = np.zeros(len(x), bool)
    skip[: len(h)] = True  # a stencil may reach into history, but must end in q
    drop = np.zeros(len(x), bool)
    if ignore is not None:
        ign = np.asarray(ignore, bool).reshape(len(q))
        drop[len(h) :] = ign
    lim = np.stack([np.broadcast_to(np.asarray(v, float), (q.shape[1],)) for v in (vmax, amax, jmax)])
    peak = np.zeros((3, q.shape[1]))
    usage = np.zeros(3)
    tick = np.full(3, -1)
    joint = np.full(3, -1)
    d = x
    touched = drop.copy()
    for m in range(3):
        d = np.diff(d, axis=0) / dt  # row r ends at x[r + m + 1]
        touched = touched[1:] | touched[:-1]  # stencil x[r .. r+m+1] touches a dropped row
        end = np.arange(len(d)) + m + 1
        keep = ~skip[end] & ~touched
        if not keep.any():
            continue
        a = np.abs(d[keep])
        peak[m] = a.max(axis=0)
        r = a / lim[m]
        flat = int(np.argmax(r))
        row, j = divmod(flat, r.shape[1])
        usage[m] = r[row, j]
        tick[m] = int(end[keep][row]) - len(h)
        joint[m] = j
    return FdUsage(peak, usage, tick, joint, lim)
