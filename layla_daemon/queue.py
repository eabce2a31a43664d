"""The persistent course queue: one SQLite file per cell (``CellConfig.queue_db``).

Every course the operator enqueues becomes a *job* row that lives until it is done, failed,
interrupted or cancelled, and stays in the file afterwards as history. The planned trajectory
(msgpack bytes of :class:`layla_planner.trajectory.Trajectory`) is stored with the job, so a
daemon restart does not need to re-plan.

States and the transitions this module allows (anything else raises :class:`QueueError`)::

    queued ──▶ planning ──▶ ready ──▶ executing ──▶ done
      │            │          │            ├──────▶ deviated   (laid completely, outside a tolerance)
      │            │          │            ├──────▶ failed
      │            │          │            └──────▶ interrupted
      │            ├─▶ failed ├─▶ failed
      │            ├─▶ queued └─▶ queued      (planner lost / trajectory must be re-planned)
      └────────────┴──────────┴─▶ cancelled

``done``, ``deviated`` ("done with deviations"), ``failed``, ``interrupted`` and ``cancelled`` are final: a course is never silently
re-run. To lay it again, :meth:`CourseQueue.requeue` makes a *new* job for the same course.
Every transition is recorded with its time and reason in the ``transitions`` table
(:meth:`CourseQueue.history`).

Durability: WAL journal with ``synchronous=NORMAL``. A committed transaction survives the
process being killed at any point (the WAL is in the OS page cache); a power cut may lose the
last few commits but never corrupts the file. Each method is one transaction.

Threading: the connection is opened with ``check_same_thread=False`` and every method holds a
lock, so the daemon may call it from a worker thread (``asyncio.to_thread``) — never from the
4 ms reply path. One process should own the file; readers elsewhere ask the daemon over Zenoh.
"""

from __future__ import annotations

import builtins
import sqlite3
import threading
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import msgspec
import numpy as np

from layla_planner.messages import FINAL_STATES, LAID_STATES, JobState

if TYPE_CHECKING:
    from layla_planner.placement import MoldBox

__all__ = [
    "CourseQueue",
    "Job",
    "Transition",
    "QueueError",
    "JobNotFound",
    "STATES",
    "TRANSITIONS",
    "FINAL_STATES",
    "LAID_STATES",
    "RESTART_REASON",
    "SCHEMA_VERSION",
    "DEVIATED",
    "JobState",
]

QUEUED, PLANNING, READY, EXECUTING = JobState.QUEUED, JobState.PLANNING, JobState.READY, JobState.EXECUTING
DONE, FAILED, INTERRUPTED, CANCELLED = JobState.DONE, JobState.FAILED, JobState.INTERRUPTED, JobState.CANCELLED
DEVIATED = JobState.DEVIATED
STATES = tuple(JobState)
#: Jobs that have not started executing (what ``cancel('all queued')`` cancels).
PENDING_STATES = (QUEUED, PLANNING, READY)

TRANSITIONS: dict[JobState, frozenset[JobState]] = {
    QUEUED: frozenset({PLANNING, CANCELLED}),
    PLANNING: frozenset({READY, FAILED, QUEUED, CANCELLED}),
    READY: frozenset({EXECUTING, FAILED, QUEUED, CANCELLED}),
    EXECUTING: frozenset({DONE, DEVIATED, FAILED, INTERRUPTED}),
    DONE: frozenset(),
    DEVIATED: frozenset(),
    FAILED: frozenset(),
    INTERRUPTED: frozenset(),
    CANCELLED: frozenset(),
}

RESTART_REASON = "daemon stopped while executing (restart)"
RESTART_PLANNING_REASON = "daemon restarted while planning: planning again"

#: 1: first release; 2: state ``deviated`` (the CHECK constraint on ``jobs.state``);
#: 3: the course data travels with the job (``points``, ``normals``, ``lines``, ``box``);
#: 4: and how to plan it: the mold of its layer (``mold``, a msgpack ``MoldData``) and ``repair``.
SCHEMA_VERSION = 4
_JOBS_TABLE = f"""
CREATE TABLE {{name}} (
    id               INTEGER PRIMARY KEY AUTOINCREMENT,
    source           TEXT    NOT NULL,
    layer            INTEGER NOT NULL,
    course           INTEGER NOT NULL,
    reversed         INTEGER NOT NULL DEFAULT 0 CHECK (reversed IN (0, 1)),
    state            TEXT    NOT NULL CHECK (state IN ({", ".join(repr(s.value) for s in STATES)})),
    reason           TEXT    NOT NULL DEFAULT '',
    created          REAL    NOT NULL,
    updated          REAL    NOT NULL,
    started          REAL,
    finished         REAL,
    trajectory       BLOB,
    position         INTEGER NOT NULL,
    interrupted_at_s REAL,
    record_dir       TEXT,
    points           BLOB,
    normals          BLOB,
    lines            BLOB,
    box              BLOB,
    mold             BLOB,
    repair           INTEGER NOT NULL DEFAULT 0 CHECK (repair IN (0, 1))
)"""
_SCHEMA = (
    _JOBS_TABLE.format(name="IF NOT EXISTS jobs")
    + """;
CREATE INDEX IF NOT EXISTS jobs_state_position ON jobs (state, position);
CREATE TABLE IF NOT EXISTS transitions (
    job_id     INTEGER NOT NULL REFERENCES jobs (id),
    at         REAL    NOT NULL,
    from_state TEXT,
    to_state   TEXT    NOT NULL,
    reason     TEXT    NOT NULL DEFAULT ''
);
CREATE INDEX IF NOT EXISTS transitions_job ON transitions (job_id);
"""
)

_JOB_COLUMNS = (
    "id, source, layer, course, reversed, state, reason, created, updated, started, "
    "finished, position, interrupted_at_s, record_dir, trajectory IS NOT NULL, "
    "points IS NOT NULL"
)
#: Extra columns :meth:`CourseQueue.set_state` may write along with a transition.
_SETTABLE = frozenset({"interrupted_at_s", "record_dir", "trajectory"})


class QueueError(RuntimeError):
    """An operation the queue refuses (illegal transition, unknown job, bad argument)."""


class JobNotFound(QueueError, KeyError):
    """No job with that id."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class Job(msgspec.Struct, kw_only=True):
    """One course in the queue (without its trajectory blob)."""

    id: int
    source: str
    """Laminate file path."""
    layer: int
    course: int
    reversed: bool = False
    state: JobState = QUEUED
    reason: str = ""
    """Why it is in this state (last transition's reason)."""
    created: float = 0.0
    updated: float = 0.0
    started: float | None = None
    """When it entered ``executing`` (unix time)."""
    finished: float | None = None
    """When it reached a final state (unix time)."""
    position: int = 0
    """Execution order (lower first)."""
    interrupted_at_s: float | None = None
    """Arc length along the course where it was interrupted, m."""
    record_dir: str | None = None
    has_trajectory: bool = False
    has_course: bool = False
    """The job carries its course data (waypoints as laid; enqueued by LayLa ≥ schema 3)."""


class CancelResult(msgspec.Struct, kw_only=True):
    """What :meth:`CourseQueue.cancel_some` did: the cancelled ids, and why the others were not."""

    cancelled: list[int] = msgspec.field(default_factory=list)
    refused: dict[int, str] = msgspec.field(default_factory=dict)


class Transition(msgspec.Struct, kw_only=True):
    job_id: int
    at: float
    from_state: JobState | None
    to_state: JobState
    reason: str


def _job(row: Sequence[Any]) -> Job:
    return Job(
        id=row[0],
        source=row[1],
        layer=row[2],
        course=row[3],
        reversed=bool(row[4]),
        state=JobState(row[5]),
        reason=row[6],
        created=row[7],
        updated=row[8],
        started=row[9],
        finished=row[10],
        position=row[11],
        interrupted_at_s=row[12],
        record_dir=row[13],
        has_trajectory=bool(row[14]),
        has_course=bool(row[15]),
    )


#: (points, normals, lines, box) blobs of a course (see :class:`layla_planner.messages.CourseData`).
CourseBlobs = tuple[bytes, bytes | None, bytes, bytes]


def _course_spec(item: Any) -> tuple[str, int, int, bool, CourseBlobs | None, tuple[bytes | None, int]]:
    """(source, layer, course[, reversed]) tuple, dict, or an object with those attributes and
    the course data (``points``, ``normals``, ``lines``, ``box``, ``mold``, ``repair``: a
    ``CourseData``) → checked tuple (the last item: the msgpack mold or None, and repair 0/1)."""
    data = None
    plan: tuple[bytes | None, int] = (None, 0)
    if hasattr(item, "points") and hasattr(item, "layer"):
        src, layer, course, rev = item.source, item.layer, item.course, item.reversed
        data = _course_blobs(item.points, item.normals, item.lines, item.box)
        mold = getattr(item, "mold", None)
        plan = (None if mold is None else msgspec.msgpack.encode(mold), int(bool(getattr(item, "repair", False))))
    elif isinstance(item, dict):
        try:
            src, layer, course = item["source"], item["layer"], item["course"]
        except KeyError as e:
            raise QueueError(f"course spec {item!r} lacks {e.args[0]!r}") from None
        rev = item.get("reversed", False)
    else:
        try:
            src, layer, course, *rest = item
        except (TypeError, ValueError):
            raise QueueError(f"course spec {item!r} is not (source, layer, course[, reversed])") from None
        if len(rest) > 1:
            raise QueueError(f"course spec {item!r} has too many fields")
        rev = rest[0] if rest else False
    src = str(src) if isinstance(src, Path) else src
    if not isinstance(src, str) or not src:
        raise QueueError(f"source must be a non-empty path, got {src!r}")
    for name, v in (("layer", layer), ("course", course)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise QueueError(f"{name} must be a non-negative integer, got {v!r}")
    if not isinstance(rev, bool):
        raise QueueError(f"reversed must be a bool, got {rev!r}")
    return src, int(layer), int(course), rev, data, plan


def _course_blobs(points: Any, normals: Any, lines: Any, box: Any) -> CourseBlobs:
    for name, v in (("points", points), ("lines", lines), ("box", box)):
        if not isinstance(v, (bytes, bytearray, memoryview)):
            raise QueueError(f"course {name} must be bytes, got {type(v).__name__}")
    if normals is not None and not isinstance(normals, (bytes, bytearray, memoryview)):
        raise QueueError(f"course normals must be bytes or None, got {type(normals).__name__}")
    return bytes(points), None if normals is None else bytes(normals), bytes(lines), bytes(box)


class CourseQueue:
    """The persistent queue of one cell. ``CourseQueue(path)`` creates the file if needed."""

    def __init__(self, path: str | Path, *, timeout: float = 5.0):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        #: The schema version this file was migrated from when opened (``None``: no migration).
        self.migrated_from: int | None = None
        self._db: sqlite3.Connection | None = sqlite3.connect(
            str(self.path), timeout=timeout, isolation_level=None, check_same_thread=False
        )
        db = self._db
        try:
            mode = db.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if mode.lower() != "wal":
                raise QueueError(f"{self.path}: SQLite refused WAL mode (journal_mode={mode})")
            db.execute("PRAGMA synchronous=NORMAL")
            # off while the schema is made or migrated (rebuilding ``jobs`` under the rows of
            # ``transitions`` that reference it); checked before the commit
            db.execute("PRAGMA foreign_keys=OFF")
            with self._tx():
                version = db.execute("PRAGMA user_version").fetchone()[0]
                if version > SCHEMA_VERSION:
                    raise QueueError(
                        f"{self.path}: queue schema version {version} is newer than this "
                        f"LayLa understands ({SCHEMA_VERSION})"
                    )
                if 0 < version < SCHEMA_VERSION:
                    self.migrated_from = version
                    _rebuild_jobs(db)
                for stmt in _SCHEMA.split(";"):
                    if stmt.strip():
                        db.execute(stmt)
                bad = db.execute("PRAGMA foreign_key_check").fetchall()
                if bad:
                    raise QueueError(f"{self.path}: {len(bad)} transition(s) refer to missing jobs")
                db.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
            db.execute("PRAGMA foreign_keys=ON")
        except QueueError:
            db.close()
            self._db = None
            raise
        except sqlite3.DatabaseError as e:
            db.close()
            self._db = None
            raise QueueError(f"{self.path}: cannot open the course queue: {e}") from None

    # --- plumbing ------------------------------------------------------------------------
    @property
    def db(self) -> sqlite3.Connection:
        if self._db is None:
            raise QueueError(f"{self.path}: the course queue is closed")
        return self._db

    class _Tx:
        def __init__(self, q: "CourseQueue"):
            self.q = q

        def __enter__(self):
            self.q._lock.acquire()
            try:
                self.q.db.execute("BEGIN IMMEDIATE")
            except BaseException:
                self.q._lock.release()
                raise
            return self.q.db

        def __exit__(self, exc_type, exc, tb):
            try:
                self.q.db.execute("COMMIT" if exc_type is None else "ROLLBACK")
            finally:
                self.q._lock.release()
            return False

    def _tx(self) -> "CourseQueue._Tx":
        return CourseQueue._Tx(self)

    def _read(self, sql: str, args: Sequence[Any] = ()) -> list[tuple]:
        with self._lock:
            return self.db.execute(sql, args).fetchall()

    def close(self) -> None:
        with self._lock:
            if self._db is not None:
                try:
                    self._db.execute("PRAGMA optimize")
                finally:
                    self._db.close()
                    self._db = None

    def __enter__(self) -> "CourseQueue":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"CourseQueue({str(self.path)!r})"

    # --- adding --------------------------------------------------------------------------
    def enqueue(self, source: str | Path, layer: int, course: int, reversed: bool = False) -> int:
        """Append one course at the end of the queue; returns the new job id."""
        return self.enqueue_many([(source, layer, course, reversed)])[0]

    def enqueue_many(self, items: Iterable[Any]) -> list[int]:
        """Append several courses in one transaction (all or none); returns their ids in order.

        Each item is ``(source, layer, course[, reversed])``, a dict with those keys, or a
        :class:`layla_planner.messages.CourseData` (the course data is stored with the job).
        A transaction is held as long as the inserts take: give a large enqueue in pieces
        (:meth:`enqueue_chunked`).
        """
        return self._insert([_course_spec(it) for it in items])

    def _insert(self, specs: Sequence[tuple]) -> list[int]:
        now = time.time()
        ids = []
        with self._tx() as db:
            pos = db.execute("SELECT COALESCE(MAX(position), 0) FROM jobs").fetchone()[0]
            for src, layer, course, rev, data, (mold, repair) in specs:
                pos += 1
                pts, nrm, lines, box = data if data is not None else (None, None, None, None)
                cur = db.execute(
                    "INSERT INTO jobs (source, layer, course, reversed, state, reason, created, "
                    "updated, position, points, normals, lines, box, mold, repair) "
                    "VALUES (?, ?, ?, ?, ?, 'enqueued', ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (src, layer, course, int(rev), QUEUED, now, now, pos, pts, nrm, lines, box, mold, repair),
                )
                ids.append(cur.lastrowid)
                db.execute(
                    "INSERT INTO transitions (job_id, at, from_state, to_state, reason) "
                    "VALUES (?, ?, NULL, ?, 'enqueued')",
                    (cur.lastrowid, now, QUEUED),
                )
        return ids

    def enqueue_chunked(self, items: Sequence[Any], chunk: int = 64) -> list[int]:
        """:meth:`enqueue_many` in transactions of at most ``chunk`` courses, so that a huge
        enqueue never holds the file for long (other writers, e.g. the executor, get their turn
        between chunks). All or none: when a chunk fails, the jobs already added are cancelled
        (reason: the error) and the error is raised. Callers must not enqueue concurrently (the
        pieces of two enqueues would interleave)."""
        specs = [_course_spec(it) for it in items]  # every item checked before the first insert
        ids: list[int] = []
        try:
            for i in range(0, len(specs), max(1, int(chunk))):
                ids += self._insert(specs[i : i + chunk])
        except BaseException as e:
            if ids:
                self.cancel(
                    [j.id for j in self.jobs(ids) if j.state in PENDING_STATES],
                    f"enqueue failed part way ({e}): cancelled with the rest of its request",
                )
            raise
        return ids

    def jobs(self, ids: Sequence[int]) -> list[Job]:
        """The jobs with these ids that exist, in execution order."""
        out = []
        for i in range(0, len(ids), 500):
            part = list(ids[i : i + 500])
            marks = ", ".join("?" * len(part))
            out += [_job(r) for r in self._read(f"SELECT {_JOB_COLUMNS} FROM jobs WHERE id IN ({marks})", part)]
        return sorted(out, key=lambda j: (j.position, j.id))

    def requeue(self, job_id: int, reason: str = "") -> int:
        """A new job (at the end of the queue) for the course of a job in a final state."""
        with self._tx() as db:
            j = self._get(db, job_id)
            if j.state not in FINAL_STATES:
                raise QueueError(f"job {job_id} is {j.state}, not finished: it cannot be re-queued")
            now = time.time()
            pos = db.execute("SELECT COALESCE(MAX(position), 0) FROM jobs").fetchone()[0] + 1
            why = reason or f"re-queued from job {job_id} ({j.state})"
            cur = db.execute(
                "INSERT INTO jobs (source, layer, course, reversed, state, reason, created, updated, "
                "position, points, normals, lines, box, mold, repair) SELECT source, layer, course, reversed, "
                "?, ?, ?, ?, ?, points, normals, lines, box, mold, repair FROM jobs WHERE id = ?",
                (QUEUED, why, now, now, pos, job_id),
            )
            db.execute(
                "INSERT INTO transitions (job_id, at, from_state, to_state, reason) VALUES (?, ?, NULL, ?, ?)",
                (cur.lastrowid, now, QUEUED, why),
            )
            return cur.lastrowid

    # --- reading -------------------------------------------------------------------------
    def _get(self, db: sqlite3.Connection, job_id: int) -> Job:
        row = db.execute(f"SELECT {_JOB_COLUMNS} FROM jobs WHERE id = ?", (job_id,)).fetchone()
        if row is None:
            raise JobNotFound(f"no job {job_id} in the course queue {self.path}")
        return _job(row)

    def get(self, job_id: int) -> Job:
        """The job with this id; raises :class:`JobNotFound`."""
        with self._lock:
            return self._get(self.db, job_id)

    def list(self, states: str | Iterable[str] | None = None) -> list[Job]:
        """Jobs in execution order (position), optionally only those in ``states``."""
        if states is None:
            rows = self._read(f"SELECT {_JOB_COLUMNS} FROM jobs ORDER BY position, id")
        else:
            st = [states] if isinstance(states, str) else list(states)
            for s in st:
                if s not in STATES:
                    raise QueueError(f"unknown job state {s!r} (states: {', '.join(STATES)})")
            marks = ", ".join("?" * len(st))
            rows = self._read(f"SELECT {_JOB_COLUMNS} FROM jobs WHERE state IN ({marks}) ORDER BY position, id", st)
        return [_job(r) for r in rows]

    def next_to_plan(self) -> Job | None:
        """The first ``queued`` job by position (the planner's next piece of work)."""
        rows = self._read(f"SELECT {_JOB_COLUMNS} FROM jobs WHERE state = ? ORDER BY position, id LIMIT 1", (QUEUED,))
        return _job(rows[0]) if rows else None

    def next_ready(self, in_order: bool = True) -> Job | None:
        """The next job to execute.

        With ``in_order`` (the default) courses never overtake each other: this is the first
        pending (queued/planning/ready) job by position, returned only when it is ``ready`` —
        ``None`` while it is still being planned, because layers are laid one on the other.
        With ``in_order=False``: the first ``ready`` job, whatever comes before it.
        """
        if in_order:
            marks = ", ".join("?" * len(PENDING_STATES))
            rows = self._read(
                f"SELECT {_JOB_COLUMNS} FROM jobs WHERE state IN ({marks}) ORDER BY position, id LIMIT 1",
                PENDING_STATES,
            )
            return _job(rows[0]) if rows and rows[0][5] == READY else None
        rows = self._read(f"SELECT {_JOB_COLUMNS} FROM jobs WHERE state = ? ORDER BY position, id LIMIT 1", (READY,))
        return _job(rows[0]) if rows else None

    def counts(self) -> dict[str, int]:
        """Number of jobs in every state (zeros included)."""
        out: dict[str, int] = dict.fromkeys(STATES, 0)
        for state, n in self._read("SELECT state, COUNT(*) FROM jobs GROUP BY state"):
            out[state] = n
        return out

    def history(self, job_id: int) -> builtins.list[Transition]:
        """Every transition of a job, oldest first."""
        rows = self._read(
            "SELECT job_id, at, from_state, to_state, reason FROM transitions WHERE job_id = ? ORDER BY rowid",
            (job_id,),
        )
        if not rows:
            self.get(job_id)  # raises JobNotFound
        return [
            Transition(
                job_id=r[0],
                at=r[1],
                from_state=None if r[2] is None else JobState(r[2]),
                to_state=JobState(r[3]),
                reason=r[4],
            )
            for r in rows
        ]

    # --- changing ------------------------------------------------------------------------
    def _transition(
        self, db: sqlite3.Connection, job: Job, new_state: str, reason: str, fields: dict[str, Any], now: float
    ) -> None:
        if new_state not in STATES:
            raise QueueError(f"unknown job state {new_state!r} (states: {', '.join(STATES)})")
        if new_state not in TRANSITIONS[job.state]:
            allowed = ", ".join(sorted(TRANSITIONS[job.state])) or "none: it is final"
            raise QueueError(f"job {job.id} cannot go from {job.state} to {new_state} (allowed: {allowed})")
        bad = set(fields) - _SETTABLE
        if bad:
            raise QueueError(
                f"set_state cannot set {', '.join(sorted(bad))} (settable: {', '.join(sorted(_SETTABLE))})"
            )
        cols = {"state": new_state, "reason": reason, "updated": now, **fields}
        if "trajectory" in cols and cols["trajectory"] is not None:
            cols["trajectory"] = _blob(cols["trajectory"])
        if new_state == EXECUTING:
            cols["started"] = now
        if new_state in FINAL_STATES:
            cols["finished"] = now
        if new_state == QUEUED and "trajectory" not in fields:
            cols["trajectory"] = None  # back to the planner: the old plan is not used
        sets = ", ".join(f"{k} = ?" for k in cols)
        db.execute(f"UPDATE jobs SET {sets} WHERE id = ?", (*cols.values(), job.id))
        db.execute(
            "INSERT INTO transitions (job_id, at, from_state, to_state, reason) VALUES (?, ?, ?, ?, ?)",
            (job.id, now, job.state, new_state, reason),
        )

    def set_state(self, job_id: int, new_state: str, reason: str = "", **fields: Any) -> Job:
        """Move a job to ``new_state`` (checked against :data:`TRANSITIONS`); returns the job.

        ``fields`` may also set ``interrupted_at_s``, ``record_dir`` or ``trajectory`` in the
        same transaction. ``started``/``finished`` are stamped on entering ``executing`` / a
        final state. Raises :class:`QueueError` for an illegal transition.
        """
        with self._tx() as db:
            job = self._get(db, job_id)
            self._transition(db, job, new_state, reason, fields, time.time())
            return self._get(db, job_id)

    def store_trajectory(self, job_id: int, blob: bytes) -> None:
        """Keep the encoded trajectory of a job being planned or ready."""
        with self._tx() as db:
            job = self._get(db, job_id)
            if job.state not in (PLANNING, READY):
                raise QueueError(f"job {job_id} is {job.state}: a trajectory is stored only while planning or ready")
            db.execute("UPDATE jobs SET trajectory = ?, updated = ? WHERE id = ?", (_blob(blob), time.time(), job_id))

    def load_trajectory(self, job_id: int) -> bytes | None:
        """The stored trajectory bytes, or ``None``; raises :class:`JobNotFound`."""
        rows = self._read("SELECT trajectory FROM jobs WHERE id = ?", (job_id,))
        if not rows:
            raise JobNotFound(f"no job {job_id} in the course queue {self.path}")
        return None if rows[0][0] is None else bytes(rows[0][0])

    def load_course(self, job_id: int) -> CourseBlobs | None:
        """The job's course data ``(points, normals, lines, box)`` bytes (see
        :class:`layla_planner.messages.CourseData`), or ``None`` for a job enqueued without it;
        raises :class:`JobNotFound`."""
        rows = self._read("SELECT points, normals, lines, box FROM jobs WHERE id = ?", (job_id,))
        if not rows:
            raise JobNotFound(f"no job {job_id} in the course queue {self.path}")
        p, n, l, b = rows[0]
        if p is None:
            return None
        return bytes(p), None if n is None else bytes(n), bytes(l or b""), bytes(b or b"")

    def load_plan_options(self, job_id: int) -> tuple[bytes | None, bool]:
        """How the job's course is to be planned: its mold (msgpack
        :class:`~layla_planner.messages.MoldData`, None: none) and ``repair``; raises
        :class:`JobNotFound`."""
        rows = self._read("SELECT mold, repair FROM jobs WHERE id = ?", (job_id,))
        if not rows:
            raise JobNotFound(f"no job {job_id} in the course queue {self.path}")
        m, r = rows[0]
        return None if m is None else bytes(m), bool(r)

    def load_box(self, job_id: int, cell) -> "MoldBox | None":
        """The mold box of the job's laminate (:class:`layla_planner.placement.MoldBox`, in the
        frame of ``cell``, a :class:`~layla_planner.cell.CellConfig`), as the client that
        enqueued it computed it from the file; ``None`` when the job has none (transfers then
        go straight). Raises :class:`JobNotFound`."""
        rows = self._read("SELECT box FROM jobs WHERE id = ?", (job_id,))
        if not rows:
            raise JobNotFound(f"no job {job_id} in the course queue {self.path}")
        return box_from_bytes(rows[0][0], cell)

    def window(self, pending: int = 12, final: int = 6) -> builtins.list[Job]:
        """The first ``pending`` unfinished jobs by position and the ``final`` last finished ones
        (what status shows), without reading the whole table."""
        marks = ", ".join("?" * len(FINAL_STATES))
        fin = sorted(FINAL_STATES)
        act = self._read(
            f"SELECT {_JOB_COLUMNS} FROM jobs WHERE state NOT IN ({marks}) ORDER BY position, id LIMIT ?",
            (*fin, int(pending)),
        )
        done = self._read(
            f"SELECT {_JOB_COLUMNS} FROM jobs WHERE state IN ({marks}) ORDER BY updated DESC, id DESC LIMIT ?",
            (*fin, int(final)),
        )
        return [_job(r) for r in act] + [_job(r) for r in reversed(done)]

    def layer_run(self, source: str | None = None, layer: int | None = None, chunk: int = 256) -> builtins.list[Job]:
        """The pending jobs (queued, planning, ready) in execution order from the first one, for
        as long as they belong to layer ``layer`` of ``source`` (None: the first pending job's):
        the rest of a layer the robot lays before it moves on. Read ``chunk`` rows at a time."""
        marks = ", ".join("?" * len(PENDING_STATES))
        out: builtins.list[Job] = []
        last: tuple[int, int] | None = None
        while True:
            after = "" if last is None else "AND (position > ? OR (position = ? AND id > ?))"
            args: tuple = (*PENDING_STATES,) + (() if last is None else (last[0], last[0], last[1]))
            rows = self._read(
                f"SELECT {_JOB_COLUMNS} FROM jobs WHERE state IN ({marks}) {after} ORDER BY position, id LIMIT ?",
                (*args, int(chunk)),
            )
            for r in rows:
                j = _job(r)
                if source is None:
                    source, layer = j.source, j.layer
                if (j.source, j.layer) != (source, layer):
                    return out
                out.append(j)
            if len(rows) < chunk:
                return out
            last = (out[-1].position, out[-1].id)

    def cancel(self, ids: int | Iterable[int] | str, reason: str = "cancelled by operator") -> builtins.list[int]:
        """Cancel jobs that have not started: ``ids`` (all or none; an id that is executing or
        finished raises :class:`QueueError`) or ``'all queued'`` (every queued, planning and
        ready job). Returns the cancelled ids."""
        now = time.time()
        with self._tx() as db:
            if isinstance(ids, str):
                if ids != "all queued":
                    raise QueueError(f"cancel() takes job ids or 'all queued', not {ids!r}")
                marks = ", ".join("?" * len(PENDING_STATES))
                jobs = [
                    _job(r)
                    for r in db.execute(
                        f"SELECT {_JOB_COLUMNS} FROM jobs WHERE state IN ({marks}) ORDER BY position", PENDING_STATES
                    )
                ]
            else:
                id_list = [ids] if isinstance(ids, int) else list(ids)
                jobs = [self._get(db, i) for i in id_list]
                for j in jobs:
                    if CANCELLED not in TRANSITIONS[j.state]:
                        hint = " (use abort to stop the running course)" if j.state == EXECUTING else ""
                        raise QueueError(f"job {j.id} is {j.state} and cannot be cancelled{hint}")
            for j in jobs:
                self._transition(db, j, CANCELLED, reason, {}, now)
        return [j.id for j in jobs]

    def cancel_some(self, ids: Sequence[int], reason: str = "cancelled by operator", chunk: int = 25) -> "CancelResult":
        """Cancel each of ``ids`` that has not started; say why for each of the others (unknown,
        executing, finished). Not all or none; transactions of at most ``chunk`` jobs."""
        out = CancelResult()
        ids = list(dict.fromkeys(int(i) for i in ids))
        for k in range(0, len(ids), max(1, int(chunk))):
            part = ids[k : k + chunk]
            now = time.time()
            with self._tx() as db:
                marks = ", ".join("?" * len(part))
                found = {
                    r[0]: _job(r) for r in db.execute(f"SELECT {_JOB_COLUMNS} FROM jobs WHERE id IN ({marks})", part)
                }
                for i in part:
                    j = found.get(i)
                    if j is None:
                        out.refused[i] = f"no job {i}"
                    elif j.state == EXECUTING:
                        out.refused[i] = f"job {i} is being laid: use `layla abort`"
                    elif CANCELLED not in TRANSITIONS[j.state]:
                        out.refused[i] = f"job {i} is already {j.state}"
                    else:
                        self._transition(db, j, CANCELLED, reason, {}, now)
                        out.cancelled.append(i)
        return out

    def ids_in(self, states: str | Iterable[str]) -> builtins.list[int]:
        """Ids of the jobs in ``states``, in execution order."""
        st = [states] if isinstance(states, str) else list(states)
        marks = ", ".join("?" * len(st))
        return [r[0] for r in self._read(f"SELECT id FROM jobs WHERE state IN ({marks}) ORDER BY position, id", st)]

    def note_progress(self, job_id: int, s: float) -> None:
        """Remember how far an executing job got (arc length s, m), so that a daemon that dies
        mid-course still leaves a record of where: kept in ``interrupted_at_s``."""
        with self._tx() as db:
            db.execute(
                "UPDATE jobs SET interrupted_at_s = ?, updated = ? WHERE id = ? AND state = ?",
                (float(s), time.time(), job_id, EXECUTING),
            )

    def locate_interrupted(self, job_id: int, s: float, reason: str) -> None:
        """Where an interrupted job's robot really stopped (arc length s, m), found when RSI came
        back: replaces the position the restart kept and the job's reason (history keeps both)."""
        with self._tx() as db:
            db.execute(
                "UPDATE jobs SET interrupted_at_s = ?, reason = ?, updated = ? WHERE id = ? AND state = ?",
                (float(s), reason, time.time(), job_id, INTERRUPTED),
            )

    def recover_after_restart(self) -> builtins.list[Job]:
        """Call once when the daemon starts, before executing anything.

        A job found ``executing`` is marked ``interrupted`` (reason :data:`RESTART_REASON`): it
        is never re-run by itself. A job found ``planning`` goes back to ``queued`` (its partial
        plan is dropped). Returns the changed jobs in their new state.
        """
        now = time.time()
        changed = []
        with self._tx() as db:
            for state, new, reason in (
                (EXECUTING, INTERRUPTED, RESTART_REASON),
                (PLANNING, QUEUED, RESTART_PLANNING_REASON),
            ):
                for r in db.execute(
                    f"SELECT {_JOB_COLUMNS} FROM jobs WHERE state = ? ORDER BY position", (state,)
                ).fetchall():
                    job = _job(r)
                    why = reason
                    if state == EXECUTING and job.interrupted_at_s is not None:
                        why += f"; last known position {job.interrupted_at_s * 1e3:.1f} mm along the course"
                    self._transition(db, job, new, why, {}, now)
                    changed.append(job.id)
            return [self._get(db, i) for i in changed]


def box_from_bytes(blob: bytes | None, cell) -> "MoldBox | None":
    """:class:`~layla_planner.placement.MoldBox` from the 7 float64 of ``CourseData.box``
    (lo xyz, hi xyz, table z; m, laminate frame) in the frame of ``cell``; ``None`` for b''."""
    if not blob:
        return None
    from layla_planner.placement import MoldBox

    v = np.frombuffer(bytes(blob), "<f8")
    if v.shape != (7,) or not np.all(np.isfinite(v)):
        raise QueueError(f"a mold box is 7 finite float64, got {len(bytes(blob))} bytes")
    return MoldBox(lo=v[0:3].copy(), hi=v[3:6].copy(), table_z=float(v[6]), base_T_laminate=cell.laminate_matrix())


def _rebuild_jobs(db: sqlite3.Connection) -> None:
    """Rebuild ``jobs`` with this version's definition (constraints, new columns), keeping every
    row, its id and the id sequence (inside the caller's transaction, foreign keys off)."""
    old_cols = [r[1] for r in db.execute("PRAGMA table_info(jobs)")]
    seq = db.execute("SELECT seq FROM sqlite_sequence WHERE name = 'jobs'").fetchone()
    db.execute("DROP TABLE IF EXISTS jobs_migrating")
    db.execute(_JOBS_TABLE.format(name="jobs_migrating"))
    common = ", ".join(c for c in (r[1] for r in db.execute("PRAGMA table_info(jobs_migrating)")) if c in old_cols)
    db.execute(f"INSERT INTO jobs_migrating ({common}) SELECT {common} FROM jobs")
    db.execute("DROP TABLE jobs")
    db.execute("ALTER TABLE jobs_migrating RENAME TO jobs")
    if seq is not None:
        db.execute("UPDATE sqlite_sequence SET seq = MAX(seq, ?) WHERE name = 'jobs'", (seq[0],))


def _blob(b: Any) -> bytes:
    if not isinstance(b, (bytes, bytearray, memoryview)):
        raise QueueError(f"trajectory must be bytes (encoded Trajectory), got {type(b).__name__}")
    return bytes(b)
