"""Planner farm benchmark: a laminate of N courses queued on a daemon and planned by 1, 2, 3 … planner processes.

    .venv/bin/python benchmarks/planner_farm.py [--courses 1000] [--planners 1 2 3] [--sample complexPath]

For each number of planners: a fresh cell on this machine (:class:`layla_tools.localcell.Cell`:
real daemon and planner processes, peer mode on loopback, the farm's extra planners joining from
ports of their own), ``[commands] lookahead`` set to the whole laminate so the daemon plans
ahead without laying (no robot is connected: it holds), the laminate enqueued as ``layla
enqueue`` sends it, and the time taken until every course is ``ready`` (planned, checked by
the daemon and stored). Printed per run: wall time from the enqueue's answer to the last course
stored (by the queue's own time stamps), courses per second, the per-plan latency as the daemon saw it (from sending the request
to storing the checked answer: the queue's planning → ready transitions; p50, p90, max), how
many courses each planner planned, the CPU time of each planner and of the daemon (its worker
processes included), and the load average. The laminate is written as in
``benchmarks/whole_laminate.py`` (a shipped sample's courses repeated as further layers).

On a machine with fewer cores than planners (plus the daemon, which checks every trajectory)
the extra planners share the cores: the figures say what they bring there.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from whole_laminate import _tree_sample, write_laminate  # noqa: E402

from layla_daemon.queue import CourseQueue  # noqa: E402
from layla_planner.cell import load_cell  # noqa: E402
from layla_tools.client import course_data, send_enqueue  # noqa: E402
from layla_tools.localcell import Cell  # noqa: E402


def cpu_of(pid: int) -> float:
    """CPU time (user + sys, s) of process ``pid`` and its descendants so far."""
    return sum(_tree_sample(pid)[2].values())


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q * (len(s) - 1))))]


def run(laminate: Path, n_planners: int, work: Path, timeout: float) -> dict:
    from layla_planner.laminate import index_laminate
    from layla_planner.messages import CourseSpec

    with Cell(work) as c:
        with open(c.cell_file, "a") as f:
            f.write("\n[commands]\nlookahead = 100000\n")
        c.cell = load_cell(c.cell_file)
        planners = [c.start_planner(name="planner" if k == 0 else f"planner{k + 1}") for k in range(n_planners)]
        c.start_daemon(realtime=None)
        c.wait_for(lambda: len(c.status().planners) == n_planners, 120, f"{n_planners} planners seen by the daemon")
        idx = index_laminate(laminate)
        specs = [CourseSpec(source=str(laminate), layer=l, course=k) for l in idx.layers() for k in idx.courses(l)]
        items = course_data(specs, c.cell)
        cpu0 = {p.pid: cpu_of(p.pid) for p in planners}
        daemon = c.procs["daemon"]
        dcpu0 = cpu_of(daemon.pid)
        t_enq = time.perf_counter()
        _msg, ids = send_enqueue(c.cell, items, 120.0, session=c.session)
        t0 = time.perf_counter()
        t0_wall = time.time()  # the queue's clock
        end = t0 + timeout
        while True:
            counts = c.status().queue  # (the daemon counts twice a second)
            left = counts.get("queued", 0) + counts.get("planning", 0)
            if (not left and sum(counts.values()) >= len(ids)) or time.perf_counter() > end:
                break
            time.sleep(0.2)
        cpu = {p.pid: cpu_of(p.pid) - cpu0[p.pid] for p in planners}
        dcpu = cpu_of(daemon.pid) - dcpu0
        load = os.getloadavg()[0]
    q = CourseQueue(c.queue)
    try:
        latency, by = [], {}
        last = t0_wall
        for i in ids:
            h = q.history(i)
            last = max([last] + [t.at for t in h if t.to_state in ("ready", "failed")])
            sent = [t.at for t in h if t.to_state == "planning"]
            done = [t for t in h if t.to_state == "ready"]
            if sent and done:
                latency.append(done[-1].at - sent[-1])
                name = done[-1].reason.split(" in ", 1)[0].removeprefix("planned by ")
                by[name] = by.get(name, 0) + 1
        states = q.counts()
    finally:
        q.close()
    return {
        "n": len(ids),
        "enqueue": t0 - t_enq,
        "wall": last - t0_wall,
        "latency": latency,
        "by": by,
        "cpu": sorted(cpu.values(), reverse=True),
        "daemon_cpu": dcpu,
        "states": {k: v for k, v in states.items() if v},
        "load": load,
        "left": left,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--courses", type=int, default=1000)
    p.add_argument("--planners", type=int, nargs="+", default=[1, 2, 3], help="planner counts to run (default 1 2 3)")
    p.add_argument("--sample", default="complexPath", help="shipped laminate whose courses are repeated")
    p.add_argument("--timeout", type=float, default=1800.0, help="give up a run after this many seconds")
    args = p.parse_args(argv)
    sample = ROOT / "layla_planner" / "data" / "laminates" / f"{args.sample}.txt"
    print(f"{args.courses} courses of {args.sample}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "big.txt"
        write_laminate(sample, args.courses, f)
        base = None
        for n in args.planners:
            r = run(f, n, Path(tmp) / f"cell{n}", args.timeout)
            lat = r["latency"]
            base = base or r["wall"]
            print(
                f"  {n} planner{'s' if n > 1 else ' '}: {r['wall']:.1f} s for {r['n']} courses "
                f"({r['n'] / r['wall']:.1f} courses/s, {base / r['wall']:.2f}× the first run; enqueue "
                f"{r['enqueue']:.1f} s before), per-plan latency p50 {1e3 * statistics.median(lat):.0f} ms, "
                f"p90 {1e3 * pct(lat, 0.9):.0f} ms, max {1e3 * max(lat):.0f} ms"
                + (f"; {r['left']} NOT PLANNED (timeout)" if r["left"] else "")
            )
            print(
                "      courses per planner: "
                + ", ".join(str(v) for v in sorted(r["by"].values(), reverse=True))
                + "; CPU s per planner: "
                + ", ".join(f"{v:.1f}" for v in r["cpu"])
                + f"; daemon CPU {r['daemon_cpu']:.1f} s (checks in its workers included); queue {r['states']}; "
                f"load average {r['load']:.1f}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
