"""The cell daemon process (``layla daemon``): one asyncio loop owning RSI, the queue and execution.

Tasks on the loop:
  * the RSI endpoint (:mod:`layla_daemon.loop`) — answers every robot packet at once;
  * the executor (:mod:`layla_daemon.executor`) — keeps the command stream fed;
  * the planning task — sends queued courses to the planner process (``layla/<cell>/plan``),
    a few ahead of execution, validates and stores what comes back;
  * the status task — publishes :class:`~layla_planner.messages.Status` at 10 Hz (and, under
    systemd, a one-line ``STATUS=`` when it changes: :func:`status_line`);
  * the watchdog task — under systemd with ``WatchdogSec=``, ``WATCHDOG=1`` at half the interval
    while the loop runs and its tasks live (:mod:`layla_planner.notify`; ``READY=1`` once
    serving, ``STOPPING=1`` on shutdown).
Operator commands arrive as Zenoh queries on ``layla/<cell>/cmd/<verb>`` (enqueue, queue,
pause, resume, abort, cancel, reset, status). The Zenoh thread only checks a payload's size; a
command thread decodes and checks it (:mod:`layla_daemon.commands`: struct, version, operator
token — :mod:`layla_daemon.auth`) and runs the verb: queue work in that thread, executor work on
the loop. The daemon never opens a file a client names: ``enqueue`` carries the course data.
SQLite runs in worker threads, never on the loop.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import gc
import logging
import os
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from functools import partial
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from layla_planner import bus
from layla_planner.notify import Notifier
from layla_planner.cell import CellConfig
from layla_planner.messages import (
    VERSION,
    CancelRequest,
    CommandReply,
    CurrentCourse,
    Event,
    JobView,
    LayerLeft,
    MoldData,
    PlanReply,
    PlanRequest,
    ResetRequest,
    RsiHealth,
    Status,
)
from layla_planner.trajectory import decode

from . import cmdworker
from . import layer_time as LT
from . import commands as C
from . import queue as Q
from .auth import PROTECTED_VERBS, IdentityChecker, IdentityError, ensure_token, token_path
from .executor import POOL_WORKERS, Executor, normal_priority, record_pool, shutdown_record_pool, worker_pool
from .executor import warm_up as executor_warm_up
from .loop import RsiEndpoint
from .records import record_paths, run_directory, where_the_record_ends
from .stream import PHASE_NAMES
from .plancheck import check_course_match
from .prepare import check_plan

log = logging.getLogger("layla.daemon")

#: How long a plan request waits for a planner to serve the cell, s.
PLAN_TIMEOUT = 5.0
#: And for its answer (one course; the planner may be cold or its host loaded), s. A planner
#: that does not answer in time is treated as unreachable: the job waits and is asked again.
PLAN_ANSWER_TIMEOUT = 30.0
#: Longest wait between two tries while the planner is unreachable, s.
PLAN_BACKOFF_MAX = 8.0
STATUS_PERIOD = 0.1
#: The last events every status carries (:attr:`Status.events`).
STATUS_EVENTS = 8
#: GIL switch interval while the daemon runs, s (Python's default is 5 ms).
SWITCH_INTERVAL = 0.0002
#: Threads that decode, check and answer commands (the loop never decodes a payload).
CMD_WORKERS = 4
#: How long a command may wait for the loop, s.
CMD_TIMEOUT = 20.0
#: Courses per queue transaction of an enqueue.
ENQUEUE_CHUNK = 16
#: Jobs a ``queue`` reply lists at most: the next unfinished ones and the last finished ones.
QUEUE_REPLY_PENDING, QUEUE_REPLY_FINAL = 1000, 200
#: The verbs served, in order.
VERBS = ("enqueue", "queue", "pause", "resume", "abort", "cancel", "reset", "status")


class Daemon:
    def __init__(
        self,
        cell: CellConfig,
        records_root: str | Path | None = None,
        queue_db: str | Path | None = None,
        realtime: int | None = None,
    ):
        self.cell = cell
        self.realtime = realtime
        self.keys = bus.Keys(cell.name)
        self.records_root = Path(records_root or cell.records_dir)
        self.queue_path = Path(queue_db or cell.queue_db)
        self.queue: Q.CourseQueue | None = None
        self.session: Any = None  # the zenoh session, once opened
        self.loop: asyncio.AbstractEventLoop | None = None
        self.endpoint: RsiEndpoint | None = None
        self.executor: Executor | None = None
        self.planner_status = "not contacted yet"
        self.planners: bus.AliveSet | None = None  # the planner processes alive (planning task)
        self.planner_list: list[str] = []
        self._tasks: list[asyncio.Task] = []
        self._status_pub: Any = None
        self._event_pub: Any = None
        self._counts: dict[str, int] = {}
        self._jobs: list[JobView] = []
        self._events: collections.deque[Event] = collections.deque(maxlen=STATUS_EVENTS)
        # time left in the layer (layer_time): the pending part, from the status task
        self._layer_rest: tuple[str, int, float, int, dict[int, tuple[float, int]]] | None = None
        self._plan_figures: dict[int, tuple[float, float, float]] = {}  # job id → planned figures
        self._waypoint_length: dict[int, float] = {}  # job id → length of its waypoints, m
        self._transfers: collections.deque[float] = collections.deque(maxlen=32)  # prepared, s
        self._transfer_ids: set[int] = set()
        self.token_path = token_path(cell, self.queue_path)
        self.token: str | None = None
        self.identities: IdentityChecker | None = None
        self.insecure = False  # --insecure: plain TCP off loopback allowed
        self._cmd_pool: ThreadPoolExecutor | None = None
        self._cmd_proc: ProcessPoolExecutor | None = None
        self._enqueue_lock = threading.Lock()
        self.notifier = Notifier()
        self._watchdog: asyncio.Task | None = None
        self._stopping = False  # SIGTERM came: the tasks end on purpose

    # --- helpers ------------------------------------------------------------------------------------
    async def db(self, name: str, *args, **kw):
        return await asyncio.to_thread(getattr(self.queue, name), *args, **kw)

    def emit(self, kind: str, job_id: int | None, message: str) -> None:
        log.info("%s%s: %s", kind, f" job {job_id}" if job_id is not None else "", message)
        ev = Event(time=time.time(), kind=kind, job_id=job_id, message=message)
        self._events.append(ev)
        if self._event_pub is not None:
            try:
                self._event_pub.put(bus.pack(ev))
            except Exception as e:
                log.debug("event not published: %s", e)

    # --- commands (Zenoh thread → command thread → loop) -----------------------------------------------
    def _serve(self, verb: str, run) -> None:
        """Serve ``verb``: the Zenoh thread only checks the size (an oversize payload is refused
        without being copied) and hands the bytes to a command thread, which decodes and checks
        them (:func:`~layla_daemon.commands.decode_command`), runs ``run(msg)`` and answers."""
        limit = C.size_limit(verb, self.cell.commands)

        def too_big(size: int) -> bytes:
            why = (
                f"{verb}: message of {size} bytes refused undecoded (at most {limit} bytes; "
                "[commands] max_enqueue_bytes / max_command_bytes in the cell file)"
            )
            log.warning("refused %s from an unknown peer: %s", verb, why)
            return bus.pack(CommandReply(ok=False, message=why))

        def handler(payload: bytes, peer: str, attachment: bytes | None):
            return self._cmd_pool.submit(self._run_command, verb, payload, peer, attachment, run, time.perf_counter())

        bus.serve(
            self.session,
            self.keys.cmd(verb),
            handler,
            max_size=limit,
            too_big=too_big,
            with_peer=True,
            with_attachment=True,
        )

    def _who_signed(self, verb: str, payload: bytes, attachment: bytes | None) -> str | None:
        """(command thread) The operator who signed a command that needs one (None: not signed,
        the operator token decides); raises :class:`~layla_daemon.commands.Refused`."""
        if verb not in PROTECTED_VERBS or attachment is None:
            return None
        try:
            return self.identities.verify(self.keys.cmd(verb), payload, attachment)
        except IdentityError as e:
            raise C.Refused(f"{verb} refused: {e}") from None

    def _run_command(
        self, verb: str, payload: bytes, peer: str, attachment: bytes | None, run, t_query: float = 0.0
    ) -> bytes:
        """One command, in a command thread: who signed it, decode, check, run, pack the reply.
        ``t_query``: when the Zenoh thread handed it over (perf_counter, s); an operator command's
        log line says how long it waited for a thread, was checked, and ran."""
        t_start = time.perf_counter()
        try:
            operator = self._who_signed(verb, payload, attachment)
        except C.Refused as e:
            log.warning("refused %s from %s (%s): %s", verb, _claimed_client(payload), peer, e)
            return bus.pack(CommandReply(ok=False, message=str(e)))
        if operator is not None:
            peer = f"operator {operator!r}, {peer}"
        if verb == "enqueue":
            return bus.pack(self._enqueue(payload, peer, operator is None))
        try:
            msg = C.decode_command(verb, payload, self.token if operator is None else None)
        except C.Refused as e:
            claimed = _claimed_client(payload)
            log.warning("refused %s from %s (%s): %s", verb, claimed, peer, e)
            if verb == "status":
                raise bus.BusError(str(e)) from None
            return bus.pack(CommandReply(ok=False, message=str(e)))
        t_checked = time.perf_counter()
        reply = run(msg)
        if asyncio.iscoroutine(reply):
            reply = asyncio.run_coroutine_threadsafe(reply, self.loop).result(timeout=CMD_TIMEOUT)
        if verb in PROTECTED_VERBS:
            t_done = time.perf_counter()
            log.info(
                "%s from %s (%s): %s — answered in %.1f ms (waited %.1f, checked %.1f, ran %.1f)",
                verb,
                C.escape(msg.client or "a client that did not say", 80),
                peer,
                C.escape(getattr(reply, "message", "") or "", 200),
                1e3 * (t_done - (t_query or t_start)),
                1e3 * (t_start - (t_query or t_start)),
                1e3 * (t_checked - t_start),
                1e3 * (t_done - t_checked),
            )
        return bus.pack(reply)

    def _enqueue(self, payload: bytes, peer: str, need_token: bool = True) -> CommandReply:
        """(command thread) Decode, check and store an enqueue in the command worker process
        (:mod:`layla_daemon.cmdworker`: no GIL shared with the reply path), in short
        transactions (:meth:`CourseQueue.enqueue_chunked`)."""
        with self._enqueue_lock:
            ok, why, ids, client = self._cmd_proc.submit(
                cmdworker.enqueue, str(self.queue_path), payload, self.token if need_token else None, ENQUEUE_CHUNK
            ).result(timeout=300.0)
        who = C.escape(client, 80) if client else _claimed_client(payload)
        if not ok:
            log.warning("refused enqueue from %s (%s): %s", who, peer, why)
            return CommandReply(ok=False, message=why)
        log.info("enqueue from %s (%s)", who, peer)
        self.loop.call_soon_threadsafe(self.emit, "enqueued", None, f"{len(ids)} course(s): jobs {C.id_ranges(ids)}")
        note = ""
        if not self.endpoint.connected:
            note = " (the robot is not connected: they wait until its RSI program runs)"
        elif self.executor.paused or self.executor.fault:
            note = " (the robot holds: 'layla resume' to lay them)"
        return CommandReply(message=f"enqueued {len(ids)} course(s){note}", ids=ids)

    def cmd_queue(self, req) -> CommandReply:
        """(command thread) The queue: every unfinished job (up to a limit) and the last finished."""
        counts = self.queue.counts()
        if req.ids:
            jobs = self.queue.jobs(req.ids)
            return CommandReply(jobs=[_view(j) for j in jobs], message=_counts_text(counts))
        jobs = self.queue.window(QUEUE_REPLY_PENDING, QUEUE_REPLY_FINAL)
        text = _counts_text(counts)
        total = sum(counts.values())
        if len(jobs) < total:
            text += (
                f" (showing {len(jobs)} of {total} jobs: the next {QUEUE_REPLY_PENDING} and the last "
                f"{QUEUE_REPLY_FINAL} finished)"
            )
        return CommandReply(jobs=[_view(j) for j in jobs], message=text)

    async def cmd_pause(self, req) -> CommandReply:
        return CommandReply(message=self.executor.pause())

    async def cmd_resume(self, req) -> CommandReply:
        ok, message = self.executor.resume()
        return CommandReply(ok=ok, message=message)

    async def cmd_abort(self, req) -> CommandReply:
        return CommandReply(message=await self.executor.abort_now())

    async def cmd_reset(self, req: ResetRequest) -> CommandReply:
        reset = getattr(self.executor, "reset", None)
        if reset is None:
            return CommandReply(ok=False, message="reset is not supported yet by this daemon")
        ok, message = reset(req.fault)
        return CommandReply(ok=ok, message=message)

    async def cmd_cancel(self, req: CancelRequest) -> CommandReply:
        """Cancel pending jobs; withdraw prepared ones from the stream; refuse a course being laid."""
        ex = self.executor
        playing = {r.job.id for r in ex.running if r.started is not None}
        prepared = {r.job.id for r in ex.running if r.started is None}
        if req.all:
            wanted = set(await self._in_cmd_proc(cmdworker.ids_in, Q.PENDING_STATES)) | prepared
        else:
            wanted = set(req.ids)
        refused: dict[int, str] = {}
        ex.cancelling |= wanted - playing  # from now on not prepared, nor streamed if being prepared
        for i in sorted(wanted & playing):
            refused[i] = f"job {i} is being laid: use `layla abort`"
        to_withdraw = wanted & prepared - playing
        withdrawn: set[int] = set()
        if to_withdraw:
            withdraw = getattr(ex, "withdraw", None)
            if withdraw is None:
                for i in sorted(to_withdraw):
                    refused[i] = (
                        f"job {i} is already prepared in the stream and this daemon cannot "
                        "withdraw it yet: use `layla abort`"
                    )
            else:
                done, busy = withdraw(to_withdraw)
                withdrawn = set(done)
                for i in busy:
                    refused[i] = f"job {i} is being laid (its transfer or course is playing): use `layla abort`"
        db_ids = sorted(wanted - set(refused))
        try:
            result = await self._in_cmd_proc(cmdworker.cancel_some, db_ids, "cancelled by the operator")
        except BaseException:
            ex.cancelling -= wanted
            raise
        cancelled = set(result.cancelled)
        ex.cancelling -= wanted - cancelled  # those the queue did not cancel go on as before
        for i, why in result.refused.items():
            refused.setdefault(i, why)
        # a withdrawn course the executor prepared again before the queue said cancelled
        again = {r.job.id for r in ex.running if r.started is None} & withdrawn
        if again and hasattr(ex, "withdraw"):
            ex.withdraw(again)
        parts = []
        if cancelled:
            parts.append(
                f"cancelled {len(cancelled)} job(s): {C.id_ranges(cancelled)}"
                + (f" ({len(withdrawn & cancelled)} withdrawn from the stream)" if withdrawn & cancelled else "")
            )
        else:
            parts.append("nothing cancelled" + ("" if wanted else ": no job is waiting"))
        for why in list(refused.values())[:10]:
            parts.append(why)
        if len(refused) > 10:
            parts.append(f"… and {len(refused) - 10} more not cancelled")
        if cancelled:
            self.emit("cancelled", None, f"jobs {C.id_ranges(cancelled)}")
        return CommandReply(ok=not refused, message="; ".join(parts), ids=sorted(cancelled))

    async def _in_cmd_proc(self, fn, *args):
        """``fn(queue_path, *args)`` in the command worker process."""
        return await self.loop.run_in_executor(self._cmd_proc, partial(fn, str(self.queue_path), *args))

    async def cmd_status(self, req) -> Status:
        return self.status()

    # --- planning ---------------------------------------------------------------------------------
    async def _fail(self, job: Q.Job, why: str, kind: str = "plan-failed") -> None:
        """A job the planner cannot or must not plan: failed with ``why``; the queue goes on or
        pauses as ``[commands] after_failed_job`` says."""
        await self.db("set_state", job.id, Q.FAILED, why)
        self.emit(kind, job.id, f"L{job.layer} C{job.course}: {why}")
        if self.cell.commands.after_failed_job == "pause" and not self.executor.paused:
            self.executor.pause()
            self.emit(
                "paused",
                job.id,
                f'paused after job {job.id} failed (after_failed_job = "pause"): `layla resume` to go on',
            )

    async def planning_task(self) -> None:
        """Keep ``[commands] lookahead`` courses planned ahead of the robot, spread over the
        planner processes that serve the cell.

        The planners are those whose liveliness token is alive (:class:`~layla_planner.bus.AliveSet`);
        each gets one request at a time on its own key (``layla/<cell>/plan/<name>``), so up to
        as many courses are planned at once as planners answer, within the look-ahead. With no
        token seen (a planner that does not announce itself), one request at a time goes to
        ``layla/<cell>/plan``. A job is sent to one planner only (it is ``planning`` until the
        answer is stored); a planner that dies or does not answer gives its job back to the
        queue (``queued``), the next free planner plans it, and that planner waits (backing off)
        before it is asked again. The planner idle longest gets the next course. Each answer is
        stored when it comes; the executor lays the courses in queue order
        (:meth:`~layla_daemon.queue.CourseQueue.next_ready`), so a later course planned first
        waits for those before it."""
        self.planners = bus.AliveSet(self.session, self.keys.planners)
        lookahead = self.cell.commands.lookahead
        busy: dict[str | None, int] = {}  # planner (None: whichever zenoh picks) → job it plans
        retry_at: dict[str | None, float] = {}  # a planner that did not answer is asked again then
        backoff: dict[str | None, float] = {}
        last_sent: dict[str | None, float] = {}  # the planner idle longest gets the next course
        tasks: set[asyncio.Task] = set()
        seen: list[str] = []
        wake = asyncio.Event()

        def finished(target: str | None, task: asyncio.Task) -> None:
            tasks.discard(task)
            busy.pop(target, None)
            if task.cancelled():
                return
            why = task.exception() or task.result()
            if why is None:  # answered
                was_waiting = backoff.pop(target, 0.0) + (backoff.pop(None, 0.0) if target else 0.0)
                if was_waiting:
                    self.emit(
                        "planner-back", None, f"planner {target} answers" if target else "the planner answers again"
                    )
                retry_at.pop(target, None)
                if target is None:
                    self.planner_status = "ok"
            else:
                if not backoff.get(target):
                    self.emit("planner-unreachable", None, str(why))
                b = backoff[target] = min(max(2 * backoff.get(target, 0.0), 1.0), PLAN_BACKOFF_MAX)
                retry_at[target] = time.monotonic() + b
            wake.set()

        try:
            while True:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(wake.wait(), 0.1)
                wake.clear()
                live = self.planners.names()
                if live != seen:
                    self._planners_changed(seen, live, busy)
                    seen = live
                    for gone in set(last_sent) - set(live) - {None}:  # forget those that left
                        backoff.pop(gone, None)
                        retry_at.pop(gone, None)
                        last_sent.pop(gone, None)
                targets: list[str | None] = list(live) if live else [None]
                now = time.monotonic()
                free = sorted(
                    (t for t in targets if t not in busy and retry_at.get(t, 0.0) <= now),
                    key=lambda t: last_sent.get(t, 0.0),
                )
                self._note_planners(live, busy, retry_at)
                if not free:
                    continue
                counts = await self.db("counts")
                room = lookahead - counts.get(Q.READY, 0) - counts.get(Q.PLANNING, 0)
                for target in free[: max(room, 0)]:
                    job = await self.db("next_to_plan")
                    if job is None:
                        break
                    await self.db(
                        "set_state",
                        job.id,
                        Q.PLANNING,
                        f"sent to planner {target}" if target else "sent to the planner",
                    )
                    busy[target] = job.id
                    last_sent[target] = time.monotonic()
                    task = asyncio.create_task(self._plan_job(job, target), name=f"plan job {job.id}")
                    tasks.add(task)
                    task.add_done_callback(partial(finished, target))
        finally:
            for t in list(tasks):
                t.cancel()
            self.planners.close()

    def _planners_changed(self, before: list[str], now: list[str], busy: dict[str | None, int]) -> None:
        """Events for planners that came and went (one planning a job: it is planned again)."""
        for name in sorted(set(now) - set(before)):
            self.emit("planner-joined", None, f"planner {name} serves the cell ({len(now)} in all)")
        for name in sorted(set(before) - set(now)):
            job = busy.get(name)
            self.emit(
                "planner-left",
                job,
                f"planner {name} is gone ({len(now)} left)"
                + (f" while planning job {job}: another planner plans it" if job is not None else ""),
            )

    def _note_planners(self, live: list[str], busy: dict[str | None, int], retry_at: dict[str | None, float]) -> None:
        """``planner_status`` (what the status says of the planners): ``ok: 2 planners: a-1
        (job 7), b-2`` — who serves the cell and who plans what; ``unreachable: …`` when none
        answers. Without any planner's token, what the last request to ``layla/<cell>/plan`` found
        (``ok``, ``unreachable: …``)."""
        self.planner_list = list(live)
        if not live:
            if self.planner_status.startswith("ok:"):  # the last announced planner left
                self.planner_status = "no planner serves the cell"
            return
        waiting = [n for n in live if n in retry_at]
        parts = [f"{n} (job {busy[n]})" if n in busy else (f"{n} (not answering)" if n in waiting else n) for n in live]
        head = "ok" if len(waiting) < len(live) else "unreachable: no planner answers"
        self.planner_status = f"{head}: {len(live)} planner{'s' if len(live) > 1 else ''}: " + ", ".join(parts)

    async def _plan_job(self, job: Q.Job, target: str | None) -> str | None:
        """Plan one job on ``target`` (a planner's name; None: whichever serves ``layla/<cell>/plan``),
        check and store the answer. None when the planner answered (with a plan or its error);
        why not when it did not (the job is back in the queue, for another planner)."""
        try:
            return await self._plan_on(job, target)
        except Q.QueueError as e:  # cancelled (or changed) while it was planned: the answer is dropped
            log.info("job %d: plan not stored (%s)", job.id, e)
            return None
        except asyncio.CancelledError:
            raise
        except Exception:  # one job's planning must not stop the others
            log.exception("job %d: planning failed unexpectedly", job.id)
            with contextlib.suppress(Exception):
                await self.db("set_state", job.id, Q.QUEUED, "planning failed in the daemon: planning again")
            return "planning failed in the daemon (see its log)"

    async def _plan_on(self, job: Q.Job, target: str | None) -> str | None:
        t0 = time.monotonic()
        key = self.keys.plan if target is None else self.keys.plan_at(target)
        who = f"planner {target}" if target else "the planner"
        data = await self.db("load_course", job.id)
        if data is None:
            await self._fail(job, "enqueued without its course data (by an older LayLa): enqueue it again")
            return None
        points, normals, lines, _box = data
        far = C.far_waypoint(points, lines)
        if far:
            await self._fail(job, f"{C.escape(job.source, 200)}: {far}")
            return None
        mold_blob, repair = await self.db("load_plan_options", job.id)
        try:
            mold = None if mold_blob is None else msgspec.msgpack.decode(mold_blob, type=MoldData)
        except msgspec.DecodeError as e:
            await self._fail(job, f"the job's stored mold cannot be read: {C.escape(str(e), 200)}")
            return None
        req = PlanRequest(
            job_id=job.id,
            source=job.source,
            layer=job.layer,
            course=job.course,
            reversed=job.reversed,
            points=points,
            normals=normals,
            lines=lines,
            mold=mold,
            repair=repair,
        )
        try:
            raw = await asyncio.to_thread(
                bus.request, self.session, key, bus.pack(req), PLAN_TIMEOUT, PLAN_ANSWER_TIMEOUT
            )
        except bus.BusReplyError as e:  # the planner answered: with an error
            await self._fail(job, f"planner error: {C.escape(str(e), 300)}")
            return None
        except bus.BusError as e:  # nobody answered (gone, unreachable, too slow): another planner plans it
            if target is None:
                self.planner_status = f"unreachable: {e}"
            await self.db("set_state", job.id, Q.QUEUED, f"waiting for the planner ({who}: {e})")
            return f"{who}: {e} (job {job.id} waits for a planner)"
        latency = time.monotonic() - t0
        try:
            reply = await asyncio.to_thread(bus.unpack, raw, PlanReply)
        except bus.BusDecodeError as e:
            await self._fail(job, f"the planner's reply is not a PlanReply: {C.escape(str(e), 200)}", "rejected")
            return None
        by = C.escape(reply.planner, 80) or target or "the planner"
        if reply.version != VERSION:
            await self._fail(job, f"the planner speaks message version {reply.version}, not {VERSION}", "rejected")
            return None
        if not reply.ok:
            await self._fail(job, C.escape(reply.error, 500) or "the planner failed without a reason")
            return None
        problems = await self.loop.run_in_executor(
            record_pool(), partial(check_plan, self.executor.spec, self.cell.rsi.cycle_ms / 1000, reply.trajectory)
        )
        if problems:
            await self._fail(job, f"{by} sent an invalid trajectory: " + "; ".join(problems[:3]), "rejected")
            return None
        # a valid trajectory, but of this course? the reply names it, the geometry proves it
        if reply.job_id != job.id or reply.digest != req.digest():
            problems = [
                f"trajectory of another course (the reply is for job {reply.job_id}, waypoint digest "
                f"{C.escape(reply.digest, 40) or 'missing'}; asked for job {job.id}, digest {req.digest()})"
            ]
        else:
            problems = await self.loop.run_in_executor(
                record_pool(),
                partial(
                    check_course_match,
                    self.cell,
                    reply.trajectory,
                    job.layer,
                    job.course,
                    job.reversed,
                    points,
                    lines,
                    repair,
                    mold is not None and mold.source != "flat" and normals is None,
                ),
            )
        if problems:
            await self._fail(job, "planner sent a " + "; ".join(problems[:2]), "rejected")
            return None
        traj = await asyncio.to_thread(decode, reply.trajectory)
        await self.db(
            "set_state",
            job.id,
            Q.READY,
            f"planned by {by} in {latency:.2f} s: {traj.info.length * 1e3:.0f} mm at {traj.info.laydown_speed:.4f} m/s"
            + (f" ({traj.info.speed_limited_by})" if traj.info.speed_limited_by else "")
            + (f", normals {traj.info.normals_source}" if traj.info.normals_source else "")
            + (f", {len(traj.info.repairs)} export defect(s) repaired" if traj.info.repairs else ""),
            trajectory=reply.trajectory,
        )
        self.executor.wake.set()
        return None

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
                playing = next((g for g in (r.segment, r.stop_segment) if g is not None and g.id == rec.seg[i]), None)
                cur = CurrentCourse(
                    job_id=r.job.id,
                    layer=r.job.layer,
                    course=r.job.course,
                    source=r.job.source,
                    phase=PHASE_NAMES[ph],
                    s=float(rec.s[i]),
                    length=r.traj.info.length,
                    planned_speed=r.traj.info.laydown_speed,
                    measured_speed=ex.measured_speed,
                    laser=float(rec.laser[i]),
                    time_left=None if playing is None else (len(playing.q) - 1 - int(rec.idx[i])) * r.traj.dt,
                )
                break
        layer_left = self._layer_left()
        q_cmd = rec.cmd[rec.n - 1].tolist() if rec.n else []
        q_act = np.radians(rec.act[rec.n - 1]).tolist() if rec.n else []
        return Status(
            time=time.time(),
            cell=self.cell.name,
            state=ex.state,
            paused=ex.paused,
            message=ex.message,
            fault=ex.fault,
            fault_kind=getattr(ex, "fault_kind", ""),
            holding_reason=getattr(ex, "holding_reason", ""),
            q_cmd=q_cmd,
            q_act=q_act,
            lower=ex.robot.lower.tolist(),
            upper=ex.robot.upper.tolist(),
            current=cur,
            layer_left=layer_left,
            rsi=RsiHealth(
                connected=ep.connected,
                packets=ep.packets,
                robot_late=getattr(ep, "robot_late", 0),
                latency_p50_us=p50,
                latency_p99_us=p99,
                latency_max_us=pmax,
                late_replies=ep.late,
                ipoc_gaps=ep.ipoc_gaps,
                delay=ep.last_delay,
                max_delay=ep.max_delay,
            ),
            queue=dict(self._counts),
            planner=self.planner_status,
            planners=list(self.planner_list),
            inputs=None if ep.inputs is None else dict(ep.inputs),
            jobs=list(self._jobs),
            events=list(self._events),
        )

    def _layer_left(self) -> LayerLeft | None:
        """Courses and time left in the layer: the stream's segments of the layer's courses
        (exact: samples left), plus the pending part the status task last computed."""
        ex, rec = self.executor, self.endpoint.recorder
        rest = self._layer_rest
        running = list(ex.running)
        if running:
            key = (running[0].job.source, running[0].job.layer)
        elif rest is not None:
            key = (rest[0], rest[1])
        else:
            return None
        playing = (int(rec.seg[rec.n - 1]), int(rec.idx[rec.n - 1])) if rec.n else (-1, 0)
        segs: list[tuple[int, int | None]] = []
        ids = set()
        for r in running:
            if (r.job.source, r.job.layer) != key:
                continue
            ids.add(r.job.id)
            parts = [r.stop_segment] if r.stop_segment is not None else [r.transfer, r.segment]
            parts = [g for g in parts if g is not None]
            at = next((k for k, g in enumerate(parts) if g.id == playing[0]), None)
            if at is None and r.started is not None and r.stop_segment is None:
                continue  # its course has played (the record not closed yet)
            for k, g in enumerate(parts):
                if at is None or k > at:
                    segs.append((len(g.q), None))
                elif k == at:
                    segs.append((len(g.q), playing[1]))
        t = LT.stream_time(segs, ex.dt)
        courses, estimated = len(ids), 0
        if rest is not None and (rest[0], rest[1]) == key:
            t += rest[2] - sum(rest[4][i][0] for i in ids if i in rest[4])
            estimated = rest[3] - sum(rest[4][i][1] for i in ids if i in rest[4])
            courses += len(rest[4]) - sum(1 for i in ids if i in rest[4])
        return LayerLeft(source=key[0], layer=key[1], courses=courses, time_left=t, estimated=estimated)

    async def _layer_ahead(self) -> None:
        """The pending part of :meth:`_layer_left` (off the reply path, every half second): the
        jobs of the layer after the stream's, their planned durations or estimates."""
        ex = self.executor
        running = list(ex.running)
        for r in running:
            if r.transfer is not None and r.transfer.id not in self._transfer_ids:
                self._transfer_ids.add(r.transfer.id)
                self._transfers.append((len(r.transfer.q) - 1) * ex.dt)
                info = r.traj.info
                self._plan_figures.setdefault(r.job.id, (info.duration, info.length, info.laydown_speed))
        key = (running[0].job.source, running[0].job.layer) if running else (None, None)
        run = await self.db("layer_run", *key)
        if not run:
            self._layer_rest = None if key[0] is None else (key[0], key[1], 0.0, 0, {})
            return
        in_stream = {r.job.id for r in running}
        pending = [j for j in run if j.id not in in_stream]
        for j in pending:
            if j.has_trajectory and j.id not in self._plan_figures:
                blob = await self.db("load_trajectory", j.id)
                if blob is not None:
                    try:
                        self._plan_figures[j.id] = await asyncio.to_thread(LT.plan_figures, blob)
                    except (msgspec.DecodeError, msgspec.ValidationError):
                        pass
            if j.id not in self._plan_figures and j.id not in self._waypoint_length:
                data = await self.db("load_course", j.id)
                self._waypoint_length[j.id] = LT.polyline_length(data[0]) if data is not None else 0.0
        keep = {j.id for j in run} | in_stream
        for cache in (self._plan_figures, self._waypoint_length):
            for i in [i for i in cache if i not in keep]:
                del cache[i]
        self._transfer_ids &= {r.transfer.id for r in running if r.transfer is not None}
        ends = LT.typical_ends(self._plan_figures.values())
        transfer = LT.typical_transfer(self._transfers)
        per: dict[int, tuple[float, int]] = {}
        for j in pending:
            fig = self._plan_figures.get(j.id) if j.has_trajectory else None
            course = LT.PendingCourse(None if fig is None else fig[0], self._waypoint_length.get(j.id))
            per[j.id] = LT.pending_time([course], self.cell.process.laydown_speed, ends, transfer)
        total = sum(v[0] for v in per.values())
        self._layer_rest = (run[0].source, run[0].layer, total, sum(v[1] for v in per.values()), per)

    async def status_task(self) -> None:
        n = 0
        while True:
            await asyncio.sleep(STATUS_PERIOD)
            if n % 5 == 0:
                self._jobs = [_view(j) for j in await self.db("window", 12, 6)]
                self._counts = await self.db("counts")
                try:
                    await self._layer_ahead()
                except Q.QueueError as e:  # a job cancelled or gone meanwhile: next time
                    log.debug("layer time not computed: %s", e)
            n += 1
            await self.executor.after_reply()  # the status is built and sent with the cycle to itself
            st = self.status()
            if st.current is not None and n % 5 == 0:
                await self.db("note_progress", st.current.job_id, st.current.s)
            try:
                self._status_pub.put(bus.pack(st))
            except Exception as e:
                log.debug("status not published: %s", e)
            self.notifier.status(status_line(st))
            # keep the tick recorder small while idle
            rec = self.endpoint.recorder
            if (
                self.executor.stream is not None
                and self.executor.stream.idle()
                and not self.executor.running
                and rec.n > 50_000
            ):
                self.executor.on_recorder_trim(rec.trim(rec.n - 1000))

    async def watchdog_task(self) -> None:
        """``WATCHDOG=1`` every half watchdog interval while this loop runs and its tasks are
        alive: a blocked loop (no RSI replies either) or a task that died stops the pings, and
        systemd restarts the daemon (the robot then stops on its RSI timeout)."""
        period = self.notifier.ping_period
        if period is None:
            return
        while True:
            dead = [t for t in self._tasks if t.done()] if not self._stopping else []
            if dead:
                t = dead[0]
                why = "ended" if t.cancelled() or t.exception() is None else f"failed: {t.exception()!r}"
                log.error("the %s task %s: no more watchdog pings (systemd restarts the daemon)", t.get_name(), why)
                self.notifier.status(f"broken: the {t.get_name()} task {why}")
                return
            self.notifier.ping()
            await asyncio.sleep(period)

    # --- life cycle -----------------------------------------------------------------------------
    async def main(self) -> int:
        # worker threads (ruckig, formatting, SQLite) must hand the GIL back quickly so the
        # reply path answers within a fraction of the 4 ms cycle
        sys.setswitchinterval(SWITCH_INTERVAL)
        if not self.insecure:  # before anything starts: a daemon open to the network in the clear refuses
            bus.refuse_insecure(self.cell.zenoh, "daemon", self.cell.name)
        self.loop = asyncio.get_running_loop()
        # worker threads never run at the reply path's real-time priority (they inherit it)
        self.loop.set_default_executor(
            ThreadPoolExecutor(max_workers=4, thread_name_prefix="layla-worker", initializer=normal_priority)
        )
        if self.notifier.ping_period is not None:  # from the start: systemd's watchdog runs during start-up too
            self._watchdog = asyncio.create_task(self.watchdog_task(), name="watchdog")
            log.info("systemd watchdog: %.1f s, pinged every %.2f s", self.notifier.watchdog, self.notifier.ping_period)
        # start the worker processes first: before the robot's packets arrive (their fork server
        # imports the daemon's modules: a CPU for a second), and before this thread turns real-time.
        # From a worker thread: the first start waits for those imports, the loop meanwhile pings
        # systemd's watchdog
        self.notifier.status("starting: worker processes")
        pool = record_pool()
        self._cmd_proc = worker_pool(1)
        await asyncio.to_thread(_start_workers, pool, self._cmd_proc)
        self.notifier.status(f"starting: queue {self.queue_path}")
        self.queue = Q.CourseQueue(self.queue_path)
        for job in self.queue.list(Q.EXECUTING):  # where the robot was: from the record it left
            if job.record_dir:
                s_end = where_the_record_ends(record_paths(Path(job.record_dir), job.layer, job.course, job.id)[0])
                if s_end is not None:
                    self.queue.note_progress(job.id, s_end)
        if self.queue.migrated_from is not None:
            log.info(
                "queue %s migrated from schema %d to %d", self.queue_path, self.queue.migrated_from, Q.SCHEMA_VERSION
            )
        self.token = ensure_token(self.token_path)
        self.identities = IdentityChecker(self.cell.zenoh.tls_ca, self.cell.commands.operators)
        if self.cell.commands.operators:
            log.info(
                "operators (signed commands, certificates of %s): %s",
                self.cell.zenoh.tls_ca or "no authority: none accepted",
                ", ".join(self.cell.commands.operators),
            )
        self._cmd_pool = ThreadPoolExecutor(
            max_workers=CMD_WORKERS, thread_name_prefix="layla-cmd", initializer=normal_priority
        )
        changed = self.queue.recover_after_restart()
        records = run_directory(self.records_root)
        cfg = self.cell.rsi
        log.info("abort path warmed up in %.1f ms", 1e3 * executor_warm_up(self.cell))
        self.endpoint = await RsiEndpoint.open(
            cfg.listen_host,
            cfg.listen_port,
            cycle_ms=cfg.cycle_ms,
            timeout_packets=cfg.timeout_packets,
            robot_host=cfg.robot_host or None,
            robot_port=cfg.robot_port,
            rejoin_after_held=cfg.rejoin_after_held,
            on_impostor=lambda addr, why: self.emit(
                "impostor", None, f"ignored RSI packets from {addr[0]}:{addr[1]} ({why})"
            ),
        )
        self.executor = Executor(self.cell, self.endpoint, self.db, self.emit, records)
        self.executor.to_locate = [j.id for j in changed if j.state == Q.INTERRUPTED and j.has_trajectory]
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self.loop.add_signal_handler(sig, stop.set)
            except (NotImplementedError, RuntimeError):
                pass
        # the robot is served from now on, whatever the network does: the session is opened in
        # a thread (in client mode it waits for the router) while the loop answers the robot
        self._tasks = [asyncio.create_task(self.executor.run(), name="executor")]
        self.notifier.status(
            f"starting: zenoh ({self.cell.zenoh.mode} {', '.join(self.cell.zenoh.connect) or 'loopback'})"
        )
        s = await asyncio.to_thread(
            bus.open_session, self.cell.zenoh, cell=self.cell.name, role="daemon", insecure=self.insecure
        )
        try:
            self.session = s
            self._status_pub = s.declare_publisher(self.keys.status)
            self._event_pub = s.declare_publisher(self.keys.event)
            for verb in VERBS:
                self._serve(verb, getattr(self, f"cmd_{verb}", None))  # enqueue: _enqueue
            for job in changed:
                self.emit("recovered", job.id, f"after restart: {job.state} ({job.reason})")
            log.info(
                "daemon for cell '%s': RSI on %s:%d (UDP), records in %s, queue %s",
                self.cell.name,
                cfg.listen_host,
                cfg.listen_port,
                records,
                self.queue_path,
            )
            self._tasks += [
                asyncio.create_task(self.planning_task(), name="planning"),
                asyncio.create_task(self.status_task(), name="status"),
            ]
            if self.realtime:
                try:  # this thread only: the loop with the reply path
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.realtime))
                    log.info("reply path at SCHED_FIFO priority %d", self.realtime)
                except (PermissionError, OSError) as e:
                    log.warning("could not get real-time priority %d: %s", self.realtime, e)
            gc.collect()
            gc.freeze()  # everything allocated so far is permanent: collections stay short
            # serving: commands answered, RSI socket bound, executor running
            self.notifier.ready(status_line(self.status()))
            await stop.wait()
            log.info("stopping")
            self._stopping = True
            self.notifier.stopping("stopping: ending RSI with a path-consistent stop")
            await self._shutdown()
            self.session = None
        finally:
            bus.close_session(s)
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
        if self._cmd_pool is not None:
            self._cmd_pool.shutdown(wait=False, cancel_futures=True)
        if self._cmd_proc is not None:
            self._cmd_proc.shutdown(wait=False, cancel_futures=True)
        if self._watchdog is not None:
            self._watchdog.cancel()
        self.notifier.close()


def _start_workers(pool: ProcessPoolExecutor, cmd_proc: ProcessPoolExecutor) -> None:
    """Start every worker process of ``pool`` (one task each, while none is idle) and the
    command worker; return once all have run their task."""
    futures = [pool.submit(time.sleep, 0.3) for _ in range(POOL_WORKERS)] + [cmd_proc.submit(cmdworker.warm_up)]
    for f in futures:
        f.result()


def _view(j: Q.Job) -> JobView:
    return JobView(
        id=j.id,
        source=j.source,
        layer=j.layer,
        course=j.course,
        reversed=j.reversed,
        state=j.state,
        reason=j.reason,
        created=j.created,
        updated=j.updated,
        interrupted_at_s=j.interrupted_at_s,
        record_dir=j.record_dir,
    )


def _claimed_client(payload: bytes) -> str:
    """Who a refused command says it is from (its ``client`` field, if it has one)."""
    try:
        raw = msgspec.msgpack.decode(payload[:4096]) if len(payload) <= 4096 else None
    except Exception:
        raw = None
    if isinstance(raw, dict) and isinstance(raw.get("client"), str) and raw["client"]:
        return C.escape(raw["client"], 80)
    return "a client that did not say who it is"


def status_line(st: Status, limit: int = 200) -> str:
    """One line saying what the daemon does, for systemd's ``STATUS=`` (``systemctl status``):
    ``laying L1 C3 (job 7, deposit)``, ``holding: waiting for the operator (…)``, with the
    robot link and the queue when they matter. Stable while nothing changes (no counters or
    arc lengths), so it is sent only on a change."""
    if st.current is not None:
        c = st.current
        text = f"laying L{c.layer} C{c.course} (job {c.job_id}, {c.phase})"
    elif st.state == "stopping":
        text = "stopping: " + st.message
    elif st.fault or st.paused:
        reason = st.holding_reason or (f"fault {st.fault_kind}: {st.fault}" if st.fault else "paused")
        text = reason if reason.startswith("holding") else "holding: " + reason
    elif st.state == "transfer":
        text = st.message if st.message.startswith("moving") else "moving: " + st.message
    elif st.state == "idle":
        text = "idle"  # (the executor's message still names the last course)
    else:
        text = f"{st.state}: {st.message}" if st.message else st.state
    parts = [text]
    if not st.rsi.connected and "waiting for the robot" not in text:
        parts.append("robot not connected")
    pending = {k: st.queue.get(k, 0) for k in Q.PENDING_STATES if st.queue.get(k, 0)}
    if pending:
        parts.append("queue: " + ", ".join(f"{v} {k}" for k, v in pending.items()))
    elif text == "idle":
        parts.append("queue empty")
    if st.planner and not st.planner.startswith("ok") and st.planner != "not contacted yet":
        parts.append(f"planner {st.planner}")
    line = "; ".join(parts)
    return line if len(line) <= limit else line[: limit - 1] + "…"


def _counts_text(c: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in c.items() if v) or "empty"


def main(
    cell: CellConfig,
    records: str | None = None,
    queue_db: str | None = None,
    realtime: int | None = None,
    insecure: bool = False,
) -> int:
    d = Daemon(cell, records, queue_db, realtime)
    d.insecure = insecure
    return asyncio.run(d.main())
