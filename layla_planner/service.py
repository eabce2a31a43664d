"""The planner process (``layla planner``): answers plan requests over Zenoh.

It owns nothing persistent. Each request on ``layla/<cell>/plan`` carries a course's waypoints
and the mold of its layer (:class:`~layla_planner.messages.MoldData`: the surface the enqueuing
client reconstructed from the whole laminate, as ``layla plan`` does; or, when the cell file
names a mold mesh, only that mesh's digest: this process reads its own cell's mesh, never a path
a client names); the process plans it with the cell's configuration, publishes the trajectory on
``layla/<cell>/trajectory/<job>`` and answers with it (or with the reason it failed). Planning
runs on a small worker pool so a burst of requests (the daemon plans ahead) is served in order
while the Zenoh threads stay free.

Any number of planner processes may serve a cell (a farm, on any hosts): each is named
``<host>-<pid>`` (:func:`planner_name`), announces itself with the liveliness token
``layla/<cell>/planner/<name>`` and serves its own key ``layla/<cell>/plan/<name>`` besides the
shared ``layla/<cell>/plan``; the daemon sends one request at a time to each planner it sees
(:meth:`layla_daemon.service.Daemon.planning_task`), and every reply names the planner. In peer
mode on one host the first planner takes the cell's rendezvous port; the others link to the
daemon's and the first planner's ports from a port of their own.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from . import bus
from .notify import Notifier
from .cell import CellConfig
from .messages import VERSION, PlanReply, PlanRequest
from .pathsearch import PlanningError
from .planner import PlanOptions, plan_course
from .trajectory import encode

log = logging.getLogger("layla.planner")


class PlannerService:
    """Serve plan requests for one cell until :meth:`stop`."""

    def __init__(self, cell: CellConfig, workers: int = 1):
        self.cell = cell
        self.robot = cell.robot_model()
        self.keys = bus.Keys(cell.name)
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="plan")
        self._stop = threading.Event()
        self._mesh = None  # (digest, HeightField) of the cell's mold mesh, read at the first need
        self._mesh_lock = threading.Lock()
        self.planned = 0
        self.failed = 0
        self._session: Any = None  # the zenoh session while serving
        self.notifier = Notifier()
        self.insecure = False  # --insecure: plain TCP off loopback allowed
        self.name = planner_name()

    def handle(self, payload: bytes) -> bytes:
        """One request → one reply (runs the planning on the worker pool and waits for it)."""
        req = bus.unpack(payload, PlanRequest)
        if req.version != VERSION:
            return bus.pack(
                PlanReply(
                    job_id=req.job_id,
                    digest=req.digest(),
                    error=f"unsupported message version {req.version}",
                    planner=self.name,
                )
            )
        return self._pool.submit(self._plan, req).result()

    def _plan(self, req: PlanRequest) -> bytes:
        t0 = time.perf_counter()
        label = f"job {req.job_id} ({req.source} L{req.layer} C{req.course})"
        try:
            course = req.to_course()
            mold = self.mold(req)
            res = plan_course(
                course,
                self.cell,
                self.robot,
                PlanOptions(speed=req.speed, reverse=req.reversed, repair=req.repair),
                mold=mold,
                collision=self.collision(course, req, mold),
            )
        except (PlanningError, ValueError) as e:
            self.failed += 1
            log.warning("%s: %s", label, e)
            return bus.pack(
                PlanReply(
                    job_id=req.job_id,
                    digest=req.digest(),
                    error=str(e),
                    planning_time=time.perf_counter() - t0,
                    planner=self.name,
                )
            )
        data = encode(res.trajectory)
        if self._session is not None:
            try:
                self._session.put(self.keys.trajectory(req.job_id), data)
            except Exception as e:  # publishing is for observers: never fail the request
                log.warning("could not publish %s: %s", label, e)
        self.planned += 1
        info = res.trajectory.info
        log.info(
            "%s planned in %.0f ms: %.3f m at %.4f m/s%s",
            label,
            1e3 * (time.perf_counter() - t0),
            info.length,
            info.laydown_speed,
            f" ({info.speed_limited_by})" if info.speed_limited_by else "",
        )
        return bus.pack(
            PlanReply(
                job_id=req.job_id,
                digest=req.digest(),
                ok=True,
                trajectory=data,
                planning_time=time.perf_counter() - t0,
                planner=self.name,
            )
        )

    def mold(self, req: PlanRequest):
        """The :class:`~layla_planner.surface.Mold` to lay the requested course on (None: none).

        Raises:
            ValueError: a mold description that is not one (the planner checks what the daemon
                passes on), or one that does not match this cell's mold mesh.
        """
        md = req.mold
        mesh = self.cell.mold.mesh
        if md is None:
            return None
        why = md.problem()
        if why:
            raise ValueError(f"{req.source} L{req.layer} C{req.course}: {why}")
        if md.source == "mesh" or mesh is not None:
            digest, surf = self.mesh_surface()
            if md.source != "mesh":
                raise ValueError(
                    f"{req.source} L{req.layer} C{req.course}: the cell's mold is the mesh "
                    f"{Path(mesh).name}, but the course was enqueued with a {md.source} mold: "
                    "enqueue it with the cell file that names the mesh"
                )
            if md.mesh != digest:
                raise ValueError(
                    f"{req.source} L{req.layer} C{req.course}: the course was fitted to another mold "
                    f"mesh than this cell's {Path(mesh).name} (content digest {md.mesh[:12]}… "
                    f"against {digest[:12]}…): enqueue it again with this cell's file"
                )
            return md.to_mold(req.layer, surf)
        return md.to_mold(req.layer)

    def collision(self, course, req: PlanRequest, mold):
        """The collision model a course is checked against: the cell's with the course's own
        waypoint box (the planner sees no laminate file) and, when the client marked the mold's
        surface as its body (``MoldData.body``: what ``layla plan`` checks), that surface over
        the box's footprint — the one the daemon checks the trajectory against again."""
        from .collision import cell_collision_model
        from .placement import MoldBox

        surface = mold.surface if mold is not None and req.mold is not None and req.mold.body else None
        return cell_collision_model(self.cell, MoldBox.from_points(course.points, self.cell), self.robot, surface)

    def mesh_surface(self):
        """(content digest, height field) of the cell's ``[mold] mesh``, read and fitted once."""
        from .surface import SurfaceError, file_digest, mesh_surface

        with self._mesh_lock:
            mesh = self.cell.mold.mesh
            if mesh is None:
                raise ValueError(
                    "the course was enqueued for a mold mesh, but this cell's file names none ([mold] mesh)"
                )
            digest = file_digest(mesh)
            if self._mesh is None or self._mesh[0] != digest:
                try:
                    surf, detail = mesh_surface(mesh)
                except SurfaceError as e:
                    raise ValueError(str(e)) from None
                log.info("mold surface: %s", detail)
                self._mesh = (digest, surf)
            return self._mesh

    def status_line(self) -> str:
        """What ``systemctl status`` shows (systemd's ``STATUS=``)."""
        return f"serving {self.keys.plan}: {self.planned} planned, {self.failed} failed"

    def run(self) -> int:
        """Open the session, serve until SIGINT/SIGTERM or :meth:`stop`, close everything.

        Under systemd (:mod:`.notify`): ``READY=1`` once the plan queryable is declared,
        ``STATUS=`` when the counts change, ``WATCHDOG=1`` from the serving loop every half
        ``WatchdogSec=`` interval, ``STOPPING=1`` when told to stop."""
        n = self.notifier
        period = n.ping_period
        if period is not None:
            n.ping()
        if self.cell.mold.mesh is not None:  # fitted before serving: it takes seconds, a request has 5
            try:
                self.mesh_surface()
            except ValueError as e:
                log.error("%s (courses enqueued for this mesh will fail until it is fixed)", e)
        s = self.open_session()
        try:
            self._session = s
            queryables = [
                bus.serve(s, self.keys.plan, self.handle),
                bus.serve(s, self.keys.plan_at(self.name), self.handle),
            ]
            # alive while it serves: the daemon sends it requests, 'layla status' names it
            token = s.liveliness().declare_token(self.keys.planner(self.name))
            log.info(
                "planner %s for cell '%s' serving %s and %s",
                self.name,
                self.cell.name,
                self.keys.plan,
                self.keys.plan_at(self.name),
            )
            n.ready(self.status_line())
            last_ping = time.monotonic()
            try:
                while not self._stop.wait(0.2 if period is None else min(0.2, period)):
                    n.status(self.status_line())
                    if period is not None and time.monotonic() - last_ping >= period:
                        n.ping()
                        last_ping = time.monotonic()
            finally:
                n.stopping("stopping: finishing the plans under way")
                token.undeclare()
                for q in queryables:
                    q.undeclare()
                self._session = None
                self._pool.shutdown(wait=True, cancel_futures=True)
        finally:
            bus.close_session(s)
        log.info("planner stopped (%d planned, %d failed)", self.planned, self.failed)
        n.close()
        return 0

    def open_session(self) -> Any:
        """The planner's zenoh session. In peer mode (no config file) the cell's rendezvous port
        belongs to the first planner on this host; when it is taken, this process is one more
        planner of the farm: it listens on ``[zenoh] listen`` (a free loopback port by default)
        and links to the daemon's and the first planner's ports, as a client does."""
        z = self.cell.zenoh
        try:
            return bus.open_session(z, cell=self.cell.name, role="planner", insecure=self.insecure)
        except bus.BusConfigError as e:
            if z.mode != "peer" or z.config_file or "address in use" not in str(e):
                raise
        if not self.insecure:  # the links of a client session, judged as a planner's
            bus.refuse_insecure(bus.build_config(z, cell=self.cell.name, role="client"), "planner")
        log.info(
            "another planner of cell '%s' listens on %s: joining the farm from a port of its own",
            self.cell.name,
            bus.rendezvous_endpoints(self.cell.name)["planner"],
        )
        return bus.open_session(z, cell=self.cell.name, role="client", insecure=True)

    def stop(self, *_args) -> None:
        self._stop.set()


def planner_name() -> str:
    """``<host>-<pid>`` of this planner process (its liveliness token's last chunk)."""
    import re
    import socket

    host = re.sub(r"[^A-Za-z0-9_.\-]", "_", socket.gethostname()) or "host"
    return f"{host}-{os.getpid()}"


def main(cell: CellConfig, insecure: bool = False) -> int:
    if not insecure:
        bus.refuse_insecure(cell.zenoh, "planner", cell.name)
    svc = PlannerService(cell)
    svc.insecure = insecure
    signal.signal(signal.SIGINT, svc.stop)
    signal.signal(signal.SIGTERM, svc.stop)
    return svc.run()
