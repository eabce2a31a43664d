"""Wire messages between the LayLa processes (msgspec Structs, msgpack on Zenoh).

Every message carries a ``version`` field; a receiver rejects versions it does not know. Keys
are in :class:`layla_planner.bus.Keys`. Units: SI (m, rad, s), times are unix seconds.
"""

from __future__ import annotations

import enum

import msgspec

# numpy is imported where course arrays are packed or unpacked: a client sending a verb
# (`layla abort`) starts without it.

VERSION = 1


# --- the course queue -------------------------------------------------------------------------


class JobState(enum.StrEnum):
    """State of a queue entry (one course to lay), as the daemon's queue stores it and every
    screen shows it. A ``str``: members compare equal to (and serialise as) their values."""

    QUEUED = "queued"
    PLANNING = "planning"
    READY = "ready"
    """Planned and checked: waiting for its turn on the robot."""
    EXECUTING = "executing"
    DONE = "done"
    """Laid completely, within every tolerance of the cell file."""
    DEVIATED = "deviated"
    """"Done with deviations": laid completely but outside a tolerance of the cell file (which
    and where is in its reason and record). Counted with ``done`` in views."""
    FAILED = "failed"
    INTERRUPTED = "interrupted"
    """Stopped part-way (abort, fault, restart); ``interrupted_at_s`` says where."""
    CANCELLED = "cancelled"


#: States a job never leaves.
FINAL_STATES = frozenset({JobState.DONE, JobState.DEVIATED, JobState.FAILED, JobState.INTERRUPTED, JobState.CANCELLED})
#: Final states of a course that was laid completely (``done`` and ``done with deviations``).
LAID_STATES = frozenset({JobState.DONE, JobState.DEVIATED})


# --- planner ----------------------------------------------------------------------------------

#: Most knots of a mold height field sent along with a course (per axis), and coefficients.
MAX_MOLD_KNOTS = 4096
MAX_MOLD_COEFS = 1 << 20
#: cells of a reconstructed mold's cover map (5 mm cells: a 10 m × 10 m mold)
MAX_MOLD_COVER = 1 << 22


class MoldData(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """The mold a course is laid on (:class:`layla_planner.surface.Mold` of its laminate, as the
    enqueuing client computed it with :func:`~layla_planner.surface.laminate_mold`, the function
    ``layla plan`` uses), for its layer.

    ``reconstructed``: the height field itself travels (``tx``, ``ty``, ``coef``: float64
    little-endian knot vectors and (nx, ny) coefficients of the quintic B-spline, m).
    ``mesh``: only the content digest of the mesh the client fitted: the PLANNER reads the
    mesh of its own cell file (``[mold] mesh``) and refuses a course fitted to another.
    ``flat``: nothing (the plane of the waypoints)."""

    source: str
    """``reconstructed``, ``mesh`` or ``flat`` (:data:`layla_planner.surface.SOURCES`)."""
    detail: str = ""
    """Where it came from, for people (fit figures, mesh file name)."""
    offset: float = 0.0
    """Distance of the course's layer above the surface along its normal, m (ply stacking)."""
    tx: bytes = b""
    ty: bytes = b""
    coef: bytes = b""
    mesh: str = ""
    """``mesh``: :func:`layla_planner.surface.file_digest` of the mesh file."""
    cover: bytes = b""
    """``reconstructed``: the area its waypoints cover (:attr:`HeightField.cover
    <layla_planner.surface.HeightField.cover>`, ``numpy.packbits`` of the (nx, ny) bool map
    ``cover_shape``, cells of ``cover_step`` m from ``cover_lo``); empty: not sent."""
    cover_shape: tuple[int, int] = (0, 0)
    cover_lo: tuple[float, float] = (0.0, 0.0)
    cover_step: float = 0.0
    body: bool = False
    """The surface is the mold's collision body (:func:`layla_planner.surface.mold_body`: one
    surface under every layer, a mesh's or a reconstruction's), as ``layla plan`` checks it: the
    planner and the daemon's own safety check take it instead of the mold's bounding box."""

    @classmethod
    def of(cls, mold, layer: int, mesh_digest: str = "") -> "MoldData":
        """The part of ``mold`` (a :class:`~layla_planner.surface.Mold`) a course of ``layer`` needs."""
        import numpy as np

        from .surface import mold_body

        md = cls(source=mold.source, detail=mold.detail, offset=mold.offset(layer), body=mold_body(mold) is not None)
        if mold.source == "reconstructed":
            s = mold.surface_of(layer)
            md.tx, md.ty = (np.ascontiguousarray(s.tx, "<f8").tobytes(), np.ascontiguousarray(s.ty, "<f8").tobytes())
            md.coef = np.ascontiguousarray(s.coef, "<f8").tobytes()
            if s.cover is not None:
                md.cover = np.packbits(s.cover, axis=None).tobytes()
                md.cover_shape = (int(s.cover.shape[0]), int(s.cover.shape[1]))
                md.cover_lo, md.cover_step = (float(s.cover_lo[0]), float(s.cover_lo[1])), float(s.cover_step)
        elif mold.source == "mesh":
            md.mesh = mesh_digest
        return md

    def problem(self) -> str:
        """Why this is not a mold description the planner can use ('' when it is)."""
        import numpy as np

        if self.source not in ("reconstructed", "mesh", "flat"):
            return f"mold source {self.source[:40]!r} is not reconstructed, mesh or flat"
        if not np.isfinite(self.offset) or abs(self.offset) > 0.1:
            return f"mold offset {self.offset!r} m is not a finite distance below 0.1 m"
        if self.source == "mesh" and not self.mesh:
            return "a mesh mold without the mesh's digest"
        if self.source != "reconstructed":
            return "" if not (self.tx or self.ty or self.coef) else f"a {self.source} mold with a height field"
        for name, blob in (("tx", self.tx), ("ty", self.ty), ("coef", self.coef)):
            if len(blob) % 8:
                return f"mold {name} is {len(blob)} bytes, not float64"
        tx, ty, c = (np.frombuffer(b, "<f8") for b in (self.tx, self.ty, self.coef))
        from .surface import DEGREE

        for name, t in (("tx", tx), ("ty", ty)):
            if (
                not (2 * DEGREE + 2 <= len(t) <= MAX_MOLD_KNOTS)
                or not np.all(np.isfinite(t))
                or np.any(np.diff(t) < 0.0)
                or t[-1] - t[0] <= 0.0
            ):
                return (
                    f"mold knots {name}: {len(t)} values, not a non-decreasing finite knot vector of a quintic spline"
                )
        n = (len(tx) - DEGREE - 1) * (len(ty) - DEGREE - 1)
        if len(c) != n or n > MAX_MOLD_COEFS or not np.all(np.isfinite(c)):
            return f"mold coefficients: {len(c)} values, expected {n} finite ones"
        if self.cover:
            cells = self.cover_shape[0] * self.cover_shape[1]
            if (
                min(self.cover_shape) < 1
                or cells > MAX_MOLD_COVER
                or len(self.cover) != (cells + 7) // 8
                or not (0.0 < self.cover_step <= 1.0)
                or not np.all(np.isfinite(self.cover_lo))
            ):
                return f"mold cover map: {len(self.cover)} bytes for {self.cover_shape} cells of {self.cover_step!r} m"
        return ""

    def collision_surface(self, mesh_surface=None):
        """The mold's collision body as a height field (laminate frame), or None (flat, a
        surface per layer): the reconstruction that travelled with the course, or the reader's
        own fitted mesh ``mesh_surface`` for ``mesh`` (whose digest the caller has checked)."""
        if not self.body or self.source == "flat":
            return None
        m = self.to_mold(1, mesh_surface)
        return None if m is None else m.surface

    def to_mold(self, layer: int, mesh_surface=None):
        """The :class:`~layla_planner.surface.Mold` to plan a course of ``layer`` on
        (``mesh_surface``: the planner's own mesh height field, for ``mesh``); None for flat."""
        import numpy as np

        from .surface import DEGREE, HeightField, Mold

        if self.source == "flat":
            return None
        if self.source == "mesh":
            surf = mesh_surface
        else:
            tx, ty = np.frombuffer(self.tx, "<f8").copy(), np.frombuffer(self.ty, "<f8").copy()
            cover = None
            if self.cover:
                shape = self.cover_shape
                bits = np.unpackbits(np.frombuffer(self.cover, np.uint8), count=shape[0] * shape[1])
                cover = bits.astype(bool).reshape(shape)
            surf = HeightField(
                tx,
                ty,
                np.frombuffer(self.coef, "<f8").reshape(len(tx) - DEGREE - 1, len(ty) - DEGREE - 1).copy(),
                cover=cover,
                cover_lo=(float(self.cover_lo[0]), float(self.cover_lo[1])),
                cover_step=float(self.cover_step) or 0.005,
            )
        return Mold(surf, self.source, self.detail, {layer: float(self.offset)})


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
    mold: MoldData | None = None
    """The mold to lay the course on (None: none, the roller along the laminate +z)."""
    repair: bool = False
    """Apply the certain repairs of export defects (``--repair``), else refuse such a course."""

    @classmethod
    def for_course(
        cls,
        course,
        job_id: int = 0,
        reversed: bool = False,
        speed: float | None = None,
        mold: MoldData | None = None,
        repair: bool = False,
    ) -> "PlanRequest":
        import numpy as np

        return cls(
            job_id=job_id,
            source=course.source,
            layer=course.layer,
            course=course.course,
            reversed=reversed,
            speed=speed,
            mold=mold,
            repair=repair,
            points=np.ascontiguousarray(course.points, "<f8").tobytes(),
            normals=None if course.normals is None else np.ascontiguousarray(course.normals, "<f8").tobytes(),
            lines=np.ascontiguousarray(course.lines, "<i8").tobytes(),
        )

    def to_course(self):
        import numpy as np

        from .laminate import Course

        pts = np.frombuffer(self.points, "<f8").reshape(-1, 3)
        nrm = None if self.normals is None else np.frombuffer(self.normals, "<f8").reshape(-1, 3)
        lines = np.frombuffer(self.lines, "<i8") if self.lines else np.arange(1, len(pts) + 1)
        return Course(
            source=self.source,
            layer=self.layer,
            course=self.course,
            line=int(lines[0]) if len(lines) else 0,
            points=pts,
            normals=nrm,
            lines=lines,
        )

    def digest(self) -> str:
        """:func:`waypoint_digest` of the course this request asks for."""
        return waypoint_digest(self.points, self.normals, self.reversed)


def waypoint_digest(points: bytes, normals: bytes | None = None, reversed: bool = False) -> str:
    """Hex blake2b (16 bytes) of a course's waypoint bytes (``<f8`` (N, 3) points, normals or
    none) and direction: names the course a trajectory was planned for."""
    import hashlib  # OpenSSL's start-up: not on the path of a command like `layla abort`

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
    """How long the planner worked on it, s."""
    planner: str = ""
    """Which planner process answered (``<host>-<pid>``; '' from a planner that does not say)."""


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
    mold: MoldData | None = None
    """The mold surface of the course's layer (None: none; the planner then lays it as given)."""
    repair: bool = False
    """``layla enqueue --repair``: the planner applies the certain repairs of export defects."""

    @classmethod
    def for_course(
        cls, course, reversed: bool = False, box=None, mold: MoldData | None = None, repair: bool = False
    ) -> "CourseData":
        """From a :class:`~layla_planner.laminate.Course` as laid, its file's ``MoldBox`` and the
        mold of its layer."""
        import numpy as np

        return cls(
            source=course.source,
            layer=course.layer,
            course=course.course,
            reversed=reversed,
            mold=mold,
            repair=repair,
            points=np.ascontiguousarray(course.points, "<f8").tobytes(),
            normals=None if course.normals is None else np.ascontiguousarray(course.normals, "<f8").tobytes(),
            lines=np.ascontiguousarray(course.lines, "<i8").tobytes(),
            box=b""
            if box is None
            else np.concatenate([np.asarray(box.lo, "<f8"), np.asarray(box.hi, "<f8"), [float(box.table_z)]])
            .astype("<f8")
            .tobytes(),
        )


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
    state: JobState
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
    """Laser set-point of the last command sent, fraction of nominal power in [0, 1]."""
    time_left: float | None = None
    """Time until the course (its retract, or the stop along it) ends as planned, s: samples
    left in the segment playing × the cycle (pauses of the stream not counted); None: unknown."""


class LayerLeft(msgspec.Struct, kw_only=True):
    """What is left of the layer being laid (the current course's, else the next job's): see
    :mod:`layla_daemon.layer_time`."""

    source: str
    layer: int
    courses: int
    """Courses of the layer not laid yet, the playing one included."""
    time_left: float
    """Time until the layer's last course ends as planned, s (pauses not counted): the samples
    left in the stream, then each pending course with a typical transfer before it."""
    estimated: int = 0
    """How many of those courses are not planned yet: their time is estimated (waypoints'
    length at the laydown speed plus a typical approach and retract). 0: the courses' times
    are all from their plans."""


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
    layer_left: LayerLeft | None = None
    """Time and courses left in the layer (None: no course playing or pending)."""
    rsi: RsiHealth = msgspec.field(default_factory=RsiHealth)
    queue: dict[str, int] = msgspec.field(default_factory=dict)
    planner: str = ""
    """'ok: 2 planners: a-1 (job 7), b-2', 'unreachable: …' — what the daemon last saw of the
    planners (who serves the cell, who plans which job)."""
    planners: list[str] = msgspec.field(default_factory=list)
    """The planner processes serving the cell (``<host>-<pid>``, their liveliness tokens)."""
    inputs: dict[str, int] | None = None
    """The robot's digital inputs (its ``<Di>``: ToolReady, LaserReady, …) in its last packet;
    None when it sends none."""
    jobs: list[JobView] = msgspec.field(default_factory=list)
    """The next few queue entries and the last finished ones."""
    events: list["Event"] = msgspec.field(default_factory=list)
    """The daemon's last few events, oldest first (what ``layla/<cell>/event`` published), so a
    view started late shows them too."""


class Event(msgspec.Struct, kw_only=True):
    """Something that happened (``layla/<cell>/event``)."""

    version: int = VERSION
    time: float = 0.0
    kind: str = ""
    """course-started, course-done, course-interrupted, fault, planned, plan-failed, …"""
    job_id: int | None = None
    message: str = ""
