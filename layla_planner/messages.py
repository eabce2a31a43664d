"""Wire messages between the LayLa processes (msgspec Structs, msgpack on Zenoh).

Every message carries a ``version`` field; a receiver rejects versions it does not know. Keys
are in :class:`layla_planner.bus.Keys`. Units: SI (m, rad, s), times are unix seconds.
"""

from __future__ import annotations

import hashlib

import msgspec

# numpy is imported where course arrays are packed or unpacked: a client sending a verb
# (`layla abort`) starts without it.

VERSION = 1


# --- planner ----------------------------------------------------------------------------------

class PlanRequest(msgspec.Struct, kw_only=True):
    """Plan one course (``layla/<cell>/plan``). The waypoints travel with the request, so the
    planner needs no access to the laminate file (it may run on another machine)."""

    version: int = VERSION
    job_id: int = 0
    source: str = ""
    layer: int = 1
    course: int = 1
    reversed: bool = False
    speed: float | None = None
    """Requested laydown speed, m/s (None: the planner's cell default)."""
    points: bytes = b""
    """(N, 3) float64 little-endian waypoints, m, laminate frame."""
    normals: bytes | None = None
    lines: bytes = b""
    """(N,) int64 file line of each waypoint (for error messages)."""

    @classmethod
    def for_course(cls, course, job_id: int = 0, reversed: bool = False, speed: float | None = None) -> "PlanRequest":
        import numpy as np

        return cls(job_id=job_id, source=course.source, layer=course.layer, course=course.course,
                   reversed=reversed, speed=speed,
                   points=np.ascontiguousarray(course.points, "<f8").tobytes(),
                   normals=None if course.normals is None else np.ascontiguousarray(course.normals, "<f8").tobytes(),
                   lines=np.ascontiguousarray(course.lines, "<i8").tobytes())

    def to_course(self):
        import numpy as np

        from .laminate import Course

        pts = np.frombuffer(self.points, "<f8").reshape(-1, 3)
        nrm = None if self.normals is None else np.frombuffer(self.normals, "<f8").reshape(-1, 3)
        lines = np.frombuffer(self.lines, "<i8") if self.lines else np.arange(1, len(pts) + 1)
        return Course(source=self.source, layer=self.layer, course=self.course,
                      line=int(lines[0]) if len(lines) else 0, points=pts, normals=nrm, lines=lines)


    def digest(self) -> str:
        """:func:`waypoint_digest` of the course this request asks for."""
        return waypoint_digest(self.points, self.normals, self.reversed)


def waypoint_digest(points: bytes, normals: bytes | None = None, reversed: bool = False) -> str:
    """Hex blake2b (16 bytes) of a course's waypoint bytes (``<f8`` (N, 3) points, normals or
    none) and direction: names the course a trajectory was planned for."""
    h = hashlib.blake2b(digest_size=16)
    h.update(b"r" if reversed else b"f")
    h.update(len(points).to_bytes(8, "little"))
    h.update(points)
    if normals is not None:
        h.update(normals)
    return h.hexdigest()


class PlanReply(msgspec.Struct, kw_only=True):
    """The planner's answer: the encoded :class:`~layla_planner.trajectory.Trajectory` or why not.

    ``job_id`` and ``digest`` repeat those of the request (:meth:`PlanRequest.digest`): the
    daemon lays a trajectory only for the course it asked for."""

    version: int = VERSION
    job_id: int = 0
    digest: str = ""
    ok: bool = False
    error: str = ""
    trajectory: bytes = b""
    planning_time: float = 0.0


# --- daemon commands --------------------------------------------------------------------------
# Every command a client sends is a :class:`Command` (or a subclass): the daemon refuses unknown
# fields, another ``version`` and, for the verbs that move the robot or change the queue, a
# missing or wrong operator ``token``.

class Command(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """A command without arguments (``pause``, ``resume``, ``abort``)."""

    version: int = VERSION
    token: str = ""
    """The cell's operator token (the token file's content), for the verbs that need it."""
    client: str = ""
    """Who sends it, as the client says (``user@host pid``): for the daemon's log only."""


class CourseSpec(msgspec.Struct, kw_only=True):
    """A course named by file, layer and number (what ``layla enqueue`` selects)."""

    source: str
    layer: int
    course: int
    reversed: bool = False


class CourseData(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """One course to enqueue, as laid (stacked and placed), read by the CLIENT: the daemon never
    opens a laminate file."""

    source: str
    """The laminate file's path, for people (the daemon does not open it)."""
    layer: int
    course: int
    reversed: bool = False
    points: bytes
    """(N, 3) float64 little-endian waypoints, m, laminate frame, as laid."""
    normals: bytes | None = None
    """(N, 3) float64 unit normals, or None."""
    lines: bytes = b""
    """(N,) int64: file line of each waypoint (for error messages)."""
    box: bytes = b""
    """(7,) float64: the whole laminate's mold box in the laminate frame, m — lo xyz, hi xyz,
    table z (:class:`layla_planner.placement.MoldBox` without its frame); b'': none."""

    @classmethod
    def for_course(cls, course, reversed: bool = False, box=None) -> "CourseData":
        """From a :class:`~layla_planner.laminate.Course` as laid and its file's ``MoldBox``."""
        import numpy as np

        return cls(source=course.source, layer=course.layer, course=course.course, reversed=reversed,
                   points=np.ascontiguousarray(course.points, "<f8").tobytes(),
                   normals=None if course.normals is None else np.ascontiguousarray(course.normals, "<f8").tobytes(),
                   lines=np.ascontiguousarray(course.lines, "<i8").tobytes(),
                   box=b"" if box is None else np.concatenate(
                       [np.asarray(box.lo, "<f8"), np.asarray(box.hi, "<f8"), [float(box.table_z)]]).astype("<f8").tobytes())


class EnqueueRequest(Command, kw_only=True):
    items: list[CourseData] = msgspec.field(default_factory=list)


class CancelRequest(Command, kw_only=True):
    """Cancel jobs: ``ids`` (explicit ids; the CLI expands ranges) or ``all`` pending jobs."""

    ids: list[int] = msgspec.field(default_factory=list)
    all: bool = False


class ResetRequest(Command, kw_only=True):
    """Clear a fault (``layla/<cell>/cmd/reset``): the operator names the fault he acknowledges
    (:attr:`Status.fault_kind`)."""

    fault: str = ""


class JobView(msgspec.Struct, kw_only=True):
    """A queue entry as shown to people."""

    id: int
    source: str
    layer: int
    course: int
    reversed: bool = False
    state: str
    reason: str = ""
    created: float = 0.0
    updated: float = 0.0
    interrupted_at_s: float | None = None
    record_dir: str | None = None


class CommandReply(msgspec.Struct, kw_only=True):
    """Answer to any command: ok/message, plus the ids or jobs it concerns."""

    version: int = VERSION
    ok: bool = True
    message: str = ""
    ids: list[int] = msgspec.field(default_factory=list)
    jobs: list[JobView] = msgspec.field(default_factory=list)


class Empty(msgspec.Struct, kw_only=True):
    """The request of the open verbs (``status``, ``queue``)."""

    version: int = VERSION


class QueueRequest(Empty, kw_only=True):
    """``queue``: by default the next unfinished jobs and the last finished ones; ``ids``: those jobs."""

    ids: list[int] = msgspec.field(default_factory=list)


# --- status and events ----------------------------------------------------------------------

class RsiHealth(msgspec.Struct, kw_only=True):
    connected: bool = False
    packets: int = 0
    latency_p50_us: float = 0.0
    latency_p99_us: float = 0.0
    latency_max_us: float = 0.0
    robot_late: int = 0
    """Cycles the ROBOT counted late (the sum of the rises of its Delay): the headline lateness
    figure, as the robot saw it."""
    late_replies: int = 0
    """Replies that took longer than one cycle, counted by the daemon in-process (a second
    figure: it cannot see time lost before the packet reached the daemon)."""
    ipoc_gaps: int = 0
    """Packets whose IPOC advanced by more than one cycle (robot packets lost)."""
    delay: int = 0
    """The robot's Delay D in its last packet (consecutive late cycles it saw)."""
    max_delay: int = 0


class CurrentCourse(msgspec.Struct, kw_only=True):
    job_id: int
    layer: int
    course: int
    source: str
    phase: str
    s: float
    """Arc length of the last command, m (0 at the deposit start)."""
    length: float
    """Deposit length, m."""
    planned_speed: float
    measured_speed: float
    """TCP speed estimated from the feedback (Kalman filter), m/s."""
    laser: float


class Status(msgspec.Struct, kw_only=True):
    """Published at ~10 Hz on ``layla/<cell>/status``."""

    version: int = VERSION
    time: float = 0.0
    cell: str = ""
    state: str = "starting"
    """disconnected | idle | transfer | course | stopping | paused | fault"""
    paused: bool = False
    message: str = ""
    fault: str = ""
    fault_kind: str = ""
    """The fault's name, the one ``layla reset NAME`` clears ('' when there is no fault)."""
    holding_reason: str = ""
    """Why the robot is holding still, waiting for an operator ('' while it moves or is idle)."""
    q_cmd: list[float] = msgspec.field(default_factory=list)
    q_act: list[float] = msgspec.field(default_factory=list)
    lower: list[float] = msgspec.field(default_factory=list)
    upper: list[float] = msgspec.field(default_factory=list)
    current: CurrentCourse | None = None
    rsi: RsiHealth = msgspec.field(default_factory=RsiHealth)
    queue: dict[str, int] = msgspec.field(default_factory=dict)
    planner: str = ""
    """'ok', 'unreachable: …' — what the daemon last saw of the planner."""
    jobs: list[JobView] = msgspec.field(default_factory=list)
    """The next few queue entries and the last finished ones."""


class Event(msgspec.Struct, kw_only=True):
    """Something that happened (``layla/<cell>/event``)."""

    version: int = VERSION
    time: float = 0.0
    kind: str = ""
    """course-started, course-done, course-interrupted, fault, planned, plan-failed, …"""
    job_id: int | None = None
    message: str = ""
