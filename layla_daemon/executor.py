"""The course executor: what the robot does next, as segments appended to the command stream.

States (``Executor.state``): ``disconnected`` (no RSI packets), ``idle`` (holding), ``transfer``
(a ruckig motion between courses or home), ``course`` (streaming a planned course),
``stopping`` (a jerk-limited stop after ``abort``), plus the flags ``paused`` (hold after the
current course) and ``fault`` (a message; cleared by ``resume``).

Segments are prepared on the event loop with the heavy parts (ruckig, formatting thousands of
``<Sen>`` bodies, checks) in worker threads, and only appended once checked: a block that fails
:func:`~layla_daemon.safety.check_commands` never reaches the robot. One course is kept queued
behind the running one, so courses follow each other without a pause; transfers start from the
command the robot is at rest at when the previous segment ends.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import hashlib
import logging
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from functools import partial
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Awaitable, Callable

import numpy as np

from layla_planner.cell import CellConfig
from layla_planner.kinematics import fk
from layla_planner.workers import die_with_parent
from layla_planner.placement import MoldBox
from layla_planner.trajectory import Trajectory, decode

from . import queue as Q
from .estimator import JointEstimator, tcp_speed
from .loop import RsiEndpoint
from .records import append_record_rows, record_paths, write_course_record, write_course_record_by_name
from layla_kuka.rsi_config import ReplyFormat
from .safety import check_commands
from .stream import PHASE_NAMES, STOP, CommandStream, Segment, make_segment
from . import WORKER_PRELOAD, prepare
from layla_planner.transfer import TransferError, joint_arc, plan_path_stop, plan_stop, tick_state, transfer_limits

log = logging.getLogger("layla.executor")

#: Fault kinds (``Executor.fault_kind``), the names ``layla reset NAME`` clears.
FAULT_LINK = "robot-link"
FAULT_TRANSFER = "transfer"
#: How long a course's record waits for the collision check of its abort stop (s): the check runs
#: in a worker process after the splice and may end after the stop does.
STOP_CHECK_WAIT = 10.0
FAULT_FOLLOWING = "following-error"
FAULT_RECORD = "record"
FAULT_INTERNAL = "internal"
#: an interlock input of the robot (``rsi.interlock_inputs``) dropped while a course was laid
FAULT_INPUT = "robot-input"
FAULT_KINDS = (FAULT_LINK, FAULT_TRANSFER, FAULT_FOLLOWING, FAULT_RECORD, FAULT_INTERNAL, FAULT_INPUT)
#: How often the rows of the playing course are appended to its record, s.
RECORD_FLUSH_PERIOD = 0.1
#: Why a freshly started daemon holds: the robot moves only when an operator said so.
WAITING_FOR_OPERATOR = "holding: waiting for the operator ('layla resume' to start)"
#: Joint distance (rad) below which the robot counts as at home.
HOME_TOL = 1e-4


def normal_priority() -> None:
    """Run the calling thread (or process) under the normal scheduler: helpers of a real-time
    daemon must not preempt its reply path, nor the robot's own real-time tasks."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass


def worker_process_init(owner: int | None = None) -> None:
    """Initializer of the daemon's worker processes: normal priority, and gone with the daemon
    (``owner``, its pid: :func:`~layla_planner.workers.die_with_parent`, a worker's parent is
    the fork server; a SIGKILLed daemon leaves no workers)."""
    normal_priority()
    die_with_parent(owner)


def worker_pool(max_workers: int) -> ProcessPoolExecutor:
    """Worker processes of the daemon, forked from a fork server (``forkserver``: a freshly
    started process, with no Zenoh session and not real-time, that imports the daemon's modules
    once; the record pool and the command worker share it: each started its own interpreter and
    imported them, about a CPU-second apiece) — never forked from the daemon, whose Zenoh session
    a child would inherit. At normal scheduling priority; gone with the daemon."""
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(list(WORKER_PRELOAD))
    return ProcessPoolExecutor(
        max_workers=max_workers, mp_context=ctx, initializer=worker_process_init, initargs=(os.getpid(),)
    )


def s_reached(rows: dict[str, np.ndarray]) -> float:
    """Arc length (m) where the robot is at the end of recorded ``rows``: that of the commanded
    sample nearest (largest joint difference) to its last reported actual position — not the
    last command sent, which it may not have reached (servo lag) or taken (link lost)."""
    if not len(rows["s"]):
        return 0.0
    d = np.abs(rows["cmd"] - rows["act"][-1]).max(axis=1)
    return float(rows["s"][int(np.argmin(d))])


def delayed(laser: np.ndarray, ticks: int) -> np.ndarray:
    """The laser power profile sent ``ticks`` cycles late (zeros first), so that it reaches the
    tow when the lagging axes do; the course's retract leaves room for the tail."""
    if ticks <= 0:
        return laser
    out = np.zeros_like(laser)
    out[ticks:] = laser[:-ticks]
    return out


_POOL: ProcessPoolExecutor | None = None
#: Worker processes: records and segment preparation (a record write never delays a course).
POOL_WORKERS = 2
#: A robot whose first AIPos after a restart is within this of a planned sample (every axis,
#: rad) is taken to stand where the course stopped (0.05°: servo lag is far below that at rest).
LOCATE_TOL = np.radians(0.05)


def record_pool() -> ProcessPoolExecutor:
    """The daemon's worker processes (records, transfers, checks): :func:`worker_pool`."""
    global _POOL
    if _POOL is None:
        _POOL = worker_pool(POOL_WORKERS)
    return _POOL


def shutdown_record_pool() -> None:
    global _POOL
    if _POOL is not None:
        _POOL.shutdown(wait=True)
        _POOL = None


@dataclass
class Running:
    """A course in the stream (queued behind the current segment, or playing)."""

    job: Q.Job
    traj: Trajectory
    segment: Segment
    transfer: Segment | None
    started: float | None = None
    first_row: int | None = None
    stop_segment: Segment | None = None
    outcome: str = ""
    reason: str = ""
    csv_rows: int = 0
    """Rows of the course already appended to its record CSV (written while it plays)."""
    flushing: "asyncio.Future | None" = None
    stop_check: "asyncio.Task | None" = None
    """The collision check of its abort stop (:meth:`Executor._check_stop`), while it runs."""
    stop_note: str = ""
    """What that check found ('' : the stop keeps ``safety.min_clearance``)."""
    stop_bounds: tuple[float, float] | None = None
    """Path acceleration (m/s²) and jerk (m/s³) bounds for a stop along the course
    (:func:`~layla_planner.transfer.path_stop_bounds`, computed when prepared); None: no stop
    along the path fits the limits, an abort lets the course run to its end."""


def warm_up(cell: CellConfig) -> float:
    """Run the abort's computation once on a made-up course (a stop along a straight path and
    a joint stop, each checked), before the robot's packets arrive: the first call pays for
    lazy imports and first-use set-up (about 10 ms, last measured 8.7 ms in the daemon's first
    abort), which would otherwise come from the reply path's cycle. Returns the seconds taken."""
    t0 = time.perf_counter()
    robot = cell.robot_model()
    dt = cell.rsi.cycle_ms / 1000.0
    q0 = cell.home()
    n = 200
    s = np.linspace(0.0, 0.2, n)
    q = q0 + np.outer(s, np.full(6, 0.05))
    qs, _ = plan_path_stop(q, s, n // 2, dt, 1.0, 10.0)
    check_commands(qs, q[n // 2 - 2 : n // 2 + 1], robot, q0, np.inf, dt)
    v = np.full(6, 0.05 * 0.2 / (n * dt))
    qj = plan_stop(q[n // 2], v, np.zeros(6), transfer_limits(robot, cell.transfer), dt)
    check_commands(qj, q[n // 2 - 2 : n // 2 + 1], robot, q0, np.inf, dt)
    make_segment("stop", qs, q0, after=q[n // 2 - 2 : n // 2 + 1])
    return time.perf_counter() - t0


class Executor:
    """Drives one robot through the queue. All methods run on the event loop."""

    def __init__(
        self,
        cell: CellConfig,
        endpoint: RsiEndpoint,
        db: Callable[..., Awaitable],
        emit: Callable[[str, int | None, str], None],
        records_dir: Path,
    ):
        self.cell = cell
        self.robot = cell.robot_model()
        #: jobs a restart found executing: located on their trajectory when the robot connects
        self.to_locate: list[int] = []
        #: jobs an operator is cancelling (set before the queue says so): never prepared again, and
        #: a preparation in flight for one of them is not streamed
        self.cancelling: set[int] = set()
        self.tcp = cell.tcp_matrix()
        self.home = cell.home()
        self.endpoint = endpoint
        self.db = db  # await db(fn, *args): run a queue call in a worker thread
        self.emit = emit
        self.records_dir = records_dir
        self.dt = cell.rsi.cycle_ms / 1000.0
        self.limits = transfer_limits(self.robot, cell.transfer)
        self.spec = prepare.robot_spec(self.robot)
        # None: the window is the software limits, which the position check covers already
        # the reply carries exactly the elements the controller's RSI configuration receives
        self.reply = ReplyFormat.for_cell(cell)
        self.axiscorr = np.inf if cell.rsi.axiscorr_deg is None else np.radians(cell.rsi.axiscorr_deg)
        self.stream: CommandStream | None = None
        self.rsi_start: np.ndarray | None = None
        self.state = "disconnected"
        # the robot moves only when an operator said so: a daemon starts holding
        self.paused = True
        self.holding_reason = WAITING_FOR_OPERATOR
        self.fault = ""
        self.fault_kind = ""
        self.message = "waiting for the robot"
        self.running: list[Running] = []  # [playing?, queued?]
        self.estimator = JointEstimator(self.robot, self.dt)
        self._est_row = 0
        self._est_floor = 0  # first recorder row of this RSI session
        self.measured_speed = 0.0
        self.following_error = 0.0
        self.rejoins = 0
        self.wake = asyncio.Event()
        self._busy = False
        self.completed: list[int] = []
        self.box: MoldBox | None = None  # the mold of the last course: transfers home clear it too
        self.mold: bytes | None = None  # … and its surface (the job's MoldData as enqueued)
        self.home_pending = False
        self._last_flush = 0.0
        self._final: Segment | None = None  # the <Stop> sample that ends RSI at shutdown
        self._stop_check: asyncio.Task | None = None  # the collision check of the last abort stop
        endpoint.on_connect = self._on_connect

    # --- connection ---------------------------------------------------------------------------------
    def _on_connect(self, pkt, addr) -> None:
        """First packet of an RSI session (called on the reply path: keep it short)."""
        ref = pkt.aspos if pkt.aspos is not None else pkt.aipos
        self.rsi_start = np.radians(np.asarray(ref, float))
        q_now = np.radians(np.asarray(pkt.aipos, float))
        self.stream = CommandStream(
            q_now,
            self.rsi_start,
            self.cell.rsi.sensor_type,
            self._on_stream,
            asyncio.get_running_loop(),
            reply=self.reply,
        )
        self.endpoint.stream = self.stream
        self.estimator.reset()
        self._est_row = self._est_floor = self.endpoint.recorder.n
        if self.to_locate:  # courses a restart interrupted: where the robot really is, off the reply path
            ids, self.to_locate = self.to_locate, []
            asyncio.get_running_loop().call_soon(lambda: asyncio.ensure_future(self._locate(ids, q_now)))
        self.state = "idle"
        self.message = f"robot connected from {addr[0]}:{addr[1]}"
        asyncio.get_running_loop().call_soon(self.emit, "connected", None, self.message)
        required = self.cell.rsi.interlock_inputs
        if required and pkt.inputs is None:
            log.warning(
                "the robot sends no <Di> inputs: no interlock on %s (rsi.interlock_inputs; "
                "`layla krl export` wires them)",
                ", ".join(required),
            )
        self.wake.set()

    def inputs_not_ready(self) -> list[str]:
        """The interlock inputs (``rsi.interlock_inputs``) the robot's last packet does not
        report as 1 — absent ones included; [] when it sends no ``<Di>`` at all."""
        got = self.endpoint.inputs
        if got is None:
            return []
        values = dict(got)
        return [n for n in self.cell.rsi.interlock_inputs if values.get(n) != 1]

    def monitor_inputs(self) -> None:
        """Stop a course whose interlock input dropped (tool or laser not ready), along its path,
        and fault: the course is interrupted where it was, and clearing the fault is the
        operator's (``layla reset robot-input``, then ``resume``)."""
        missing = self.inputs_not_ready()
        if not missing or self.fault_kind == FAULT_INPUT:
            return
        playing = next((r for r in self.running if r.started is not None and not r.outcome), None)
        if playing is None:
            return
        rec = self.endpoint.recorder
        where = f" at {rec.s[rec.n - 1] * 1e3:.1f} mm" if rec.n else ""
        msg = (
            f"robot input {', '.join(missing)} dropped{where} of L{playing.job.layer} C{playing.job.course} "
            f"(rsi.interlock_inputs): the course was stopped"
        )
        note = self.abort(f"robot input {', '.join(missing)} dropped")
        if playing.stop_segment is not None:  # the stop was spliced: interrupted where it stops
            playing.reason = msg
        self.raise_fault(FAULT_INPUT, f"{msg}; {note}", playing.job.id)

    async def _locate(self, ids: list[int], q_now: np.ndarray) -> None:
        """After a restart: the first ``AIPos`` of the robot against the planned trajectory of
        each course the restart interrupted. Where it lies on it (within ``LOCATE_TOL`` on every
        axis), that sample's arc length is where the course stopped — exact, where the restart
        only had the record's last flush."""
        for job_id in ids:
            try:
                blob = await self.db("load_trajectory", job_id)
                if not blob:
                    continue
                traj = decode(blob)
                q, s = traj.q_array(), traj.s_array()
                d = np.abs(q - q_now).max(axis=1)
                k = int(np.argmin(d))
                if d[k] > LOCATE_TOL:
                    continue  # moved since (jogged, homed): the record's position stays
                job = (await self.db("jobs", [job_id]))[0]
                was = job.interrupted_at_s
                why = (
                    f"{Q.RESTART_REASON}; the robot is at {s[k] * 1e3:.1f} mm along the course (its position "
                    f"when RSI came back" + (f"; the record ended at {was * 1e3:.1f} mm)" if was is not None else ")")
                )
                await self.db("locate_interrupted", job_id, float(s[k]), why)
                self.emit("located", job_id, why)
            except Exception as e:  # a lookup only: never a fault
                log.warning("job %d: could not locate the robot on its course: %s", job_id, e)

    def check_connection(self) -> None:
        """Called periodically: notice a robot that stopped sending (RSI stopped, e-stop, cable)."""
        if self.stream is None or self.endpoint.connected:
            return
        gap = time.monotonic() - self.endpoint.last_rx
        stream = self.stream
        self.endpoint.stream = None
        self.endpoint.robot_addr = None
        self.stream = None
        last_ak = (
            stream.current.ak[min(max(stream.index - 1, 0), stream.current.n - 1)] if stream.current.n else [0.0] * 6
        )
        asyncio.ensure_future(
            self._explain_silence(
                self.endpoint.last_delay, last_ak, stop_sent=self._final is not None and stream.current is self._final
            )
        )
        for r in list(self.running):
            if r.started is None:
                continue
            link = (
                f"the robot stopped sending RSI packets ({gap * 1e3:.0f} ms without a packet) during "
                f"{self._phase_name(r)}"
            )
            # a course already being stopped (abort, following error) ends here too: never left executing
            self._finish(r, r.outcome or "interrupted", f"{r.reason}; then {link}" if r.outcome else link)
        self.running.clear()
        self.state = "disconnected"
        self.message = "waiting for the robot"
        self.raise_fault(
            FAULT_LINK,
            f"robot connection lost ({gap * 1e3:.0f} ms without an RSI packet: RSI "
            "stopped, e-stop or cable?); restart RSI, then 'layla reset "
            f"{FAULT_LINK}' and 'layla resume'",
        )

    async def _explain_silence(self, last_delay: int, last_ak: list[float], stop_sent: bool) -> None:
        """Name the robot's likely stop reason (the emulator's published status where there is
        one, else what the link shows) and add it to the link fault."""
        from layla_kuka.krl_export import axiscorr_window
        from layla_kuka.rsi_stop import explain_silence, read_emulator_status

        rsi = self.cell.rsi
        try:
            emu = await asyncio.to_thread(read_emulator_status, rsi.listen_port)
            lo, hi = axiscorr_window(self.cell)
            why = explain_silence(
                last_delay=last_delay,
                timeout=rsi.timeout_packets,
                last_ak_deg=last_ak,
                window_lower_deg=lo,
                window_upper_deg=hi,
                stop_sent=stop_sent,
                emulator=emu,
            )
        except Exception as e:  # an explanation is a courtesy: never a second fault
            log.debug("no stop reason: %s", e)
            return
        if self.fault_kind == FAULT_LINK:
            self.fault = f"{self.fault} — robot side: {why}"
            self.holding_reason = f"fault {FAULT_LINK}: {self.fault}"
        self.emit("robot-stop-reason", None, why)

    def _phase_name(self, r: Running) -> str:
        rec = self.endpoint.recorder
        if rec.n and r.first_row is not None:
            ph = int(rec.phase[rec.n - 1])
            return PHASE_NAMES[ph]
        return "the course"

    # --- stream events (scheduled by the reply path) -------------------------------------------
    def _on_stream(self, what: str, seg: Segment) -> None:
        if what == "held":
            asyncio.ensure_future(self._rejoin(seg))
            return
        for r in self.running:
            if what == "start" and seg.id == r.segment.id:
                r.started = time.time()
                r.first_row = self._first_row_of(seg.id)
                self.state = "course"
                gc.disable()  # no collector pauses while a course streams
                asyncio.ensure_future(
                    self._set(r.job.id, Q.EXECUTING, "streaming to the robot", record_dir=str(self.records_dir))
                )
                self.emit("course-started", r.job.id, f"L{r.job.layer} C{r.job.course} started")
            elif what == "start" and r.transfer is not None and seg.id == r.transfer.id:
                self.state = "transfer"
            elif what == "end" and (
                seg.id == r.segment.id or (r.stop_segment is not None and seg.id == r.stop_segment.id)
            ):
                if r.stop_segment is not None and seg.id == r.segment.id:
                    continue  # the stop follows
                self._finish(r, r.outcome or "done", r.reason)
        if (
            what == "start"
            and seg.kind == "transfer"
            and not any(r.transfer is not None and r.transfer.id == seg.id for r in self.running)
        ):
            self.state = "transfer"
        if what == "last":
            self.wake.set()

    def _first_row_of(self, seg_id: int) -> int:
        rec = self.endpoint.recorder
        i = rec.n - 1
        while i > 0 and rec.seg[i - 1] == seg_id:
            i -= 1
        return i

    def _course_rows(self, r: Running) -> dict[str, np.ndarray]:
        """The recorder rows of a course so far (its own samples and its stop's)."""
        rec = self.endpoint.recorder
        start = r.first_row if r.first_row is not None else rec.n
        rows = rec.rows(start, rec.n)
        ids = [r.segment.id] + ([r.stop_segment.id] if r.stop_segment is not None else [])
        keep = np.isin(rows["seg"], ids)
        return {k: v[keep] for k, v in rows.items()}

    async def flush_records(self) -> None:
        """Append the rows recorded since the last call to the playing course's CSV (in the
        worker process), so that a daemon killed mid-course leaves its record up to ~0.5 s
        before. A failed write is a record fault: the course goes on, the queue holds after it."""
        for r in list(self.running):
            if r.started is None or r.flushing is not None or r.outcome:
                continue
            rows = self._course_rows(r)
            new = {k: v[r.csv_rows :] for k, v in rows.items()}
            if not len(new["ipoc"]):
                continue
            csv_path, _ = record_paths(self.records_dir, r.job.layer, r.job.course, r.job.id)
            fut = asyncio.get_running_loop().run_in_executor(
                record_pool(), partial(append_record_rows, csv_path, new, int(rows["ipoc"][0]), r.csv_rows == 0)
            )
            r.flushing = fut
            try:
                r.csv_rows += await fut
            except Exception as e:
                self._record_fault(r, e)
            finally:
                r.flushing = None

    def _record_fault(self, r: Running, e: BaseException) -> None:
        if self.fault_kind != FAULT_RECORD:
            self.raise_fault(
                FAULT_RECORD,
                f"the record of L{r.job.layer} C{r.job.course} (job {r.job.id}) could "
                f"not be written in {self.records_dir}: {e}; holding after this course",
                r.job.id,
            )

    def _finish(self, r: Running, outcome: str, reason: str) -> None:
        """A course left the stream: record it and update the queue (writes in a thread)."""
        if r in self.running:
            self.running.remove(r)
        rows = self._course_rows(r)
        s_last = s_reached(rows)
        interrupted_at = s_last if outcome in ("interrupted", "failed") else None
        if outcome == "done" and r.stop_segment is not None:
            outcome, interrupted_at = "interrupted", s_last
        r.outcome = outcome
        job = r.job
        finished = time.time()
        d = self.records_dir

        async def write() -> None:
            nonlocal reason
            if r.flushing is not None:
                await asyncio.wait([r.flushing])
            if r.stop_check is not None:  # a short stop may end before its check: the note goes in the record
                await asyncio.wait([r.stop_check], timeout=STOP_CHECK_WAIT)
                if r.stop_note and r.stop_note not in reason:
                    reason = f"{reason}; {r.stop_note}" if reason else r.stop_note
            try:
                _, repair = await self.db("load_plan_options", job.id)
            except Exception:  # the record is written anyway; the report then infers it
                repair = bool(r.traj.info.repairs)
            job_args: dict[str, Any] = dict(
                repair=bool(repair),
                written=r.csv_rows,
                job_id=job.id,
                source=job.source,
                layer=job.layer,
                course=job.course,
                outcome=outcome,
                reason=reason,
                started=r.started or finished,
                finished=finished,
                planned_speed=r.traj.info.laydown_speed,
                tcp=self.tcp,
                cycle_ms=self.cell.rsi.cycle_ms,
                interrupted_at_s=interrupted_at,
                tolerance=self.cell.tolerance,
                normals_source=r.traj.info.normals_source,
                repairs=list(r.traj.info.repairs),
                reversed=job.reversed,
                cell=self.cell.name,
                trajectory_digest=hashlib.sha256(r.traj.q).hexdigest(),
            )
            try:
                summary = await asyncio.get_running_loop().run_in_executor(
                    record_pool(),
                    partial(
                        write_course_record_by_name,
                        d,
                        rows,
                        robot_name=self.robot.name,
                        acc_max=self.robot.acc_max,
                        jerk_max=self.robot.jerk_max,
                        **job_args,
                    ),
                )
            except OSError as e:  # the records directory is full, read-only, gone
                self._record_fault(r, e)
                await self._set(
                    job.id,
                    Q.DEVIATED if outcome == "done" else Q.INTERRUPTED,
                    f"laid, but its record could not be written ({e}): not verified"
                    if outcome == "done"
                    else f"{reason or outcome}; its record could not be written ({e})",
                    interrupted_at_s=interrupted_at,
                )
                return
            except Exception as e:  # a broken worker must not lose the record: write it here
                log.warning("record worker failed (%s); writing in a thread", e)
                try:
                    summary = await asyncio.to_thread(write_course_record, d, rows, robot=self.robot, **job_args)
                except Exception as e2:
                    self._record_fault(r, e2)
                    await self._set(
                        job.id,
                        Q.DEVIATED if outcome == "done" else Q.INTERRUPTED,
                        f"record could not be written: {e2}",
                        interrupted_at_s=interrupted_at,
                    )
                    return
            verdict = summary.outcome  # done | deviated (judged against the cell's tolerances) | interrupted | failed
            state = {"done": Q.DONE, "deviated": Q.DEVIATED, "failed": Q.FAILED}.get(verdict, Q.INTERRUPTED)
            laid = (
                f"laid at {summary.measured_speed_mean * 1e3:.1f} mm/s (planned "
                f"{summary.planned_speed * 1e3:.1f}), speed in tolerance on "
                f"{100 * summary.speed_in_tolerance:.1f} % of the deposit, path error "
                f"{summary.path_error_max * 1e3:.2f} mm, {summary.robot_late} late cycle(s) seen by the robot"
            )
            why = {
                "done": reason or laid,
                "deviated": "done with deviations: " + "; ".join(summary.deviations) + f" ({laid})",
            }.get(verdict, reason or verdict)
            await self._set(job.id, state, why, record_dir=str(d), interrupted_at_s=interrupted_at)
            self.completed.append(job.id)
            where = f" at {interrupted_at * 1e3:.1f} mm" if interrupted_at is not None else ""
            self.emit(
                f"course-{verdict}", job.id, f"L{job.layer} C{job.course} {verdict}{where}: {why}; record {summary.csv}"
            )

        if r.started is not None:
            asyncio.ensure_future(write())
        self.wake.set()

    async def _set(self, job_id: int, state: str, reason: str, **fields) -> None:
        try:
            await self.db("set_state", job_id, state, reason, **fields)
        except Q.QueueError as e:
            log.warning("queue: %s", e)
        except Exception as e:  # the queue file cannot be written: hold after this course
            log.error("queue write failed: %s", e)
            if self.fault_kind != FAULT_RECORD:
                self.raise_fault(
                    FAULT_RECORD,
                    f"the queue could not be written ({e}): job {job_id} should be {state} ({reason}); holding",
                    job_id,
                )

    # --- scheduling -----------------------------------------------------------------------------
    async def run(self) -> None:
        """Keep the stream fed. Runs until cancelled."""
        while True:
            try:
                await asyncio.wait_for(self.wake.wait(), 0.05)
            except asyncio.TimeoutError:
                pass
            self.wake.clear()
            await self.after_reply()
            self.check_connection()
            self.update_estimate()
            self.monitor_inputs()
            now = time.monotonic()
            if now - self._last_flush >= RECORD_FLUSH_PERIOD and any(r.started is not None for r in self.running):
                self._last_flush = now
                asyncio.ensure_future(self.flush_records())
            if self.stream is None or self._busy:
                continue
            try:
                self._busy = True
                await self._schedule()
            except Exception as e:  # never let a bug kill the loop that answers the robot
                log.exception("scheduler error")
                self.raise_fault(FAULT_INTERNAL, f"internal error: {e}")
            finally:
                self._busy = False

    async def _schedule(self) -> None:
        stream = self.stream
        if stream.idle() and not self.running:
            if self.state not in ("idle", "disconnected"):
                self.state = "idle"
            gc.enable()
        if self.paused or self.fault:
            return
        queued_behind = [r for r in self.running if r.started is None]
        if queued_behind:
            return
        job = await self.db("next_ready")
        if job is not None and job.id not in self.cancelling and all(r.job.id != job.id for r in self.running):
            missing = self.inputs_not_ready()
            if missing:  # the tool or the laser is not ready: the robot holds where it is
                waiting = f"waiting for robot input {', '.join(missing)} before job {job.id}"
                if self.message != waiting:
                    self.message = waiting
                    self.emit("waiting", job.id, waiting)
                return
            await self._prepare(job)
            return
        if stream.idle() and not self.running:
            q_end = stream.last_command()
            if np.abs(q_end - self.home).max() > HOME_TOL:
                seg = await self._transfer_segment(q_end, self.home, stream)
                if seg is not None and self.stream is stream and not self.paused and stream.follows(seg):
                    stream.append(seg)
                    self.state = "transfer"
                    self.message = "moving home"

    async def _transfer_segment(
        self, q0: np.ndarray, q1: np.ndarray, stream: CommandStream, job_id: int | None = None
    ) -> Segment | None:
        after = stream.tail_history()
        try:
            q = await self._in_worker(
                prepare.checked_transfer,
                self.spec,
                self.limits,
                self.dt,
                q0,
                q1,
                self.box,
                self.tcp,
                after,
                self.rsi_start,
                self.axiscorr,
                self.cell,
                self.mold,
            )
        except TransferError as e:
            self.raise_fault(FAULT_TRANSFER, str(e), job_id)
            return None
        return make_segment(
            "transfer", q, self.rsi_start, sensor_type=self.cell.rsi.sensor_type, job_id=job_id, after=after
        )

    async def _in_worker(self, fn, *args):
        """Run ``fn(*args)`` in the worker process (never a thread of this one: see prepare.py)."""
        return await asyncio.get_running_loop().run_in_executor(record_pool(), partial(fn, *args))

    async def _prepare(self, job: Q.Job) -> None:
        """Transfer + course segments for a ready job, checked, appended to the stream."""
        stream = self.stream
        blob = await self.db("load_trajectory", job.id)
        problems = (
            ["no trajectory stored"]
            if blob is None
            else await self._in_worker(prepare.check_plan, self.spec, self.dt, blob)
        )
        if problems:
            bad = "trajectory rejected: " + "; ".join(problems[:3])
            await self._set(job.id, Q.FAILED, bad)
            self.emit("rejected", job.id, bad)
            return
        traj = decode(blob)
        q_from = stream.last_command()
        # the mold box the enqueuing client computed from its file: the daemon opens no path a
        # client names
        box = await self.db("load_box", job.id, self.cell)
        # … and its mold as the client sent it: a curved mold's surface is checked against, not
        # the box (the reconstruction itself, or the digest of this cell's own mesh)
        mold, _ = await self.db("load_plan_options", job.id)
        self.box, self.mold = box, mold
        q = traj.q_array()
        tail = stream.tail_history()
        try:
            tr, bounds = await self._in_worker(
                prepare.course_transfer,
                self.spec,
                self.limits,
                self.dt,
                q_from,
                q,
                traj.s_array(),
                box,
                self.tcp,
                tail,
                self.rsi_start,
                self.axiscorr,
                self.cell,
                traj.phase_array(),
                mold,
            )
        except TransferError as e:
            msg = f"not streamed: {e}"
            await self._set(job.id, Q.FAILED, msg)
            self.emit("rejected", job.id, msg)
            return
        sensor = self.cell.rsi.sensor_type
        t_seg = make_segment("transfer", tr, self.rsi_start, sensor_type=sensor, job_id=job.id, after=tail)
        c_seg = make_segment(
            "course",
            q,
            self.rsi_start,
            sensor_type=sensor,
            phase=traj.phase_array(),
            s=traj.s_array(),
            laser=delayed(traj.laser_array(), self.cell.rsi.laser_delay_ticks),
            job_id=job.id,
            after=np.concatenate((tail, tr))[-3:],
        )
        # the stream may have changed while we computed (abort, pause, disconnect, cancel)
        if self.stream is not stream or self.paused or not stream.follows(t_seg) or job.id in self.cancelling:
            return
        stream.append(t_seg)
        stream.append(c_seg)
        self.running.append(Running(job, traj, c_seg, t_seg, stop_bounds=bounds))
        self.message = f"next: L{job.layer} C{job.course}"
        self.emit("course-queued", job.id, f"L{job.layer} C{job.course} prepared ({traj.n} ticks)")

    # --- operator commands ------------------------------------------------------------------------
    def raise_fault(self, kind: str, message: str, job_id: int | None = None) -> None:
        """Hold (no new motion) until an operator clears ``kind`` with :meth:`reset`; a course
        that is playing finishes or stops as already streamed."""
        self.paused = True
        self.fault, self.fault_kind = message, kind
        self.holding_reason = f"fault {kind}: {message}"
        self.emit("fault", job_id, f"{kind}: {message}")

    def pause(self) -> str:
        """Hold after the current course: drop what is queued behind it."""
        self.paused = True
        self.holding_reason = "paused by the operator ('layla resume' to go on)"
        dropped = self._drop_queued()
        return "pausing after the current course" + (f" ({dropped} prepared course(s) put back)" if dropped else "")

    def resume(self) -> tuple[bool, str]:
        """Let the robot move: lay the queue (and go home after it). Refused while a fault is
        active: clearing a fault is its own command (:meth:`reset`)."""
        if self.fault:
            return False, (
                f"not resumed: fault '{self.fault_kind}' is active ({self.fault}); clear it with "
                f"'layla reset {self.fault_kind}' first"
            )
        was = self.paused
        self.paused = False
        self.holding_reason = ""
        self.wake.set()
        if self.stream is None:
            return True, "resumed: the robot will move once its RSI program runs and connects"
        return True, "resumed" if was else "already running"

    def reset(self, kind: str) -> tuple[bool, str]:
        """Clear the active fault, which the operator names (:data:`FAULT_KINDS`). The daemon
        keeps holding: motion needs a :meth:`resume` after it."""
        if not self.fault:
            return False, "no fault is active"
        if kind != self.fault_kind:
            return False, f"the active fault is '{self.fault_kind}' ({self.fault}), not '{kind}'"
        if kind == FAULT_LINK and self.stream is None:
            return False, "the robot is still not connected: start its RSI program first"
        was = self.fault
        self.fault = self.fault_kind = ""
        self.holding_reason = "fault cleared; holding until 'layla resume'"
        self.emit("fault-cleared", None, f"{kind}: {was}")
        return True, f"cleared fault '{kind}' ({was}); the robot holds until 'layla resume'"

    def withdraw(self, job_ids: set[int]) -> tuple[list[int], list[int]]:
        """Take prepared courses of ``job_ids`` out of the stream before they start.

        Returns ``(withdrawn, playing)``: the jobs removed from the stream, and those of
        ``job_ids`` already playing (their transfer or course is being sent: only an abort
        stops them). Segments queued behind a withdrawn course are dropped with it and their
        courses put back (they are prepared again, from the new end of the stream)."""
        playing = [r.job.id for r in self.running if r.job.id in job_ids and self._is_playing(r)]
        hit = [r for r in self.running if r.job.id in job_ids and not self._is_playing(r)]
        if not hit:
            return [], playing
        self._drop_queued()
        return [r.job.id for r in hit], playing

    def _is_playing(self, r: Running) -> bool:
        """Whether any sample of the course or of its transfer has been streamed."""
        stream = self.stream
        if r.started is not None or stream is None:
            return r.started is not None
        return stream.current.id in (r.segment.id, r.transfer.id if r.transfer is not None else -1)

    def _drop_queued(self) -> int:
        """Drop the prepared courses that have not started (their transfer not playing either)."""
        stream = self.stream
        if stream is None:
            return 0
        queued = [r for r in self.running if not self._is_playing(r)]
        if not queued:
            return 0
        ids = {s.id for r in queued for s in (r.segment, r.transfer) if s is not None}
        pending = stream.drop_pending()
        keep: list[Segment] = []
        for seg in pending:
            if seg.id in ids:
                break  # everything behind a dropped course continued from it
            keep.append(seg)
        for seg in keep:
            stream.append(seg)
        for r in queued:
            self.running.remove(r)
        return len(queued)

    async def after_reply(self) -> None:
        """Wait until the reply path has just answered a packet (at most two cycles; at once
        without a robot): what runs on the loop next has the cycle to itself."""
        if self.stream is None or not self.endpoint.connected:
            return
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(self.endpoint.next_reply(), 2 * self.dt)

    async def abort_now(self, reason: str = "aborted by the operator") -> str:
        """:meth:`abort`, computed right after a reply went out (:meth:`after_reply`): the stop
        is spliced before the next packet, and its computation never delays a reply."""
        await self.after_reply()
        return self.abort(reason)

    def abort(self, reason: str = "aborted by the operator") -> str:
        """Stop now, from the next packet on: along the course if one is streaming (laser off),
        else a jerk-limited stop. Computed here on the loop (well under a millisecond) and
        spliced at the first sample not yet sent, checked as it will be streamed."""
        t0 = time.perf_counter()
        try:
            return self._abort(reason)
        finally:
            log.info("abort (%s): stop computed and spliced in %.2f ms", reason, 1e3 * (time.perf_counter() - t0))

    def _abort(self, reason: str) -> str:
        self.paused = True
        self.holding_reason = f"{reason} ('layla resume' to go on)"
        stream = self.stream
        if stream is None:
            return "nothing to abort (robot not connected)"
        self._drop_queued()
        cur = stream.current
        at = stream.index  # the first sample not sent yet
        if not stream.frozen:
            # index 0: the robot did not take the segment's first sample, which goes out again
            # next; the stop follows it (a splice keeps at least one sample of the segment)
            at = max(at, 1)
        if stream.idle() or at >= cur.n - 1:
            stream.drop_pending()
            return "stopped (the robot was at rest or about to be)"
        playing = next((r for r in self.running if r.segment.id == cur.id), None)
        if stream.frozen:
            # the robot stands still at the sample it holds (several held cycles): the stop is to
            # stay there, checked after the robot's own view of the hold
            seg = self._stay_stop(
                stream.held_command(), cur.s[max(at - 1, 0) :][:1], playing.job.id if playing else None
            )
            why = ""
        else:
            after = stream.history_before(at)
            stop, why = self._stop_from(cur, at, playing)
            seg = None
        if seg is None and stop is None:
            if playing is not None:
                playing.outcome, playing.reason = "interrupted", f"abort: {why}; the course ran to its end"
            stream.drop_pending()
            self.emit("abort-refused", playing.job.id if playing else None, why)
            return f"no stop passes the safety check ({why}): the robot completes the current segment and holds"
        if seg is None:
            seg = make_segment(
                "stop",
                stop[0],
                self.rsi_start,
                sensor_type=self.cell.rsi.sensor_type,
                phase=np.full(len(stop[0]), STOP, np.uint8),
                s=stop[1],
                job_id=playing.job.id if playing else None,
                after=after,
            )
        stream.replace_rest(at, seg)
        self._check_stop(seg, playing)
        for r in [r for r in self.running if r.started is None]:
            self.running.remove(r)  # its course will not follow the stop (the job stays ready)
        self.state = "stopping"
        if playing is not None:
            playing.stop_segment = seg
            playing.outcome = "interrupted"
            playing.reason = reason
            return f"stopping along the course (laser off), job {playing.job.id}" + (f" ({why})" if why else "")
        return "stopping the transfer" + (f" ({why})" if why else "")

    def _check_stop(self, seg: Segment, playing: Running | None) -> None:
        """The stop just spliced, against the cell's collision model in the worker process — after
        the splice (stopping is never delayed for it) and never on the reply path. A stop that
        would collide or come within ``safety.min_clearance`` is said in the daemon's log, as an
        event and in the course's record (its reason)."""
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # no loop (a unit test driving the executor by hand): nothing to schedule
            return
        job_id = playing.job.id if playing is not None else None

        async def check() -> None:
            try:
                note = await self._in_worker(
                    prepare.stop_clearance, self.spec, self.cell, self.box, seg.q, self.dt, self.mold
                )
            except Exception as e:  # the worker is gone: say so, the stop streams anyway
                note = f"the abort stop could not be checked for collisions: {e}"
            if not note:
                return
            log.warning("%s", note)
            self.emit("stop-collision", job_id, note)
            if playing is not None and playing.stop_segment is seg:
                playing.stop_note = note
                playing.reason = f"{playing.reason}; {note}"

        self._stop_check = loop.create_task(check())
        if playing is not None:
            playing.stop_check = self._stop_check

    async def _rejoin(self, seg: Segment) -> None:
        """The robot stood still for several cycles mid-segment (the stream is frozen at the
        sample it holds): splice a jerk-limited ramp from rest back onto the plan (worker
        process), checked after the robot's own view (three times the held sample). If none
        fits, end the segment there with a hold (a course is then interrupted, and says why)."""
        stream = self.stream
        at = stream.index
        held = stream.held_command()
        after = np.repeat(held[None], 3, axis=0)
        why = ""
        # the plan from the held command on, as tick h of (q, s, laser, phase): the segment's own
        # sample at − 1, or, held before its first sample, the command it follows put in front
        if at:
            q, s, laser, phase, h = seg.q, seg.s, seg.laser, seg.phase, at - 1
        else:
            q = np.concatenate((held[None], seg.q))
            s = np.concatenate((seg.s[:1], seg.s))
            laser = np.concatenate(([0.0], seg.laser))
            phase = np.concatenate((seg.phase[:1], seg.phase))
            h = 0
        if np.all(q[h:] == held):  # the rest of the segment stands there: nothing to rejoin
            nxt = stream.pending[0] if stream.pending else None
            if nxt is not None and nxt.kind == "stop" and not np.array_equal(nxt.after, after):
                # held after the last sample kept before a stop that was spliced in while the
                # robot moved: that stop goes on at the speed the robot no longer has (from rest,
                # a jerk far over the limit); the robot already stands, so the stop is to stay
                self._stay_instead(stream, nxt, held)
                return
            stream.unfreeze()
            return
        try:
            qr, j = await self._in_worker(prepare.rejoin, self.spec, self.dt, q, h, self.rsi_start, self.axiscorr)
        except TransferError as e:
            qr, why = None, str(e)
        # splice once the robot takes replies again (the hold it is sent is on time): while it
        # still holds, the stream stays frozen and its index — the rejoin point — does not move
        t_end = time.monotonic() + 2.0
        while self.endpoint.last_delay and self.stream is stream and stream.frozen and time.monotonic() < t_end:
            await asyncio.sleep(self.dt)
        if self.stream is not stream or not stream.frozen or stream.current.id != seg.id or stream.index != at:
            return  # the stream changed meanwhile (abort, disconnect)
        self.rejoins += 1
        if qr is not None:
            m = len(qr)
            u = joint_arc(q)
            ur = joint_arc(np.concatenate((q[h : h + 1], qr)))[1:] + u[h]
            s_r = np.interp(ur, u, s)
            step_plan = np.interp(ur, u[1:], np.diff(u))  # the plan's path step per tick there
            step = np.diff(np.concatenate(([u[h]], ur)))
            laser_r = np.interp(ur, u, laser) * np.clip(step / np.maximum(step_plan, 1e-12), 0.0, 1.0)
            phase_r = phase[np.clip(np.searchsorted(u, ur), 0, len(q) - 1)]
            tail = make_segment(
                seg.kind,
                np.concatenate((qr, q[j + 1 :])),
                self.rsi_start,
                sensor_type=self.cell.rsi.sensor_type,
                phase=np.concatenate((phase_r, phase[j + 1 :])),
                s=np.concatenate((s_r, s[j + 1 :])),
                laser=np.concatenate((laser_r, laser[j + 1 :])),
                job_id=seg.job_id,
                after=after,
            )
            stream.rejoin(seg.id, at, tail)
            self.emit(
                "rejoined",
                seg.job_id,
                f"the robot held for several cycles {f'at sample {at - 1} of the' if at else 'before the first sample of the'} "
                f"{seg.kind}; rejoined the plan at sample {j - (0 if at else 1)} with a {m * self.dt * 1e3:.0f} ms ramp",
            )
            return
        hold = make_segment(
            "hold", held[None], self.rsi_start, sensor_type=self.cell.rsi.sensor_type, job_id=seg.job_id, after=after
        )
        stream.replace_rest(at, hold)
        playing = next((r for r in self.running if r.segment.id == seg.id), None)
        if playing is not None:
            playing.stop_segment = hold
            playing.outcome, playing.reason = "interrupted", f"the robot held and the plan could not be rejoined: {why}"
        self.raise_fault(FAULT_INTERNAL, f"could not rejoin the plan after the robot held: {why}", seg.job_id)

    def _stay_stop(self, held: np.ndarray, s: np.ndarray, job_id: int | None) -> Segment:
        """A stop that stays at ``held`` (6,), where the robot stands (frozen), checked from that
        rest (the held command three times); ``s``: its arc length (1,)."""
        q = held[None]
        return make_segment(
            "stop",
            q,
            self.rsi_start,
            sensor_type=self.cell.rsi.sensor_type,
            phase=np.full(1, STOP, np.uint8),
            s=s,
            job_id=job_id,
            after=np.repeat(q, 3, axis=0),
        )

    def _stay_instead(self, stream, stop: Segment, held: np.ndarray) -> None:
        """Replace the pending ``stop`` (planned from motion) by one that stays at ``held``, where
        the robot stands (frozen), as :meth:`_abort` does when the abort comes while it holds."""
        stay = self._stay_stop(held, stop.s[:1], stop.job_id)
        stream.replace_rest(stream.index, stay)
        for r in self.running:
            if r.stop_segment is stop:
                r.stop_segment = stay
        log.info(
            "the robot held right before the stop spliced in while it moved: it stays where it stands (job %s)",
            stop.job_id,
        )

    def end_rsi(self) -> str:
        """Daemon shutdown: stop along the path (as :meth:`abort`, reason "daemon stopped"),
        then send ``<Stop>1</Stop>`` with the rest position so the robot ends RSI cleanly
        instead of timing out. Poll :meth:`rsi_ended` for the Stop to be sent."""
        if self.stream is None:
            return "robot not connected"
        note = self.abort("daemon stopped")
        stream = self.stream
        q_end = stream.last_command()
        fin = make_segment(
            "hold",
            q_end[None],
            self.rsi_start,
            sensor_type=self.cell.rsi.sensor_type,
            stop_at_end=True,
            after=stream.tail_history(),
        )
        chk = check_commands(fin.q, fin.after, self.robot, self.rsi_start, self.axiscorr, self.dt)
        if not chk.ok:  # the stop ends at rest: holding there always passes
            return f"{note}; RSI not ended: {chk.message}"
        stream.append(fin)
        self._final = fin
        return f"{note}; then ending RSI (<Stop>1</Stop>)"

    def rsi_ended(self) -> bool:
        """The final ``<Stop>`` sample of :meth:`end_rsi` has been sent (or there is no robot)."""
        fin = self._final
        stream = self.stream
        return stream is None or fin is None or (stream.current is fin and stream.index >= fin.n)

    def _stop_from(
        self, cur: Segment, at: int, playing: Running | None
    ) -> tuple[tuple[np.ndarray, np.ndarray] | None, str]:
        """A stop continuing the stream after sample ``at − 1`` of ``cur`` that passes
        :func:`check_commands` as streamed: ``((q (m, 6), s (m,)), note)`` or ``(None, why)``.
        Along the course's path first; else (or on a transfer) each joint to rest (ruckig)."""
        after = self.stream.history_before(at)
        why = ""
        if playing is not None and playing.stop_bounds is not None:
            try:
                qs, ss = plan_path_stop(cur.q, cur.s, at - 1, self.dt, *playing.stop_bounds)
                chk = check_commands(qs, after, self.robot, self.rsi_start, self.axiscorr, self.dt)
                if chk.ok:
                    return (qs, ss), ""
                why = f"the stop along the path fails the check: {chk.message}"
            except TransferError as e:
                why = f"no stop along the path: {e}"
        elif playing is not None:
            why = "no stop along the path fits the limits at this speed"
        q0, v0, a0 = tick_state(self.stream.history_before(at, 4), self.dt)
        try:
            qs = plan_stop(q0, v0, a0, self.limits, self.dt)
        except TransferError as e:
            return None, f"{why + '; ' if why else ''}no joint stop: {e}"
        chk = check_commands(qs, after, self.robot, self.rsi_start, self.axiscorr, self.dt)
        if not chk.ok:
            return None, f"{why + '; ' if why else ''}the joint stop fails the check: {chk.message}"
        s = np.full(len(qs), cur.s[at - 1]) if playing is not None else None
        return (qs, s if s is not None else np.zeros(len(qs))), (why + "; stopping each joint instead" if why else "")

    # --- estimation ------------------------------------------------------------------------------
    def update_estimate(self) -> None:
        """Feed the feedback received since the last call to the Kalman filter (off the reply path)."""
        rec = self.endpoint.recorder
        n = rec.n
        if n <= self._est_row:
            return
        start = max(self._est_row, n - 16)  # bounded work per call; after a gap only the recent history matters
        act = np.radians(rec.act[start:n])
        for q in act:
            self.estimator.update(q)
        self._est_row = n
        q, qd, _ = self.estimator.state
        self.measured_speed = tcp_speed(self.robot, q, qd, self.tcp)
        self.monitor_following(start, n)

    def monitor_following(self, start: int, n: int) -> None:
        """Following error of recorder rows [start, n): the distance (m) of each actual TCP from
        the nearest commanded TCP of the last ``tolerance.following_window`` (servo lag allowed).
        Beyond ``tolerance.following_error`` the robot is stalled, blocked or elsewhere: the
        playing course is stopped and fails, and the daemon faults (holds until reset)."""
        rec = self.endpoint.recorder
        tol = self.cell.tolerance
        lag = int(round(tol.following_window / self.dt))
        lo = max(start - lag, self._est_floor)
        if n - start < 1 or self.stream is None or lo >= n:
            return
        pc = (fk(self.robot, rec.cmd[lo:n]) @ self.tcp)[:, :3, 3]
        pa = (fk(self.robot, np.radians(rec.act[start:n])) @ self.tcp)[:, :3, 3]
        err = np.empty(n - start)
        for i in range(n - start):  # ≤ 16 rows per call, each against ≤ lag + 1 commands
            t = start + i - lo
            err[i] = np.linalg.norm(pc[max(t - lag, 0) : t + 1] - pa[i], axis=1).min()
        worst = int(np.argmax(err))
        self.following_error = float(err[-1])
        if err[worst] <= tol.following_error or self.fault_kind == FAULT_FOLLOWING:
            return
        row = start + worst
        playing = next((r for r in self.running if r.started is not None and not r.outcome), None)
        where = f" at {rec.s[row] * 1e3:.1f} mm of L{playing.job.layer} C{playing.job.course}" if playing else ""
        msg = (
            f"following error {err[worst] * 1e3:.1f} mm (limit {tol.following_error * 1e3:g} mm){where}: the "
            "robot does not follow its commands (stalled, blocked or overridden)"
        )
        note = self.abort("following error")
        if playing is not None:
            playing.outcome, playing.reason = "failed", msg
        self.raise_fault(FAULT_FOLLOWING, f"{msg}; {note}", playing.job.id if playing else None)

    def on_recorder_trim(self, dropped: int) -> None:
        self._est_row = max(self._est_row - dropped, 0)
        self._est_floor = max(self._est_floor - dropped, 0)
        for r in self.running:
            if r.first_row is not None:
                r.first_row -= dropped
