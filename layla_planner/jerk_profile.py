"""All of LayLa's use of ruckig: calculate a time-optimal jerk-limited trajectory, sample it.

ruckig (one parameter object in, a :class:`~ruckig.Result` and a :class:`~ruckig.Trajectory`
out) plans the speed ramps of a course (:mod:`layla_planner.timing`), the transfers, stops and
rejoins (:mod:`layla_planner.transfer`). Its Python binding samples one instant per call
(``Trajectory.at_time``, ≈ 1.5–2.5 µs); :func:`sample` evaluates a whole array of instants at
once from the trajectory's profiles, which are what ``at_time`` integrates:

* per degree of freedom, an optional *brake* pre-trajectory of up to two constant-jerk
  segments (when the start state is outside the limits), then seven constant-jerk phases with
  durations ``t[i]``, jerks ``j[i]`` and the state ``p[i], v[i], a[i]`` at the start of each;
* past its own end a DOF continues from its final state with zero jerk, as ``at_time`` does.

Units are those of the input (LayLa: rad or m, and seconds). Trajectories with an *accel*
pre-trajectory (ruckig's velocity-limit recovery, which LayLa's inputs do not produce) are
sampled with ``at_time``, point by point.
"""

from __future__ import annotations

import numpy as np
from ruckig import ControlInterface, InputParameter, Result, Ruckig, Synchronization, Trajectory

__all__ = [
    "ControlInterface",
    "InputParameter",
    "Synchronization",
    "Trajectory",
    "RuckigError",
    "calculate",
    "sample",
    "sample_ticks",
]

_OK = (Result.Working, Result.Finished)


class RuckigError(ValueError):
    """ruckig found no trajectory for the input; the message names ruckig's result."""


def calculate(inp: InputParameter) -> Trajectory:
    """The time-optimal trajectory for ``inp`` (its ``degrees_of_freedom``).

    Raises:
        RuckigError: the input is invalid or has no solution (message: ruckig's reason).
    """
    dofs = inp.degrees_of_freedom
    traj = Trajectory(dofs)
    try:
        res = Ruckig(dofs).calculate(inp, traj)
    except Exception as e:  # ruckig raises RuntimeError on some invalid inputs
        raise RuckigError(str(e)) from None
    if res not in _OK:
        raise RuckigError(res.name)
    return traj


def _segments(prof) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Start times, start states (p, v, a) and jerks of one DOF's constant-jerk segments, the
    brake segments first and the final state (zero jerk, open-ended) last."""
    t_main = np.asarray(prof.t, float)
    j_main = np.asarray(prof.j, float)
    # the states at the 8 phase boundaries: the last is the final state (``pf`` is not set by
    # the velocity interface)
    p, v, a = (np.asarray(x, float) for x in (prof.p, prof.v, prof.a))
    dur, jerk, p0, v0, a0 = [t_main], [j_main], [p[:7]], [v[:7]], [a[:7]]
    b = prof.brake
    if b is not None and b.duration > 0.0:
        bt = np.asarray(b.t, float)
        keep = bt > 0.0
        dur.insert(0, bt[keep])
        jerk.insert(0, np.asarray(b.j, float)[keep])
        p0.insert(0, np.asarray(b.p, float)[keep])
        v0.insert(0, np.asarray(b.v, float)[keep])
        a0.insert(0, np.asarray(b.a, float)[keep])
    dur_all = np.concatenate(dur)
    starts = np.concatenate(([0.0], np.cumsum(dur_all)))
    return (
        starts,
        np.concatenate(p0 + [p[7:]]),
        np.concatenate(v0 + [v[7:]]),
        np.concatenate(a0 + [a[7:]]),
        np.concatenate(jerk + [[0.0]]),
    )


def _evaluate(traj: Trajectory, t: np.ndarray, with_derivatives: bool) -> list[np.ndarray]:
    t = np.maximum(np.asarray(t, float).reshape(-1), 0.0)
    dofs = traj.degrees_of_freedom
    profs = traj.profiles[0]  # one copy out of the binding (each access copies them all)
    if any(p.accel is not None and p.accel.duration > 0.0 for p in profs):
        states = [traj.at_time(float(x)) for x in t]
        return [np.array([s[k] for s in states], float).reshape(len(t), dofs) for k in range(3)]
    out = [np.empty((len(t), dofs)) for _ in range(3 if with_derivatives else 1)]
    for d, prof in enumerate(profs):
        starts, p0, v0, a0, jerk = _segments(prof)
        i = np.searchsorted(starts, t, side="right") - 1
        tau = t - starts[i]
        j, a, v = jerk[i], a0[i], v0[i]
        out[0][:, d] = p0[i] + tau * (v + tau * (a / 2.0 + tau * j / 6.0))
        if with_derivatives:
            out[1][:, d] = v + tau * (a + tau * j / 2.0)
            out[2][:, d] = a + tau * j
    return out


def sample(traj: Trajectory, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity and acceleration, each (n, dofs), of ``traj`` at the times t (n,), s.

    Times before 0 are taken as 0; past the duration each DOF continues from its final state
    (as ``Trajectory.at_time``)."""
    pos, vel, acc = _evaluate(traj, t, True)
    return pos, vel, acc


def sample_ticks(traj: Trajectory, dt: float, k: int) -> np.ndarray:
    """Positions (k, dofs) at the ticks t = dt, 2·dt, …, k·dt (past the end: the final state
    continued), s."""
    return _evaluate(traj, dt * np.arange(1, k + 1), False)[0]
