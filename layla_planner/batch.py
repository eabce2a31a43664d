"""Batch planning of a laminate's courses: one course per call, in this process or a pool of
worker processes, and the summary.json document of the result.

Planning a course is :class:`CoursePlanner` called with the course's index entry; it returns one
``courses`` item of summary.json (a plain dict, SI units) and writes the course's trajectory CSV.
The same object runs in this process or, with ``jobs`` > 1, in worker processes forked from a
fork server (``forkserver``: a freshly started process that imports the planner once); never
forked from the calling process, whose live Zenoh session or BLAS threads a child would inherit.
:func:`plan_all` plans a list of entries and reports each outcome to a progress callback;
:func:`start_gaps` computes the gap report of every layer (in the pool, while the caller prints);
:func:`summary_json` is the summary.json document. ``layla plan`` parses, calls these and prints.
"""

from __future__ import annotations

import os
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any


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
    ) -> None:
        self.index = index
        self.mold = mold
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

    def __call__(self, entry) -> dict[str, Any]:
        """Plan ``entry`` (and write its CSV); never raises for a course that cannot be planned.

        Returns a plain dict (one ``courses`` item of summary.json): ``layer``, ``course``,
        ``status`` (``ok``/``failed``), ``waypoints``, ``wall_time`` and, if failed, ``kind`` (the
        :class:`~layla_planner.pathsearch.Failure`), ``failure`` (the headline) and ``reason`` (full message), else ``ticks``, ``dt``, every
        :class:`~layla_planner.trajectory.TrajectoryInfo` field, ``stage_times`` and ``file``.
        """
        import numpy as np

        from layla_planner.laminate import LaminateError
        from layla_planner.pathsearch import Failure, PlanningError
        from layla_planner.planner import plan_course

        t0 = time.perf_counter()
        out: dict[str, Any] = {
            "layer": entry.layer,
            "course": entry.course,
            "status": "ok",
            "waypoints": entry.n_points,
        }
        try:
            course = self.index.read(entry)
            pre: list = []
            if self.yaw_deg:  # defects are found in the file's own axes, before the laminate turns
                from layla_planner.defects import screen_course

                course, pre = screen_course(course, self.cell.process.min_course_length, self.options.repair)
            if self.stacking != "none" or any(self.offset) or self.yaw_deg:
                from layla_planner.placement import prepare_course

                course = prepare_course(
                    course, self.ranks[entry.layer], self.cell, self.stacking, self.offset, self.yaw_deg
                )
            result = plan_course(course, self.cell, self.robot, self.options, mold=self.mold)
        except PlanningError as e:
            out.update(status="failed", kind=e.kind, failure=e.reason, reason=e.what)
        except LaminateError as e:  # the file changed after it was checked
            out.update(status="failed", kind=Failure.BAD_FILE, failure="bad laminate file", reason=str(e))
        except Exception as e:  # a planner bug: report the course, keep planning the others
            out.update(
                status="failed",
                kind=Failure.INTERNAL,
                failure="internal error",
                reason=f"internal error in the planner: {type(e).__name__}: {e}",
                traceback=traceback.format_exc(),
            )
        else:
            import msgspec

            traj = result.trajectory
            try:
                # enc_hook: tolerate numpy scalars the planner may leave in TrajectoryInfo
                info = msgspec.to_builtins(traj.info, enc_hook=numpy_to_builtin)
            except Exception as e:
                out.update(
                    status="failed",
                    kind=Failure.INTERNAL,
                    failure="internal error",
                    reason=f"internal error in the planner's result: {type(e).__name__}: {e}",
                    traceback=traceback.format_exc(),
                )
            else:
                out.update(
                    ticks=traj.n, dt=traj.dt, **info, stage_times={k: float(v) for k, v in result.stage_times.items()}
                )
                if pre:
                    out["repairs"] = [f"{d.kind.value} (line {d.line}): {d.message}" for d in pre] + out["repairs"]
                from layla_planner.coverage import centerline_samples

                # design and laid centerlines for the gap report (popped before summary.json)
                out["_centerlines"] = (
                    np.asarray(result.course.points),
                    centerline_samples(result.fit.spline, float(result.fit.u[-1])),
                )
                path = self.csv_path(entry)
                if path is not None:
                    write_csv_atomic(traj, path)
                    out["file"] = path.name if self.out_is_dir else str(path)
        if out["status"] != "ok" and self.out_is_dir:
            stale = self.csv_path(entry)
            if stale is not None and stale.is_file():
                stale.unlink()
        out["wall_time"] = time.perf_counter() - t0
        return out


# Worker processes are started before the mold surface is built (their imports and robot model
# overlap with it); the planner follows with the tasks, pickled once, unpickled once per worker.
_WORKER: tuple[int, CoursePlanner] | None = None
_ROBOT: tuple[Any, Any] | None = None  # (cell, its robot model)


#: Modules the worker processes' fork server imports before it forks them.
_WORKER_PRELOAD = ("layla_planner.batch", "layla_planner.planner", "layla_planner.robot", "layla_planner.coverage")


def _init_worker(cell) -> None:
    """Worker start-up: import the planner and build the cell's robot model (pinocchio) once."""
    global _ROBOT
    import layla_planner.planner  # noqa: F401  (numpy, scipy: the imports take most of a start)

    _ROBOT = (cell, cell.robot_model())


def _worker_ready() -> int:
    return os.getpid()


def _worker_plan(token: int, planner_data: bytes, entries: list) -> list[dict[str, Any]]:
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
            max_workers=jobs, mp_context=ctx, initializer=_init_worker, initargs=(cell,)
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

    def shutdown(self, wait: bool = True) -> None:
        self._starter.join()
        self.executor.shutdown(wait=wait, cancel_futures=not wait)


def jobs_for(jobs: int, n: int) -> int:
    if jobs == 0:
        jobs = os.cpu_count() or 1
    return max(1, min(jobs, n))


def plan_all(
    planner: CoursePlanner,
    entries: list,
    jobs: int,
    progress: Callable[[dict[str, Any]], None] | None = None,
    pool: WorkerPool | None = None,
) -> list[dict]:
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
    from concurrent.futures import as_completed
    from concurrent.futures.process import BrokenProcessPool

    own = pool is None
    pool = pool or WorkerPool(jobs, planner.cell)
    data = pickle.dumps(planner)
    # a few courses per task (less traffic), enough tasks to keep every worker busy to the end
    size = max(1, min(4, len(entries) // (8 * pool.jobs)))
    chunks = [list(range(i, min(i + size, len(entries)))) for i in range(0, len(entries), size)]
    results: list[dict | None] = [None] * len(entries)
    try:
        futures = {pool.executor.submit(_worker_plan, id(data), data, [entries[i] for i in c]): c for c in chunks}
        for f in as_completed(futures):
            for i, r in zip(futures[f], f.result()):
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


def start_gaps(pool: WorkerPool | None, order: dict[int, list[int]], lines: dict):
    """The gap report of every layer: computed by the pool's workers, one layer per task, while
    this process prints the course report (without a pool: here, when asked for). Returns a
    function giving the :class:`~layla_planner.coverage.LayerGaps` in layer order."""
    if pool is None:
        return lambda: _layer_gaps_task(order, lines)
    futures = [
        pool.executor.submit(_layer_gaps_task, {la: courses}, {k: v for k, v in lines.items() if k[0] == la})
        for la, courses in order.items()
    ]
    return lambda: [g for f in futures for g in f.result()]


def totals(outcomes: list[dict]) -> dict[str, Any]:
    ok = [o for o in outcomes if o["status"] == "ok"]
    return {
        "requested": len(outcomes),
        "planned": len(ok),
        "failed": len(outcomes) - len(ok),
        "deposit_length": sum(o["length"] for o in ok),
        "deposit_time": sum(o["length"] / o["laydown_speed"] for o in ok if o["laydown_speed"] > 0),
        "duration": sum(o["duration"] for o in ok),
        "planning_time": sum(o["wall_time"] for o in outcomes),
        "speed_reduced": sum(1 for o in ok if o["laydown_speed"] < o["requested_speed"] * (1 - 1e-9)),
    }


def summary_json(
    outcomes: list[dict],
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
        "totals": {**totals(outcomes), "wall_time": wall, "jobs": jobs, "phase_times": phases or {}},
        "courses": outcomes,
        "gaps": gaps or [],
    }
    return msgspec.json.format(msgspec.json.encode(doc), indent=2) + b"\n"
