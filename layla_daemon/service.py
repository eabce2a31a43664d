"""The cell daemon process (``layla daemon``): one asyncio loop owning RSI, the queue and execution.

Tasks on the loop:
  * the RSI endpoint (:mod:`layla_daemon.loop`) — answers every robot packet at once;
  * the executor (:mod:`layla_daemon.executor`) — keeps the command stream fed;
  * the planning task — sends queued courses to the planner process (``layla/<cell>/plan``),
    a few ahead of execution, validates and stores what comes back;
  * the status task — publishes :class:`~layla_planner.messages.Status` at 10 Hz.
Operator commands arrive as Zenoh queries on ``layla/<cell>/cmd/<verb>`` (enqueue, queue,
pause, resume, abort, cancel, reset, status); their handlers run on Zenoh threads and hand the work
to the loop. SQLite and file access run in worker threads, never on the loop.
"""

from __future__ import annotations

import asyncio
import gc
import logging
import os
import signal
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache, partial
from pathlib import Path

import numpy as np

from layla_planner import bus
from layla_planner.cell import CellConfig
from layla_planner.laminate import LaminateError, index_laminate
from layla_planner.placement import StackingDecision, course_as_laid, resolve_stacking
from layla_planner.messages import (CommandReply, CurrentCourse, EnqueueRequest, Event, JobView, PlanReply,
                                    PlanRequest, ResetRequest, RsiHealth, Status)
from layla_planner.trajectory import decode

from . import queue as Q
from .executor import POOL_WORKERS, Executor, record_pool, shutdown_record_pool
from .loop import RsiEndpoint
from .records import record_paths, run_directory, where_the_record_ends
from .prepare import check_plan

log = logging.getLogger("layla.daemon")

#: Courses planned ahead of execution (ready + being planned).
LOOKAHEAD = 3
#: How long a plan request may wait for the planner (matching + planning), s.
PLAN_TIMEOUT = 5.0
STATUS_PERIOD = 0.1
#: GIL switch interval while the daemon runs, s (Python's default is 5 ms).
SWITCH_INTERVAL = 0.0002


@lru_cache(maxsize=32)
def _index(path: str, mtime: float):
    return index_laminate(path)


def laminate_index(path: str):
    p = Path(path)
    return _index(str(p.resolve()), p.stat().st_mtime)


class Daemon:
    def __init__(self, cell: CellConfig, records_root: str | Path | None = None, queue_db: str | Path | None = None,
                 realtime: int | None = None):
        self.cell = cell
        self.realtime = realtime
        self.keys = bus.Keys(cell.name)
        self.records_root = Path(records_root or cell.records_dir)
        self.queue_path = Path(queue_db or cell.queue_db)
        self.queue: Q.CourseQueue | None = None
        self.session = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.endpoint: RsiEndpoint | None = None
        self.executor: Executor | None = None
        self.planner_status = "not contacted yet"
        self._tasks: list[asyncio.Task] = []
        self._status_pub = None
        self._event_pub = None
        self._counts: dict[str, int] = {}
        self._stacking: dict[tuple[str, float], StackingDecision] = {}
        self._jobs: list[JobView] = []

    # --- helpers ------------------------------------------------------------------------------------
    async def db(self, name: str, *args, **kw):
        return await asyncio.to_thread(getattr(self.queue, name), *args, **kw)

    def emit(self, kind: str, job_id: int | None, message: str) -> None:
        log.info("%s%s: %s", kind, f" job {job_id}" if job_id is not None else "", message)
        if self._event_pub is not None:
            try:
                self._event_pub.put(bus.pack(Event(time=time.time(), kind=kind, job_id=job_id, message=message)))
            except Exception as e:
                log.debug("event not published: %s", e)

    # --- commands (Zenoh threads → loop) ----------------------------------------------------------------
    def _serve(self, verb: str, coro_fn) -> None:
        def handler(payload: bytes) -> bytes:
            fut = asyncio.run_coroutine_threadsafe(coro_fn(payload), self.loop)
            return bus.pack(fut.result(timeout=20.0))
        bus.serve(self.session, self.keys.cmd(verb), handler)

    async def cmd_enqueue(self, payload: bytes) -> CommandReply:
        req = bus.unpack(payload, EnqueueRequest)

        def check():
            problems = []
            for it in req.items:
                try:
                    laminate_index(it.source).entry(it.layer, it.course)
                except (LaminateError, OSError) as e:
                    problems.append(str(e))
            return problems

        problems = await asyncio.to_thread(check)
        if problems:
            return CommandReply(ok=False, message="; ".join(problems[:5]))
        ids = await self.db("enqueue_many", [(str(Path(i.source).resolve()), i.layer, i.course, i.reversed)
                                             for i in req.items])
        self.emit("enqueued", None, f"{len(ids)} course(s): jobs {ids[0]}–{ids[-1]}" if ids else "nothing")
        note = ""
        if not self.endpoint.connected:
            note = " (the robot is not connected: they wait until its RSI program runs)"
        elif self.executor.paused or self.executor.fault:
            note = " (the daemon is paused: 'layla resume' to lay them)"
        return CommandReply(message=f"enqueued {len(ids)} course(s){note}", ids=ids)

    async def cmd_queue(self, payload: bytes) -> CommandReply:
        jobs = await self.db("list")
        return CommandReply(jobs=[_view(j) for j in jobs], message=_counts_text(await self.db("counts")))

    async def cmd_pause(self, payload: bytes) -> CommandReply:
        return CommandReply(message=self.executor.pause())

    async def cmd_resume(self, payload: bytes) -> CommandReply:
        ok, message = self.executor.resume()
        return CommandReply(ok=ok, message=message)

    async def cmd_abort(self, payload: bytes) -> CommandReply:
        return CommandReply(message=self.executor.abort())

    async def cmd_reset(self, payload: bytes) -> CommandReply:
        req = bus.unpack(payload, ResetRequest)
        reset = getattr(self.executor, "reset", None)
        if reset is None:
            return CommandReply(ok=False, message="reset is not supported yet by this daemon")
        ok, message = reset(req.fault)
        return CommandReply(ok=ok, message=message)

    async def cmd_cancel(self, payload: bytes) -> CommandReply:
        ids = await self.db("cancel", "all queued")
        return CommandReply(message=f"cancelled {len(ids)} job(s) not yet executing", ids=ids)

    async def cmd_status(self, payload: bytes) -> Status:
        return self.status()

    # --- planning ---------------------------------------------------------------------------------
    def _course_for(self, job: Q.Job):
        """The job's course as it is laid: stacked on the plies below it (worker thread)."""
        idx = laminate_index(job.source)
        key = (job.source, Path(job.source).stat().st_mtime)
        if key not in self._stacking:
            self._stacking[key] = resolve_stacking(idx, self.cell, "auto")
        return course_as_laid(idx, job.layer, job.course, self.cell, stacking=self._stacking[key])

    async def planning_task(self) -> None:
        backoff = 0.0
        while True:
            await asyncio.sleep(0.1 + backoff)
            counts = await self.db("counts")
            if counts.get(Q.READY, 0) + counts.get(Q.PLANNING, 0) >= LOOKAHEAD:
                continue
            job = await self.db("next_to_plan")
            if job is None:
                continue
            await self.db("set_state", job.id, Q.PLANNING, "sent to the planner")
            try:
                course = await asyncio.to_thread(self._course_for, job)
            except (LaminateError, OSError) as e:
                await self.db("set_state", job.id, Q.FAILED, str(e))
                self.emit("plan-failed", job.id, str(e))
                continue
            req = PlanRequest.for_course(course, job.id, job.reversed)
            try:
                data = await asyncio.to_thread(bus.request, self.session, self.keys.plan, bus.pack(req), PLAN_TIMEOUT)
            except bus.BusError as e:
                self.planner_status = f"unreachable: {e}"
                await self.db("set_state", job.id, Q.QUEUED, f"waiting for the planner ({e})")
                if backoff == 0.0:
                    self.emit("planner-unreachable", job.id, str(e))
                backoff = 1.0
                continue
            if backoff:
                self.emit("planner-back", None, "the planner answers again")
            backoff = 0.0
            self.planner_status = "ok"
            reply = bus.unpack(data, PlanReply)
            if not reply.ok:
                await self.db("set_state", job.id, Q.FAILED, reply.error)
                self.emit("plan-failed", job.id, reply.error)
                continue
            problems = await self.loop.run_in_executor(
                record_pool(), partial(check_plan, self.executor.spec, self.cell.rsi.cycle_ms / 1000, reply.trajectory))
            if problems:
                why = "planner sent an invalid trajectory: " + "; ".join(problems[:3])
                await self.db("set_state", job.id, Q.FAILED, why)
                self.emit("rejected", job.id, why)
                continue
            traj = decode(reply.trajectory)
            await self.db("set_state", job.id, Q.READY,
                          f"planned: {traj.info.length * 1e3:.0f} mm at {traj.info.laydown_speed:.4f} m/s"
                          + (f" ({traj.info.speed_limited_by})" if traj.info.speed_limited_by else ""),
                          trajectory=reply.trajectory)
            self.executor.wake.set()

    # --- status ---------------------------------------------------------------------------------
    def status(self) -> Status:
        ex, ep = self.executor, self.endpoint
        p50, p99, pmax = ep.latency_percentiles()
        cur = None
        rec = ep.recorder
        for r in ex.running:
            if r.started is not None and rec.n:
                i = rec.n - 1
                ph = int(rec.phase[i])
                cur = CurrentCourse(job_id=r.job.id, layer=r.job.layer, course=r.job.course, source=r.job.source,
                                    phase=("approach", "deposit", "retract", "transfer", "stop", "hold")[ph],
                                    s=float(rec.s[i]), length=r.traj.info.length,
                                    planned_speed=r.traj.info.laydown_speed, measured_speed=ex.measured_speed,
                                    laser=0.0)
                break
        q_cmd = rec.cmd[rec.n - 1].tolist() if rec.n else []
        q_act = np.radians(rec.act[rec.n - 1]).tolist() if rec.n else []
        return Status(time=time.time(), cell=self.cell.name, state=ex.state, paused=ex.paused, message=ex.message,
                      fault=ex.fault, fault_kind=getattr(ex, "fault_kind", ""),
                      holding_reason=getattr(ex, "holding_reason", ""), q_cmd=q_cmd, q_act=q_act, lower=ex.robot.lower.tolist(),
                      upper=ex.robot.upper.tolist(), current=cur,
                      rsi=RsiHealth(connected=ep.connected, packets=ep.packets, robot_late=getattr(ep, "robot_late", 0), latency_p50_us=p50, latency_p99_us=p99,
                                    latency_max_us=pmax, late_replies=ep.late, ipoc_gaps=ep.ipoc_gaps,
                                    delay=ep.last_delay, max_delay=ep.max_delay),
                      queue=dict(self._counts), planner=self.planner_status, jobs=list(self._jobs))

    async def status_task(self) -> None:
        n = 0
        while True:
            await asyncio.sleep(STATUS_PERIOD)
            if n % 5 == 0:
                jobs = await self.db("list")
                self._counts = await self.db("counts")
                active = [j for j in jobs if j.state not in Q.FINAL_STATES]
                done = [j for j in jobs if j.state in Q.FINAL_STATES]
                done.sort(key=lambda j: j.updated)
                self._jobs = [_view(j) for j in active[:12] + done[-6:]]
            n += 1
            st = self.status()
            if st.current is not None and n % 5 == 0:
                await self.db("note_progress", st.current.job_id, st.current.s)
            try:
                self._status_pub.put(bus.pack(st))
            except Exception as e:
                log.debug("status not published: %s", e)
            # keep the tick recorder small while idle
            rec = self.endpoint.recorder
            if self.executor.stream is not None and self.executor.stream.idle() and not self.executor.running \
                    and rec.n > 50_000:
                self.executor.on_recorder_trim(rec.trim(rec.n - 1000))

    # --- life cycle -----------------------------------------------------------------------------
    async def main(self) -> int:
        # worker threads (ruckig, formatting, SQLite) must hand the GIL back quickly so the
        # reply path answers within a fraction of the 4 ms cycle
        sys.setswitchinterval(SWITCH_INTERVAL)
        self.loop = asyncio.get_running_loop()
        # worker threads never run at the reply path's real-time priority (they inherit it)
        self.loop.set_default_executor(ThreadPoolExecutor(max_workers=4, thread_name_prefix="layla-worker",
                                                          initializer=normal_priority))
        # start the worker processes first: before the robot's packets arrive (their imports take
        # a CPU for a second), and before this thread turns real-time (they would inherit it)
        pool = record_pool()
        await asyncio.gather(*(self.loop.run_in_executor(pool, time.sleep, 0.3) for _ in range(POOL_WORKERS)))
        self.queue = Q.CourseQueue(self.queue_path)
        for job in self.queue.list(Q.EXECUTING):  # where the robot was: from the record it left
            if job.record_dir:
                s_end = where_the_record_ends(record_paths(Path(job.record_dir), job.layer, job.course, job.id)[0])
                if s_end is not None:
                    self.queue.note_progress(job.id, s_end)
        changed = self.queue.recover_after_restart()
        records = run_directory(self.records_root)
        cfg = self.cell.rsi
        self.endpoint = await RsiEndpoint.open(cfg.listen_host, cfg.listen_port, cycle_ms=cfg.cycle_ms,
                                              timeout_packets=cfg.timeout_packets, robot_host=cfg.robot_host or None,
                                              robot_port=cfg.robot_port, rejoin_after_held=cfg.rejoin_after_held,
                                              on_impostor=lambda addr, why: self.emit(
                                                  "impostor", None, f"ignored RSI packets from {addr[0]}:{addr[1]} "
                                                                    f"({why})"))
        self.executor = Executor(self.cell, self.endpoint, self.db, self.emit, records)
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self.loop.add_signal_handler(sig, stop.set)
            except (NotImplementedError, RuntimeError):
                pass
        with bus.session(self.cell.zenoh, cell=self.cell.name, role="daemon") as s:
            self.session = s
            self._status_pub = s.declare_publisher(self.keys.status)
            self._event_pub = s.declare_publisher(self.keys.event)
            for verb in ("enqueue", "queue", "pause", "resume", "abort", "cancel", "reset", "status"):
                self._serve(verb, getattr(self, f"cmd_{verb}"))
            for job in changed:
                self.emit("recovered", job.id, f"after restart: {job.state} ({job.reason})")
            log.info("daemon for cell '%s': RSI on %s:%d (UDP), records in %s, queue %s",
                     self.cell.name, cfg.listen_host, cfg.listen_port, records, self.queue_path)
            self._tasks = [asyncio.create_task(self.executor.run(), name="executor"),
                           asyncio.create_task(self.planning_task(), name="planning"),
                           asyncio.create_task(self.status_task(), name="status")]
            if self.realtime:
                try:  # this thread only: the loop with the reply path
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.realtime))
                    log.info("reply path at SCHED_FIFO priority %d", self.realtime)
                except (PermissionError, OSError) as e:
                    log.warning("could not get real-time priority %d: %s", self.realtime, e)
            gc.collect()
            gc.freeze()  # everything allocated so far is permanent: collections stay short
            await stop.wait()
            log.info("stopping")
            await self._shutdown()
            self.session = None
        self.queue.close()
        return 0

    async def _shutdown(self) -> None:
        ex = self.executor
        log.info("stopping the robot: %s", ex.end_rsi())
        t_end = time.monotonic() + 15.0
        while not ex.rsi_ended() and time.monotonic() < t_end:
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.2)  # let the record be written
        for t in self._tasks:
            t.cancel()
        shutdown_record_pool()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        pending = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        if pending:
            await asyncio.wait(pending, timeout=3.0)
        self.endpoint.close()


def normal_priority() -> None:
    """Run the calling thread (or process) under the normal scheduler: helpers of a real-time
    daemon must not preempt its reply path, nor the robot's own real-time tasks."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass


def _view(j: Q.Job) -> JobView:
    return JobView(id=j.id, source=j.source, layer=j.layer, course=j.course, reversed=j.reversed, state=j.state,
                   reason=j.reason, created=j.created, updated=j.updated, interrupted_at_s=j.interrupted_at_s,
                   record_dir=j.record_dir)


def _counts_text(c: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in c.items() if v) or "empty"


def main(cell: CellConfig, records: str | None = None, queue_db: str | None = None,
         realtime: int | None = None) -> int:
    return asyncio.run(Daemon(cell, records, queue_db, realtime).main())
