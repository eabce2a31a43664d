"""Checking what clients send the daemon (``layla/<cell>/cmd/<verb>``), before anything runs.

Pure functions, run by the daemon's command threads (never on the event loop with the reply
path): the payload size is capped (:func:`size_limit`, checked before the bytes are even
copied), the payload must decode as the verb's Struct with no unknown field, its ``version``
must be :data:`layla_planner.messages.VERSION`, and the verbs that move the robot or change the
queue (:data:`layla_daemon.auth.PROTECTED_VERBS`) must carry the operator token. An enqueue is
decoded course by course (each one a short call: the GIL is never held for long) and every
course is checked (:func:`check_course`). Anything wrong raises :class:`Refused` with a message
for the operator; :func:`escape` makes client text safe to show and log.
"""

from __future__ import annotations

import re

import msgspec
import numpy as np

from layla_planner import bus
from layla_planner.messages import (
    VERSION,
    CancelRequest,
    Command,
    CourseData,
    Empty,
    EnqueueRequest,
    QueueRequest,
    ResetRequest,
)

from .auth import PROTECTED_VERBS, token_ok

#: The Struct each verb's payload must decode as.
VERB_TYPES: dict[str, type] = {
    "enqueue": EnqueueRequest,
    "queue": QueueRequest,
    "status": Empty,
    "pause": Command,
    "resume": Command,
    "abort": Command,
    "cancel": CancelRequest,
    "reset": ResetRequest,
}
#: Largest |coordinate| of a waypoint the daemon sends to the planner, m (a cell is a few metres).
MAX_COORD = 100.0
#: Most waypoints in one course.
MAX_POINTS = 2_000_000
#: Most job ids one cancel may name.
MAX_CANCEL_IDS = 100_000

_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f\u2028\u2029]")


class Refused(Exception):
    """A command the daemon does not run; ``str()`` is the reason, for the operator."""


def escape(text: str, limit: int = 300) -> str:
    """``text`` with control characters escaped (``\\n`` → ``\\x0a``), cut to ``limit`` chars."""
    out = _CONTROL.sub(lambda m: f"\\x{ord(m.group()):02x}", str(text))
    return out if len(out) <= limit else out[:limit] + "…"


def size_limit(verb: str, commands) -> int:
    """Largest payload of ``verb``, bytes (``commands``: the cell's ``CommandsConfig``)."""
    return commands.max_enqueue_bytes if verb == "enqueue" else commands.max_command_bytes


class _EnqueueHead(Command, kw_only=True):
    """An enqueue with its courses left encoded (decoded one by one after the token check)."""

    items: list[msgspec.Raw] = msgspec.field(default_factory=list)


_EnqueueHead.__name__ = "EnqueueRequest"  # what decode errors call it: the message the client sent


def _decode(data: bytes, type_: type, what: str):
    try:
        return bus.unpack(data, type_)
    except bus.BusDecodeError as e:
        raise Refused(f"{what}: {escape(str(e), 200)}") from None


def decode_command(verb: str, data: bytes, token: str | None):
    """The checked request of ``verb`` from its payload ``data``; raises :class:`Refused`.

    ``token``: the cell's operator token (``None``: not checked). An enqueue comes back as an
    :class:`EnqueueRequest` whose items are checked :class:`CourseData`.
    """
    type_ = VERB_TYPES.get(verb)
    if type_ is None:
        raise Refused(f"unknown command {escape(verb, 40)!r}")
    head_type = _EnqueueHead if verb == "enqueue" else type_
    msg = _decode(data, head_type, f"{verb} request")
    if msg.version != VERSION:
        raise Refused(
            f"{verb}: message version {msg.version} is not the one this daemon speaks "
            f"({VERSION}): use a `layla` of the same release as the daemon"
        )
    if verb in PROTECTED_VERBS and token is not None:
        if not msg.token:
            raise Refused(
                f"{verb} needs the cell's operator token and none was sent: only the cell's "
                "operators may move the robot or change the queue (status and queue are open)"
            )
        if not token_ok(msg.token, token):
            raise Refused(f"{verb}: wrong operator token (is the token file of this cell's daemon?)")
    if verb != "enqueue":
        if verb == "queue" and len(msg.ids) > MAX_CANCEL_IDS:
            raise Refused(f"queue: {len(msg.ids)} job ids, at most {MAX_CANCEL_IDS}")
        if verb == "cancel":
            if not msg.all and not msg.ids:
                raise Refused("cancel: name the jobs to cancel, or all")
            if len(msg.ids) > MAX_CANCEL_IDS:
                raise Refused(f"cancel: {len(msg.ids)} job ids, at most {MAX_CANCEL_IDS} in one command")
            if any(i < 1 for i in msg.ids):
                raise Refused("cancel: job ids are positive integers")
        return msg
    items = []
    problems = []
    for i, raw in enumerate(msg.items):
        item = _decode(raw, CourseData, f"enqueue request, course {i + 1}")
        why = check_course(item)
        if why:
            problems.append(f"course {i + 1} ({escape(item.source, 120)} L{item.layer} C{item.course}): {why}")
            if len(problems) >= 5:
                break
        items.append(item)
    if problems:
        raise Refused("enqueue refused, nothing queued: " + "; ".join(problems))
    if not items:
        raise Refused("enqueue: no courses in the request")
    return EnqueueRequest(version=msg.version, token=msg.token, client=msg.client, items=items)


def check_course(c: CourseData) -> str:
    """Why the course data cannot be queued ('' when it can). Checks shapes and types only:
    whether the planner can plan it is the planner's verdict (a far-off waypoint fails that job)."""
    if not c.source or len(c.source) > 4096:
        return "the source name must be 1…4096 characters"
    for name, v in (("layer", c.layer), ("course", c.course)):
        if not 0 <= v < 2**31:
            return f"{name} {v} is not a non-negative 32-bit integer"
    if len(c.points) % 24:
        return f"points are {len(c.points)} bytes, not a multiple of 24 (N × 3 float64)"
    n = len(c.points) // 24
    if n < 2:
        return f"{n} waypoint(s): a course needs at least 2"
    if n > MAX_POINTS:
        return f"{n} waypoints, at most {MAX_POINTS}"
    if c.normals is not None and len(c.normals) != len(c.points):
        return f"normals are {len(c.normals)} bytes, the points {len(c.points)}"
    if c.lines and len(c.lines) != 8 * n:
        return f"lines are {len(c.lines)} bytes, expected {8 * n} (one int64 per waypoint)"
    if c.box and len(c.box) != 56:
        return f"the mold box is {len(c.box)} bytes, expected 56 (7 float64)"
    for name, blob in (("points", c.points), ("normals", c.normals), ("box", c.box)):
        if blob and not np.all(np.isfinite(np.frombuffer(blob, "<f8"))):
            return f"{name} hold NaN or infinite values"
    if c.mold is not None:
        why = c.mold.problem()
        if why:
            return why
    return ""


def far_waypoint(c_points: bytes, lines: bytes) -> str:
    """Why a course's waypoints cannot be in this cell ('' when they can): the first waypoint
    farther than :data:`MAX_COORD` from the laminate origin, with its file line."""
    p = np.frombuffer(c_points, "<f8").reshape(-1, 3)
    far = np.flatnonzero(np.abs(p).max(axis=1) > MAX_COORD)
    if not far.size:
        return ""
    i = int(far[0])
    ln = np.frombuffer(lines, "<i8") if lines else None
    where = f"line {int(ln[i])}" if ln is not None and len(ln) > i else f"waypoint {i + 1}"
    x = p[i][np.argmax(np.abs(p[i]))]
    return (
        f"{where}: coordinate {x:.6g} m is more than {MAX_COORD:g} m from the laminate origin — "
        "not a course this cell can reach (units? the file is in metres)"
    )


def id_ranges(ids) -> str:
    """``{1, 2, 3, 7}`` → ``'1–3, 7'`` (job ids for people)."""
    from layla_planner.laminate import _ranges

    return _ranges(list(ids))
