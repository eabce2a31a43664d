"""Time left in the layer being laid (``Status.layer_left``, ``layla status``): from the plans
the daemon holds, estimated where a course of the layer is not planned yet.

The layer is the current course's (source, layer), else the next pending job's; its courses
left are the courses in the stream (playing and prepared behind it: their own samples, exact)
and the pending jobs that follow in queue order while they belong to that layer (the robot
leaves the layer at the first job of another). A pending job counts

* its planned duration (approach, deposit, retract: ``TrajectoryInfo.duration``) when its
  trajectory is stored, else its waypoints' length at the laydown speed plus the approach and
  retract of a typical planned course (the mean of those known, else :data:`DEFAULT_ENDS_S`) —
  an estimate;
* plus a typical transfer before it: the mean of the transfers the daemon prepared (else
  :data:`DEFAULT_TRANSFER_S`). Transfers are planned only when a course is prepared, so that
  part is always the mean; the figure is marked an estimate only where a course is not planned.

Pure functions (no queue, no clock); the daemon's status task gathers their inputs off the reply
path.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import msgspec
import numpy as np

from layla_planner.trajectory import decode

#: Transfer time (s) assumed before the daemon prepared any transfer (the demo's are 3–5 s).
DEFAULT_TRANSFER_S = 3.0
#: Approach + retract time (s) of a course assumed before any course is planned.
DEFAULT_ENDS_S = 1.5


class PendingCourse(msgspec.Struct, frozen=True):
    """A job of the layer not in the stream yet: its planned duration (s) or None, and its
    waypoints' length (m) or None."""

    duration: float | None
    length: float | None


def polyline_length(points: bytes) -> float:
    """Length (m) of a course's waypoints (``<f8`` (N, 3) bytes, as the queue stores them)."""
    p = np.frombuffer(points, "<f8").reshape(-1, 3)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def typical_ends(planned: Iterable[tuple[float, float, float]]) -> float:
    """Mean approach + retract time (s) of planned courses given as (duration s, deposit length
    m, laydown speed m/s); :data:`DEFAULT_ENDS_S` when there is none."""
    ends = [d - length / v for d, length, v in planned if v > 0 and d > 0]
    return float(np.mean(ends)) if ends else DEFAULT_ENDS_S


def typical_transfer(durations: Sequence[float]) -> float:
    """Mean of the transfer durations (s) seen, :data:`DEFAULT_TRANSFER_S` when none."""
    return float(np.mean(durations)) if len(durations) else DEFAULT_TRANSFER_S


def pending_time(courses: Sequence[PendingCourse], speed: float, ends: float, transfer: float) -> tuple[float, int]:
    """Time (s) the pending courses take, each after a ``transfer``, and how many of them were
    estimated (not planned: waypoints' length at ``speed`` m/s plus ``ends`` s; a course of
    unknown length counts its ends only)."""
    total, estimated = 0.0, 0
    for c in courses:
        if c.duration is not None:
            total += transfer + c.duration
        else:
            estimated += 1
            total += transfer + ends + (c.length or 0.0) / speed
    return total, estimated


def stream_time(segments: Sequence[tuple[int, int | None]], dt: float) -> float:
    """Time (s) left in the stream's segments of the layer: (samples, index of the sample
    playing or None when not started) each, ``dt`` s per sample; pauses not counted."""
    left = 0
    for n, playing in segments:
        left += n if playing is None else max(n - 1 - playing, 0)
    return left * dt


def plan_figures(blob: bytes) -> tuple[float, float, float]:
    """(duration s, deposit length m, laydown speed m/s) of an encoded trajectory."""
    info = decode(blob).info
    return info.duration, info.length, info.laydown_speed
