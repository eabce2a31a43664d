"""Wire messages between the LayLa processes (msgspec Structs, msgpack on Zenoh).

Every message carries a ``version`` field; a receiver rejects versions it does not know. Keys
are in :class:`layla_planner.bus.Keys`. Units: SI (m, rad, s), times are unix seconds.
"""

from __future__ import annotations

import msgspec
import numpy as np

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
        return cls(job_id=job_id, source=course.source, layer=course.layer, course=course.course,
                   reversed=reversed, speed=speed,
                   points=np.ascontiguousarray(course.points, "<f8").tobytes(),
                   normals=None if course.normals is None else np.ascontiguousarray(course.normals, "<f8").tobytes(),
                   lines=np.ascontiguousarray(course.lines, "<i8").tobytes())

    def to_course(self):
        from .laminate import Course

        pts = np.frombuffer(self.points, "<f8").reshape(-1, 3)
        nrm = None if self.normals is None else np.frombuffer(self.normals, "<f8").reshape(-1, 3)
        lines = np.frombuffer(self.lines, "<i8") if self.lines else np.arange(1, len(pts) + 1)
        return Course(source=self.source, layer=self.layer, course=self.course,
                      line=int(lines[0]) if len(lines) else 0, points=pts, normals=nrm, lines=lines)


class PlanReply(msgspec.Struct, kw_only=True):
    """The planner's answer: the encoded :class:`~layla_planner.trajectory.Trajectory` or why not."""

    version: int = VERSION
    job_id: int = 0
    ok: bool = False
    error: str = ""
    trajectory: bytes = b""
    planning_time: float = 0.0


# --- daemon commands --------------------------------------------------------------------------

class CourseSpec(msgspec.Struct, kw_only=True):
    source: str
    layer: int
    course: int
    reversed: bool = False


class EnqueueRequest(msgspec.Struct, kw_only=True):
    version: int = VERSION
    items: list[CourseSpec] = msgspec.field(default_factory=list)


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
    version: int = VERSION


class ResetRequest(msgspec.Struct, kw_only=True):
    """Clear a fault (``layla/<cell>/cmd/reset``): the operator names the fault he acknowledges
    (:attr:`Status.fault_kind`)."""

    version: int = VERSION
    fault: str = ""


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
