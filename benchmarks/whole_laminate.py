"""Whole-laminate benchmark: a file of N courses planned by `layla plan FILE -o DIR -j 0`.

    .venv/bin/python benchmarks/whole_laminate.py [--courses 1000] [--sample complexPath] [--repeat 3]

The laminate is written from a shipped sample's courses, repeated as further layers (stacked
plies on the same mold) until N courses; then the whole process — start-up, mold surface,
planning every course in one worker per CPU, CSVs and summary.json written — is timed from
outside. Printed per run: wall time; CPU time of the process and its workers (user + sys, the
figure a loaded machine does not inflate much, summed from /proc over the process tree, read
every 50 ms); the peak of the summed proportional set size (PSS) of the process tree, sampled
every 0.5 s (reading a worker's smaps_rollup walks its page tables: sampled every 50 ms with
every process's stat read to find the tree, this script took ~15 % of one of the two cores the
planning runs on); the load average before and after the run and this script's own CPU time;
the command's own phases (summary.json ``phase_times``:
reading and checking the file (with the planner's imports), mold surface, planning the courses, gap report, printed
report; the rest of the wall time is interpreter start-up and imports) and the per-course
planning stages (summed over the courses, CPU time of the planning thread: fit, path, search, joint path, time
law, ticks, collision, roller, defects, csv, other; a loaded machine's waiting not in them). Target (issue 11): 1000 courses
in ≤ 10 s on a 2-core machine, ≤ 300 MB.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def write_laminate(sample: Path, n: int, out: Path) -> None:
    body = [
        line
        for line in sample.read_text().splitlines()
        if line.strip() and not line.strip().lower().startswith("layer")
    ]
    lines, count, layer = [], 0, 0
    while count < n:
        layer += 1
        lines.append(f"Layer {layer}")
        for line in body:
            if line.strip().lower().startswith("course"):
                if count == n:
                    break
                count += 1
            lines.append(line)
    out.write_text("\n".join(lines) + "\n")


def _children(pid: int) -> list[int]:
    """The child processes of ``pid`` (from each of its threads' /proc children lists)."""
    out: list[int] = []
    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{tid}/children") as f:
                out.extend(int(c) for c in f.read().split())
    except OSError:  # ended meanwhile
        pass
    return out


def _tree(root: int) -> list[int]:
    """Process ``root`` and all its descendants (a fork server's workers are its children)."""
    tree, i = [root], 0
    while i < len(tree):
        tree.extend(_children(tree[i]))
        i += 1
    return tree


def _cpu_times(pids: list[int]) -> dict[int, float]:
    """The CPU time (user + sys, s) each of ``pids`` has used so far (from /proc)."""
    tick = os.sysconf("SC_CLK_TCK")
    used: dict[int, float] = {}
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        used[pid] = (int(fields[11]) + int(fields[12])) / tick
    return used


def _memory(pids: list[int]) -> tuple[int, int]:
    """Summed resident set and proportional set (bytes) of ``pids``. PSS counts a page shared
    by n processes (the libraries the workers share) 1/n in each, so its sum is the memory the
    tree really takes. Reading smaps_rollup walks a process's page tables (1–3 ms for a
    planning worker): it is read less often than the CPU times."""
    rss = pss = 0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/smaps_rollup") as f:
                for line in f:
                    if line.startswith("Rss:"):
                        rss += int(line.split()[1]) * 1024
                    elif line.startswith("Pss:"):
                        pss += int(line.split()[1]) * 1024
        except OSError:
            continue
    return rss, pss


#: The process tree's CPU times are read every CPU_PERIOD (s), its memory every MEMORY_PERIOD.
CPU_PERIOD = 0.05
MEMORY_PERIOD = 0.5


def run_once(f: Path, out: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    load_before = os.getloadavg()[0]
    t0 = time.perf_counter()
    cpu_self = time.process_time()
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli", "plan", str(f), "-q", "-j", "0", "-o", f"{out}/"],
        env=env,
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
    )
    peak_rss = peak_pss = 0
    used: dict[int, float] = {}  # CPU time of every process of the tree, as last seen
    t_mem = 0.0
    while proc.poll() is None:
        tree = _tree(proc.pid)
        used.update(_cpu_times(tree))
        if time.perf_counter() >= t_mem:
            rss, pss = _memory(tree)
            peak_rss, peak_pss = max(peak_rss, rss), max(peak_pss, pss)
            t_mem = time.perf_counter() + MEMORY_PERIOD
        time.sleep(CPU_PERIOD)
    wall = time.perf_counter() - t0
    monitor = time.process_time() - cpu_self
    # the workers are not all this process's children (a fork server's), so their CPU time is
    # summed from /proc; each process's last < 50 ms before it ended is missed. ``monitor``: this
    # process's own CPU time meanwhile (it shares the machine's cores with the planning)
    cpu = sum(used.values())
    doc = json.loads((out / "summary.json").read_text())
    stages: dict[str, float] = {}
    for c in doc["courses"]:
        for k, v in c.get("stage_times", {}).items():
            stages[k] = stages.get(k, 0.0) + v
    return {
        "wall": wall,
        "cpu": cpu,
        "rss": peak_rss / 2**20,
        "pss": peak_pss / 2**20,
        "load": os.getloadavg()[0],
        "load_before": load_before,
        "monitor": monitor,
        "totals": doc["totals"],
        "phases": doc["totals"].get("phase_times", {}),
        "stages": stages,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--courses", type=int, default=1000)
    p.add_argument("--sample", default="complexPath")
    p.add_argument("--repeat", type=int, default=1, help="runs (the spread is printed)")
    args = p.parse_args(argv)
    sample = ROOT / "layla_planner" / "data" / "laminates" / f"{args.sample}.txt"
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        f = Path(tmp) / "big.txt"
        write_laminate(sample, args.courses, f)
        for k in range(args.repeat):
            r = run_once(f, Path(tmp) / f"out{k}")
            runs.append(r)
            s = r["totals"]
            if k == 0:
                print(
                    f"{args.courses} courses of {args.sample}: {s['planned']} planned, {s['failed']} failed, "
                    f"{s.get('jobs')} jobs (0 = one per CPU: {os.cpu_count()})"
                )
            ph = r["phases"]
            rest = r["wall"] - sum(ph.values())
            print(
                f"  run {k + 1}: whole process {r['wall']:.1f} s (target ≤ 10 s), CPU {r['cpu']:.1f} s "
                f"(user+sys, all processes), peak memory {r['pss']:.0f} MB PSS (target ≤ 300 MB; RSS "
                f"{r['rss']:.0f} MB, shared pages counted in every process), summed over the processes, "
                f"load average {r['load_before']:.1f} before, {r['load']:.1f} after; this script's own "
                f"sampling {r['monitor']:.2f} s CPU"
            )
            print(
                "    phases (s): "
                + ", ".join(f"{k2} {v:.2f}" for k2, v in ph.items())
                + f", start-up/imports/exit {rest:.2f}"
            )
            n_ok = max(s["planned"], 1)
            print(
                "    per planned course (ms CPU): "
                + ", ".join(f"{k2} {v / n_ok * 1e3:.1f}" for k2, v in r["stages"].items())
                + f"; sum {sum(r['stages'].values()) / n_ok * 1e3:.1f}; whole course incl. CSV "
                f"{s['planning_time'] / max(s['requested'], 1) * 1e3:.1f} (wall)"
            )
    if len(runs) > 1:
        for key, label in (("wall", "whole process s"), ("cpu", "CPU s"), ("pss", "peak PSS MB")):
            vals = [r[key] for r in runs]
            print(f"  {label}: median {statistics.median(vals):.1f}, min {min(vals):.1f}, max {max(vals):.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
