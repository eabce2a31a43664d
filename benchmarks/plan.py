"""Planner benchmark: plan every course of sample laminates, print stage and course times and memory.

    .venv/bin/python benchmarks/plan.py [FILE ...] [--layer L] [--limit N] [--speed V] [--no-memory]

FILE is a laminate file or the name of a shipped sample (default: ExampleAndreFlat and
simplePath). Every selected course is planned once untimed (warm-up: imports, first-call costs,
caches), then once timed — per stage (``PlanResult.stage_times``: fit, path, search, joint path,
time law, ticks) and in total — and finally once more under ``tracemalloc`` for the peak of
Python/numpy allocations (a separate pass because tracing slows planning down). The process's
peak resident set (``getrusage`` maxrss, including the interpreter and libraries) is printed too.

Targets (issue 2, §8): full pipeline ≤ 10 ms median per course, ≤ 300 MB peak memory.
Courses the planner rejects (PlanningError, e.g. "waypoints too jagged") count as failed; their
time to rejection is listed separately. Any other exception is a planner bug and is listed with
the head of its traceback.
"""

from __future__ import annotations

import argparse
import collections
import gc
import os
import resource
import statistics
import sys
import time
import traceback
import tracemalloc

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

t_import = time.perf_counter()
from cli.common import resolve_laminate  # noqa: E402
from layla_planner.cell import load_cell  # noqa: E402
from layla_planner.laminate import index_laminate  # noqa: E402
from layla_planner.pathsearch import PlanningError  # noqa: E402
from layla_planner.planner import PlanOptions, plan_course  # noqa: E402

t_import = time.perf_counter() - t_import

STAGES = ("fit", "path", "search", "joint path", "time law", "ticks")
TARGET_MEDIAN_MS = 10.0
TARGET_PEAK_MB = 300.0
DEFAULT_FILES = ("ExampleAndreFlat.txt", "simplePath.txt")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "files",
        nargs="*",
        metavar="FILE",
        help=f"laminate files or shipped sample names (default: {' '.join(DEFAULT_FILES)})",
    )
    p.add_argument("--layer", type=int, help="only this layer of every file")
    p.add_argument("--limit", type=int, metavar="N", help="plan at most N courses in total")
    p.add_argument("--speed", type=float, metavar="V", help="laydown speed, m/s (default: cell's)")
    p.add_argument("--cell", help="cell configuration file")
    p.add_argument("--no-memory", action="store_true", help="skip the tracemalloc pass")
    return p.parse_args(argv)


def load_courses(files, layer, limit):
    courses = []
    t0 = time.perf_counter()
    for name in files:
        index = index_laminate(resolve_laminate(name))
        entries = index.select(layer) if layer is not None else list(index)
        for e in entries:
            if limit is not None and len(courses) >= limit:
                break
            courses.append((os.path.basename(index.source), index.read(e)))
    return courses, time.perf_counter() - t0


def plan_all(courses, cell, robot, options):
    """Plan each course once: list of (status, total_s, stage_times, detail)."""
    out = []
    for src, c in courses:
        t0 = time.perf_counter()
        try:
            r = plan_course(c, cell, robot, options)
        except PlanningError as e:
            out.append(("failed", time.perf_counter() - t0, {}, e.reason))
        except Exception as e:  # a planner bug
            head = " / ".join(h.strip() for h in traceback.format_exc().strip().splitlines()[-3:])
            out.append(("error", time.perf_counter() - t0, {}, f"{type(e).__name__}: {e} | {head}"))
        else:
            out.append(("ok", time.perf_counter() - t0, dict(r.stage_times), ""))
    return out


def ms(x: float) -> str:
    return f"{x * 1e3:8.2f}"


def verdict(ok: bool) -> str:
    return "MET" if ok else "NOT MET"


def main(argv=None) -> int:
    args = parse_args(argv)
    files = args.files or list(DEFAULT_FILES)
    t_all = time.perf_counter()
    cell = load_cell(args.cell)
    t0 = time.perf_counter()
    robot = cell.robot_model()
    t_robot = time.perf_counter() - t0
    courses, t_read = load_courses(files, args.layer, args.limit)
    if not courses:
        print("no courses selected", file=sys.stderr)
        return 2
    options = PlanOptions(speed=args.speed)

    print(
        f"LayLa planner benchmark — {len(courses)} courses from {', '.join(files)}"
        + (f", layer {args.layer}" if args.layer is not None else "")
    )
    print(
        f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs; imports {t_import:.2f} s, "
        f"robot model {t_robot * 1e3:.0f} ms, index + parse {t_read * 1e3:.0f} ms"
    )

    # warm-up: every course once, untimed (first calls, caches, lazy imports inside the planner)
    t0 = time.perf_counter()
    plan_all(courses, cell, robot, options)
    t_warm = time.perf_counter() - t0
    gc.collect()
    t0 = time.perf_counter()
    runs = plan_all(courses, cell, robot, options)
    t_timed = time.perf_counter() - t0

    ok = [r for r in runs if r[0] == "ok"]
    failed = [r for r in runs if r[0] == "failed"]
    errors = [(c, r) for c, r in zip(courses, runs) if r[0] == "error"]
    print(
        f"\nplanned {len(ok)} of {len(runs)} courses; {len(failed)} rejected by the planner, "
        f"{len(errors)} crashed (warm-up pass {t_warm:.2f} s, timed pass {t_timed:.2f} s)"
    )
    reasons = collections.Counter(r[3] for r in failed)
    for reason, n in reasons.most_common():
        print(f"  rejected: {n:4d} × {reason}")
    for (src, c), r in errors:
        print(f"  CRASH {src} layer {c.layer} course {c.course}: {r[3]}")

    def med_max(vals) -> str:
        vals = list(vals)
        return f"median {statistics.median(vals) * 1e3:7.2f} ms, max {max(vals) * 1e3:7.2f} ms"

    if ok:
        total_ok = sum(r[1] for r in ok)
        print(f"\nper stage over the {len(ok)} planned courses (ms):")
        print(f"  {'stage':<12}{'median':>8}{'max':>9}{'share':>8}")
        for st in STAGES:
            vals = [r[2].get(st, 0.0) for r in ok]
            print(f"  {st:<12}{ms(statistics.median(vals))}{ms(max(vals)):>9}{100 * sum(vals) / total_ok:7.1f}%")
        other = [r[1] - sum(r[2].values()) for r in ok]
        print(f"  {'(other)':<12}{ms(statistics.median(other))}{ms(max(other)):>9}{100 * sum(other) / total_ok:7.1f}%")
        med_ms = statistics.median(r[1] for r in ok) * 1e3
        print("\nper course, full pipeline (fit → frames → IK → graph search → time law → 4 ms ticks):")
        print(
            f"  planned  courses: {med_max(r[1] for r in ok)}, "
            f"mean {statistics.fmean(r[1] for r in ok) * 1e3:7.2f} ms"
            f"   target ≤ {TARGET_MEDIAN_MS:g} ms median: {verdict(med_ms <= TARGET_MEDIAN_MS)}"
        )
    else:
        print("\nno course planned: no stage figures")
    if failed:
        print(f"  rejected courses: {med_max(r[1] for r in failed)} (time to rejection)")
    print(f"  all      courses: {med_max(r[1] for r in runs)}")

    print("\nmemory:")
    if not args.no_memory:
        gc.collect()
        tracemalloc.start()
        t0 = time.perf_counter()
        plan_all(courses, cell, robot, options)
        t_mem = time.perf_counter() - t0
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        peak_mb = peak / 2**20
        print(
            f"  tracemalloc peak while planning every course: {peak_mb:8.1f} MB   (pass {t_mem:.1f} s)"
            f"   target ≤ {TARGET_PEAK_MB:g} MB: {verdict(peak_mb <= TARGET_PEAK_MB)}"
        )
    rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    rss_mb = rss_kb / 1024
    print(
        f"  process peak RSS (getrusage maxrss, incl. interpreter + libraries): {rss_mb:8.1f} MB"
        f"   target ≤ {TARGET_PEAK_MB:g} MB: {verdict(rss_mb <= TARGET_PEAK_MB)}"
    )
    print(f"\ntotal benchmark time {time.perf_counter() - t_all:.1f} s")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
