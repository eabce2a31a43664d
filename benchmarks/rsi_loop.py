"""The daemon's 4 ms reply path under load: daemon vs the RSI emulator for 60 s while the
planner plans a large laminate in parallel.

    python benchmarks/rsi_loop.py [--duration 60]

Prints receive→send latency p50/p99/p99.9/max (from the per-tick records), late replies (the
daemon's own > 4 ms), late cycles as the robot counted them, IPOC gaps, and the robot's Delay,
and the emulator's late cycles by cause: ``sensor`` (our reply reached its socket after the next
cycle began, by the kernel's receive time: a loop that did not read the packet in time counts
here, though the daemon's own receive→send latency never sees it) and ``host`` (the emulator
woke late: this machine's share).
Target on a 2-core machine: zero late packets, p99.9 ≤ 1 ms.
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from layla_tools.localcell import Cell


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0, help="seconds of streaming (default 60)")
    ap.add_argument("--no-load", action="store_true", help="do not plan a laminate in parallel")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="layla-rsi-bench-"))
    with Cell(work) as c:
        c.start_planner()
        c.start_daemon(realtime=50)  # as the systemd unit runs it
        emu = c.start_emulator_process()
        # enough courses for the duration (each ~5–8 s with its transfer)
        items = [(1, 6), (3, 5), (1, 7), (3, 6), (1, 8), (3, 7)] * max(1, int(args.duration // 40) + 1)
        c.enqueue(items)
        c.resume()  # the daemon holds until an operator says go
        load = None
        if not args.no_load:
            load = subprocess.Popen(
                [sys.executable, "-m", "cli", "plan", "ExampleAndreFlat", "--out", str(work / "plan"), "--quiet"],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        t0 = time.monotonic()
        loads = 0
        while time.monotonic() - t0 < args.duration:
            time.sleep(0.5)
            if load is not None and load.poll() is not None:  # keep the planner busy all along
                loads += 1
                load = subprocess.Popen(
                    [sys.executable, "-m", "cli", "plan", "ExampleAndreFlat", "--out", str(work / "plan"), "--quiet"],
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )
        if load is not None:
            load.kill()
        st = c.status()
        c.stop_emulator()
        cycles, late = emu.summary()
    lat = []
    for f in sorted(work.glob("records/run-*/*.csv")):
        with open(f) as fh:
            rows = list(csv.reader(fh))
        col = rows[0].index("latency_us")  # by name: the record has columns after it
        lat.extend(float(r[col]) for r in rows[1:])
    lat = np.array(lat)
    print(
        f"daemon vs emulator, {args.duration:.0f} s, planner load: {'no' if args.no_load else f'{loads + 1} whole-laminate plans'}"
    )
    print(f"  packets answered          {st.rsi.packets}")
    if lat.size:
        p = np.percentile(lat, [50, 99, 99.9])
        print(
            f"  receive→send latency      p50 {p[0]:.0f} µs   p99 {p[1]:.0f} µs   p99.9 {p[2]:.0f} µs   max {lat.max():.0f} µs"
            f"   (over {lat.size} course ticks)"
        )
        print(f"  target p99.9 ≤ 1000 µs    {'met' if p[2] <= 1000 else 'NOT met'}")
    print(f"  late replies (daemon)     {st.rsi.late_replies}")
    print(f"  late cycles (robot)       {late} of {cycles}")
    print(f"  IPOC gaps                 {st.rsi.ipoc_gaps}")
    print(f"  target zero late packets  {'met' if late == 0 and st.rsi.late_replies == 0 else 'NOT met'}")
    summary = (work / "emulator.log").read_text().strip().splitlines()
    print("  emulator: " + next((l for l in reversed(summary) if "jitter" in l), "?").strip())
    # "sensor": the reply reached the robot's socket after the next cycle began (its kernel
    # receive time): the daemon's share; "host": the emulator itself woke late (this machine's)
    print("  emulator: " + next((l for l in reversed(summary) if "by cause" in l), "?").strip())
    print(f"  courses done              {st.queue.get('done', 0)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
