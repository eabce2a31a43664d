"""Batch planning of a laminate's courses: one course per call, in this process or a pool of
worker processes, and the summary.json document of the result.

Planning a course is :class:`CoursePlanner` called with the course's index entry; it returns one
:class:`CourseOutcome` (its :meth:`~CourseOutcome.summary` is the ``courses`` item of
summary.json, SI units) and writes the course's trajectory CSV.
The same object runs in this process or, with ``jobs`` > 1, in worker processes forked from a
fork server (``forkserver``: a freshly started process that imports the planner once); never
forked from the calling process, whose live Zenoh session or BLAS threads a child would inherit.
:func:`plan_all` plans a list of entries and reports each outcome to a progress callback;
:class:`GapReport` computes the gap report of every layer (in the pool, each layer's as soon as
its courses are planned);
:func:`summary_json` is the summary.json document. ``layla plan`` parses, calls these and prints.
"""

from __future__ import annotations

import math
import os
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from layla_planner.pathsearch import Failure
    from layla_planner.trajectory import TrajectoryInfo


class BatchError(Exception):
    """A batch cannot go on: an output file cannot be written (this class) or a worker process
    died (:class:`WorkerDied`)."""


class WorkerDied(BatchError):
    """A planning worker process died (killed, out of memory); the pool is shut down."""


def write_csv_atomic(traj, path: Path) -> None:
    from layla_planner.trajectory import write_csv

    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write_csv(traj, tmp)
        os.replace(tmp, path)
    except OSError as e:
        raise BatchError(f"cannot write {path}: {e.strerror or e}") from None
    finally:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass


def numpy_to_builtin(obj):
    """msgspec ``enc_hook``: numpy scalars and arrays → Python numbers and lists."""
    tolist = getattr(obj, "tolist", None)
    if tolist is not None:
        return tolist()
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


@dataclass
class CourseOutcome:
    """What planning one course gave: its trajectory's figures, or why it failed.

    ``info`` is the trajectory's :class:`~layla_planner.trajectory.TrajectoryInfo` (SI units) when
    planned; ``kind`` (:class:`~layla_planner.pathsearch.Failure`), ``failure`` (the headline),
    ``reason`` (the whole message) and, for a planner bug, ``traceback`` when not. :meth:`summary`
    is its item of summary.json."""

    layer: int
    course: int
    waypoints: int
    info: TrajectoryInfo | None = None
    ticks: int = 0
    dt: float = 0.0
    """The trajectory's time step, s."""
    stage_times: dict[str, float] = field(default_factory=dict)
    """CPU seconds (the planning thread's) per stage: the planner's
    (:attr:`~layla_planner.planner.PlanResult.stage_times`), ``csv`` (writing the trajectory CSV)
    and ``other`` (the rest: reading and placing the course, copying the result)."""
    file: str | None = None
    """The trajectory CSV written (its name in an output folder), if any."""
    kind: Failure | None = None
    failure: str = ""
    reason: str = ""
    traceback: str = ""
    wall_time: float = 0.0
    """Time this course took, s."""
    centerlines: tuple | None = None
    """(design waypoints, laid centerline samples), laminate frame, m: for the gap report."""

    @property
    def ok(self) -> bool:
        return self.kind is None

    @property
    def status(self) -> str:
        return "ok" if self.ok else "failed"

    def fail(self, kind: Failure, failure: str, reason: str, tb: str = "") -> None:
        self.kind, self.failure, self.reason, self.traceback = kind, failure, reason, tb

    def summary(self) -> dict[str, Any]:
        """The ``courses`` item of summary.json: ``layer``, ``course``, ``status`` (ok/failed),
        ``waypoints``, then ``kind``, ``failure``, ``reason`` (and ``traceback``) when failed, else
        ``ticks``, ``dt``, every TrajectoryInfo field, ``stage_times`` and ``file``; ``wall_time``."""
        import msgspec

        d: dict[str, Any] = {"layer": self.layer, "course": self.course, "status": self.status}
        d["waypoints"] = self.waypoints
        if not self.ok:
            d.update(kind=self.kind, failure=self.failure, reason=self.reason)
            if self.traceback:
                d["traceback"] = self.traceback
        else:
            d.update(ticks=self.ticks, dt=self.dt, **msgspec.to_builtins(self.info), stage_times=self.stage_times)
            if self.file is not None:
                d["file"] = self.file
        d["wall_time"] = self.wall_time
        return d


class CoursePlanner:
    """Plans one course given its index entry; picklable (the robot model is rebuilt lazily)."""

    def __init__(
        self,
        index,
        cell,
        options,
        out: Path | None,
        out_is_dir: bool,
        *,
        stacking: str = "none",
        offset=(0.0, 0.0, 0.0),
        yaw_deg: float = 0.0,
        mold=None,
        layers: dict | None = None,
    ) -> None:
        self.index = index
        self.mold = mold
        # (layer, course) → LayerEvidence: what the other courses of its layer show about it
        self.layers = layers or {}
        self.cell = cell
        self.options = options
        self.out = out
        self.out_is_dir = out_is_dir
        self.stacking = stacking  # "ply" or "none" (resolved)
        self.offset = tuple(offset)
        self.yaw_deg = float(yaw_deg)
        self.ranks = {layer: k + 1 for k, layer in enumerate(index.layers())}
        self._robot = None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_robot"] = None  # pinocchio objects stay in their process
        state["index"] = self.index.without_kept()  # sent with every task: the worker reads its courses
        return state

    @property
    def robot(self):
        if self._robot is None:
            self._robot = self.cell.robot_model()
        return self._robot

    def csv_path(self, entry) -> Path | None:
        if self.out is None:
            return None
        return self.out / f"L{entry.layer}_C{entry.course}.csv" if self.out_is_dir else self.out

    def __call__(self, entry) -> CourseOutcome:
        """Plan ``entry`` (and write its CSV); never raises for a course that cannot be planned."""
        import msgspec
        import numpy as np

        from layla_planner.laminate import LaminateError
        from layla_planner.pathsearch import Failure, PlanningError
        from layla_planner.planner import plan_course
        from layla_planner.trajectory import TrajectoryInfo

        t0 = time.perf_counter()
        cpu0 = time.thread_time()
        out = CourseOutcome(layer=entry.layer, course=entry.course, waypoints=entry.n_points)
        try:
            course = self.index.read(entry)
            pre: list = []
            warnings: list[str] = []
            layer = self.layers.get((entry.layer, entry.course))
            # defects are found in the file's own axes, before the laminate turns, with what the
            # course's layer shows about it
            if self.yaw_deg or layer is not None:
                from layla_planner.defects import overlap_warnings, screen_course

                warnings = overlap_warnings(course, layer)
                course, pre = screen_course(
                    course, self.cell.process.min_course_length, self.options.repair, layer=layer
                )
            if self.stacking != "none" or any(self.offset) or self.yaw_deg:
                from layla_planner.placement import prepare_course

                course = prepare_course(
                    course, self.ranks[entry.layer], self.cell, self.stacking, self.offset, self.yaw_deg
                )
            result = plan_course(course, self.cell, self.robot, self.options, mold=self.mold)
        except PlanningError as e:
            out.fail(e.kind, e.reason, e.what)
        except LaminateError as e:  # the file changed after it was checked
            out.fail(Failure.BAD_FILE, "bad laminate file", str(e))
        except Exception as e:  # a planner bug: report the course, keep planning the others
            out.fail(
                Failure.INTERNAL,
                "internal error",
                f"internal error in the planner: {type(e).__name__}: {e}",
                traceback.format_exc(),
            )
        else:
            traj = result.trajectory
            try:
                # a copy with plain Python numbers (numpy scalars the planner may leave in it)
                info = msgspec.convert(msgspec.to_builtins(traj.info, enc_hook=numpy_to_builtin), TrajectoryInfo)
            except Exception as e:
                out.fail(
                    Failure.INTERNAL,
                    "internal error",
                    f"internal error in the planner's result: {type(e).__name__}: {e}",
                    traceback.format_exc(),
                )
            else:
                from layla_planner.coverage import centerline_samples

                if pre:
                    info.repairs = [f"{d.kind.value} (line {d.line}): {d.message}" for d in pre] + info.repairs
                info.warnings = warnings + info.warnings
                out.info, out.ticks, out.dt = info, traj.n, traj.dt
                out.stage_times = {k: float(v) for k, v in result.stage_times.items()}
                out.centerlines = (
                    np.asarray(result.course.points),
                    centerline_samples(result.fit.spline, float(result.fit.u[-1])),
                )
                path = self.csv_path(entry)
                if path is not None:
                    cpu1 = time.thread_time()
                    write_csv_atomic(traj, path)
                    out.stage_times["csv"] = time.thread_time() - cpu1
                    out.file = path.name if self.out_is_dir else str(path)
                # the rest of the course's CPU time: reading and placing it, the result's copies
                out.stage_times["other"] = time.thread_time() - cpu0 - sum(out.stage_times.values())
        if not out.ok and self.out_is_dir:
            stale = self.csv_path(entry)
            if stale is not None and stale.is_file():
                stale.unlink()
        out.wall_time = time.perf_counter() - t0
        return out


# Worker processes are started before the mold surface is built (their imports and robot model
# overlap with it); the planner follows with the tasks, pickled once, unpickled once per worker.
_WORKER: tuple[int, CoursePlanner] | None = None
_ROBOT: tuple[Any, Any] | None = None  # (cell, its robot model)


#: Modules the worker processes' fork server imports before it forks them: the planner and what
#: it imports on its first course (pinocchio for the robot model, coal for the collision check,
#: the roller check), shared by the workers instead of imported by each.
_WORKER_PRELOAD = (
    "layla_planner.batch",
    "layla_planner.planner",
    "layla_planner.robot",
    "layla_planner.coverage",
    "layla_planner.roller",
    "pinocchio",
    "coal",
)


def _init_worker(cell, owner: int | None = None) -> None:
    """Worker start-up: import the planner and build the cell's robot model (pinocchio) once;
    end with ``owner`` (the pool's process: a killed `layla plan` leaves no workers behind)."""
    global _ROBOT
    from layla_planner.workers import die_with_parent

    die_with_parent(owner)
    import layla_planner.planner  # noqa: F401  (numpy, scipy: the imports take most of a start)

    _ROBOT = (cell, cell.robot_model())


def _worker_ready() -> int:
    return os.getpid()


def _worker_plan(token: int, planner_data: bytes, entries: list) -> list[CourseOutcome]:
    global _WORKER
    if _WORKER is None or _WORKER[0] != token:
        import pickle

        planner = pickle.loads(planner_data)
        if _ROBOT is not None and _ROBOT[0] == planner.cell:
            planner._robot = _ROBOT[1]
        _WORKER = (token, planner)
    return [_WORKER[1](e) for e in entries]


class WorkerPool:
    """``jobs`` spawned planning workers, started early (see :func:`_init_worker`)."""

    def __init__(self, jobs: int, cell) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        self.jobs = jobs
        self.cell = cell
        # forkserver: a fresh server process (no Zenoh session, no BLAS threads of this one)
        # imports the planner once; every worker is forked from it, started at once and sharing
        # those pages
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(list(_WORKER_PRELOAD))
        self.executor = ProcessPoolExecutor(
            max_workers=jobs, mp_context=ctx, initializer=_init_worker, initargs=(cell, os.getpid())
        )
        # one no-op per worker: the pool spawns a process per task while none is idle. Starting
        # a process waits for the fork server to have imported the planner (~1 s), so the
        # workers are started from a thread: the caller goes on (its own imports, the mold)
        self.started: list = []
        self._starter = threading.Thread(target=self._start, name="layla-pool-start", daemon=True)
        self._starter.start()

    def _start(self) -> None:
        try:
            for _ in range(self.jobs):
                self.started.append(self.executor.submit(_worker_ready))
        except Exception:  # shut down meanwhile, or a broken pool: plan_all's submit says so
            pass

    def call(self, fn: Callable[..., Any], *args, **kwargs) -> Any:
        """``fn(*args, **kwargs)`` run in a worker (a module-level function; its exceptions are
        raised here): work that needs the planner's imports, which this process then need not
        import (the mold surface, built while the other worker starts). Raises
        :class:`WorkerDied` when the worker dies."""
        from concurrent.futures.process import BrokenProcessPool

        try:
            return self.executor.submit(fn, *args, **kwargs).result()
        except BrokenProcessPool as e:
            self.shutdown(wait=False)
            raise WorkerDied(f"a planning worker process died ({e}); try --jobs 1") from None

    def shutdown(self, wait: bool = True) -> None:
        """Stop the workers; ``wait=False`` (an error, Ctrl-C): cancel what has not started."""
        self._starter.join()
        self.executor.shutdown(wait=wait, cancel_futures=not wait)
        if not wait:
            # CPython 3.11's exit hook for process pools writes to the wakeup pipe that the
            # pool's manager thread closes as it ends: an 'OSError: Bad file descriptor'
            # traceback at exit (seen after a refused mold mesh) unless that thread has ended
            t = getattr(self.executor, "_executor_manager_thread", None)
            if t is not None:
                t.join(timeout=10.0)


#: Tasks :func:`plan_all` keeps submitted per worker (the rest are submitted as these finish).
IN_FLIGHT = 3


def jobs_for(jobs: int, n: int) -> int:
    if jobs == 0:
        jobs = os.cpu_count() or 1
    return max(1, min(jobs, n))


def plan_all(
    planner: CoursePlanner,
    entries: list,
    jobs: int,
    progress: Callable[[CourseOutcome], None] | None = None,
    pool: WorkerPool | None = None,
) -> list[CourseOutcome]:
    """Plan every entry, in this process or in ``pool`` (made here for ``jobs`` > 1 when not
    given; a given pool is left running for the gap report, the caller shuts it down)."""
    jobs = jobs_for(jobs, len(entries))
    if jobs <= 1 and pool is None:
        done = []
        for e in entries:
            done.append(planner(e))
            if progress is not None:
                progress(done[-1])
        return done

    import pickle
    from concurrent.futures import FIRST_COMPLETED, wait
    from concurrent.futures.process import BrokenProcessPool

    own = pool is None
    pool = pool or WorkerPool(jobs, planner.cell)
    data = pickle.dumps(planner)
    # a few courses per task (less traffic), enough tasks to keep every worker busy to the end
    size = max(1, min(4, len(entries) // (8 * pool.jobs)))
    chunks = iter([list(range(i, min(i + size, len(entries)))) for i in range(0, len(entries), size)])
    results: list[CourseOutcome | None] = [None] * len(entries)
    futures: dict = {}

    def submit_next() -> None:
        c = next(chunks, None)
        if c is not None:
            futures[pool.executor.submit(_worker_plan, id(data), data, [entries[i] for i in c])] = c

    try:
        # a few tasks ahead of the workers, not all at once: what the progress callback submits
        # (a layer's gap report, :class:`GapReport`) is then queued behind these, not behind
        # every course
        for _ in range(IN_FLIGHT * pool.jobs):
            submit_next()
        while futures:
            finished, _ = wait(futures, return_when=FIRST_COMPLETED)
            for f in finished:
                c = futures.pop(f)
                submit_next()
                for i, r in zip(c, f.result()):
                    results[i] = r
                    if progress is not None:
                        progress(r)
    except BrokenProcessPool as e:
        pool.shutdown(wait=False)
        raise WorkerDied(f"a planning worker process died ({e}); try --jobs 1") from None
    except BaseException:
        pool.shutdown(wait=False)
        raise
    if own:
        pool.shutdown()
    return results  # type: ignore[return-value]


def _layer_gaps_task(order: dict[int, list[int]], lines: dict) -> list:
    from layla_planner.coverage import laminate_gaps

    return laminate_gaps(order, lines)


def _layer_evidence_task(index, layers: list[int]) -> dict:
    from layla_planner.layer_checks import layer_evidence

    return layer_evidence([index.read(e) for e in index.entries if e.layer in layers])


def start_layer_evidence(pool: WorkerPool | None, index, layers: list[int]):
    """What the courses of each of ``layers`` show about each other
    (:func:`~layla_planner.layer_checks.layer_evidence`): worked out by one of the pool's workers
    while another builds the mold surface (without a pool: here, when asked for). Returns a
    function giving the ``(layer, course) → LayerEvidence`` dict."""
    if pool is None:
        return lambda: _layer_evidence_task(index, layers)
    from concurrent.futures.process import BrokenProcessPool

    future = pool.executor.submit(_layer_evidence_task, index, list(layers))

    def result() -> dict:
        try:
            return future.result()
        except BrokenProcessPool as e:
            pool.shutdown(wait=False)
            raise WorkerDied(f"a planning worker process died ({e}); try --jobs 1") from None

    return result


class GapReport:
    """The gap report of every layer (:func:`~layla_planner.coverage.laminate_gaps`), each layer's
    started as soon as its last selected course is planned (:meth:`add` every outcome, e.g. from
    :func:`plan_all`'s progress callback): in a worker of ``pool``, queued among the courses'
    tasks, else here when asked for (:meth:`result`).

    ``order``: layer → its course numbers in file order (neighbours are consecutive ones);
    ``entries``: the courses selected, whose outcomes complete a layer."""

    def __init__(self, pool: WorkerPool | None, order: dict[int, list[int]], entries: list) -> None:
        self.pool = pool
        self.order = order
        self.lines: dict[tuple[int, int], tuple] = {}
        """(layer, course) → (design waypoints, laid centerline samples) of every course laid."""
        self._left: dict[int, set[int]] = {layer: set() for layer in order}
        for e in entries:
            self._left.setdefault(e.layer, set()).add(e.course)
        self._futures: dict[int, Any] = {}

    def _task_args(self, layer: int) -> tuple:
        return {layer: self.order[layer]}, {k: v for k, v in self.lines.items() if k[0] == layer}

    def add(self, outcome: CourseOutcome) -> None:
        """One planned (or failed) course; the last of its layer starts the layer's report."""
        if outcome.centerlines is not None:
            self.lines[(outcome.layer, outcome.course)] = outcome.centerlines
        left = self._left.get(outcome.layer)
        if left is None or outcome.course not in left:
            return
        left.discard(outcome.course)
        if not left and self.pool is not None and outcome.layer in self.order:
            self._futures[outcome.layer] = self.pool.executor.submit(_layer_gaps_task, *self._task_args(outcome.layer))

    def result(self) -> list:
        """The :class:`~layla_planner.coverage.LayerGaps` in layer order (waits for the workers'
        tasks; computes here the layers no worker was given)."""
        out: list = []
        for layer in self.order:
            f = self._futures.get(layer)
            out.extend(f.result() if f is not None else _layer_gaps_task(*self._task_args(layer)))
        return out


def totals(outcomes: list[CourseOutcome]) -> dict[str, Any]:
    """The totals of summary.json: courses requested/planned/failed, deposit length (m), deposit
    and trajectory time (s), planning CPU (s), courses laid slower than requested."""
    ok = [o.info for o in outcomes if o.ok]
    return {
        "requested": len(outcomes),
        "planned": len(ok),
        "failed": len(outcomes) - len(ok),
        "deposit_length": sum(i.length for i in ok),
        "deposit_time": sum(i.length / i.laydown_speed for i in ok if i.laydown_speed > 0),
        "duration": sum(i.duration for i in ok),
        "planning_time": sum(o.wall_time for o in outcomes),
        "speed_reduced": sum(1 for i in ok if i.laydown_speed < i.requested_speed * (1 - 1e-9)),
        # approaches/lifts beyond the area the mold was fitted to: there the surface is the fit's
        # continuation and the tool rises by an allowance (TrajectoryInfo.lift_beyond_data,
        # lift_allowance)
        "lifts_beyond_data": sum(1 for i in ok if i.lift_beyond_data > 0.0),
        "lift_beyond_data_max": max((i.lift_beyond_data for i in ok), default=0.0),
        "lift_allowance_max": max((i.lift_allowance for i in ok), default=0.0),
        # courses whose roller may tilt more than 1° near an end at the edge of the waypoints
        # (TrajectoryInfo.edge_tilt; the plan report's Normals: line)
        "edge_tilt_over_1deg": sum(1 for i in ok if i.edge_tilt > math.radians(1.0)),
    }


def roller_over(outcomes: list[CourseOutcome], compliance: float) -> int:
    """Planned courses whose roller would be deeper in the mold than ``compliance`` (m) outside
    its contact patch (``TrajectoryInfo.roller_sink``; each has a warning saying where)."""
    return sum(1 for o in outcomes if o.ok and o.info.roller_sink is not None and o.info.roller_sink > compliance)


def summary_json(
    outcomes: list[CourseOutcome],
    *,
    source: str,
    cell,
    cell_file: str | None,
    speed: float,
    options,
    jobs: int,
    wall: float,
    phases: dict | None = None,
    placement: dict | None = None,
    gaps: list[dict] | None = None,
    mold: dict | None = None,
    layla_version: str = "unknown",
) -> bytes:
    import msgspec

    doc = {
        "layla_version": layla_version,
        "laminate": source,
        "cell": cell.name,
        "cell_file": cell_file,
        "robot": cell.robot.model,
        "requested_speed": speed,
        "options": {
            "exact": options.exact,
            "reverse": options.reverse,
            "repair": options.repair,
            "dt": options.sample_step(cell),
            "max_deviation": (
                options.max_deviation if options.max_deviation is not None else cell.process.max_fit_deviation
            ),
        },
        "units": "SI: lengths and deviations m, times s, speeds m/s; *_pct in % of the joint limit "
        "(one value per joint A1..A6)",
        "placement": placement,
        "mold": mold,
        "totals": {
            **totals(outcomes),
            "roller_sink_over_compliance": roller_over(outcomes, cell.process.roller_compliance),
            "wall_time": wall,
            "jobs": jobs,
            "phase_times": phases or {},
        },
        "courses": [o.summary() for o in outcomes],
        "gaps": gaps or [],
    }
    return msgspec.json.format(msgspec.json.encode(doc), indent=2) + b"\n"
