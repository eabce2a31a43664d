"""The daemon's command worker *process*: the bulk work of large commands, away from the reply path.

Decoding and checking a 10 000-course enqueue and writing it to the queue is a second of Python
work; in a thread of the daemon it would hold the GIL in small pieces, and whenever the OS
deschedules that thread while it holds the GIL the reply path waits (priority inversion). Here
it runs in a spawned process at normal priority with its own SQLite connection to the queue
file (WAL: the daemon's connection and this one take turns per transaction). Functions take and
return plain picklable values.
"""

from __future__ import annotations

from . import commands as C
from . import queue as Q

_queues: dict[str, Q.CourseQueue] = {}


def _queue(path: str) -> Q.CourseQueue:
    q = _queues.get(path)
    if q is None:
        q = _queues[path] = Q.CourseQueue(path)
    return q


def warm_up() -> None:
    """Called once at start, so that the imports are done before the robot's packets arrive."""


def enqueue(queue_path: str, payload: bytes, token: str, chunk: int) -> tuple[bool, str, list[int], str]:
    """Decode, check and store an enqueue payload.

    Returns ``(ok, message, ids, client)``: the refusal or failure reason when not ok, and who
    the client says it is (for the daemon's log).
    """
    try:
        req = C.decode_command("enqueue", payload, token)
    except C.Refused as e:
        return False, str(e), [], ""
    try:
        ids = _queue(queue_path).enqueue_chunked(req.items, chunk)
    except Q.QueueError as e:
        return False, f"enqueue failed, nothing queued: {e}", [], req.client
    return True, "", ids, req.client


def cancel_some(queue_path: str, ids: list[int], reason: str) -> Q.CancelResult:
    """:meth:`CourseQueue.cancel_some` in this process."""
    return _queue(queue_path).cancel_some(ids, reason)


def ids_in(queue_path: str, states: tuple[str, ...]) -> list[int]:
    """:meth:`CourseQueue.ids_in` in this process."""
    return _queue(queue_path).ids_in(states)
