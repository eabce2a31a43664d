"""How long `layla abort`, typed in a shell, takes to stop the robot.

    python benchmarks/abort_latency.py [--runs 3]

A cell on loopback (planner, daemon, the RSI emulator with its tick log) lays a demo course;
mid-deposit the benchmark runs ``layla abort --cell …`` as a new process, the way an operator
does, and measures:

* shell → reply: the wall time of the ``layla abort`` process (start-up, Zenoh session, the
  query; the daemon splices the stop before it replies);
* the daemon computes the stop on its loop and splices it at the first sample not yet sent
  before it replies, so the robot brakes from the next packet after the reply (the end-to-end
  abort test checks that stop against the robot's log).

Target (issue 13): ≤ 100 ms from the shell; the stop within two cycles of reaching the daemon.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from layla_tools.localcell import Cell  # noqa: E402


def _wall(argv: list[str]) -> float:
    t0 = time.monotonic()
    subprocess.run(argv, capture_output=True)
    return time.monotonic() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3, help="aborts to time (default 3)")
    args = ap.parse_args()
    walls = []
    work = Path(tempfile.mkdtemp(prefix="layla-abort-bench-"))
    with Cell(work) as c:
        c.start_all()
        c.wait_for(lambda: c.status().rsi.connected, 30, "the robot")
        for k in range(args.runs):
            (jid,) = c.enqueue([(3, 7)])
            c.resume()
            c.wait_deposit()
            t0 = time.monotonic()
            p = subprocess.run(
                [sys.executable, "-m", "cli", "abort", "--cell", str(c.cell_file)], capture_output=True, text=True
            )
            walls.append(time.monotonic() - t0)
            c.wait_final([jid], 30)
            print(
                f"run {k + 1}: layla abort {1e3 * walls[-1]:.0f} ms (rc {p.returncode}: "
                f"{(p.stdout or p.stderr).strip()[:90]})",
                file=sys.stderr,
                flush=True,
            )
    print(
        f"layla abort from the shell: median {1e3 * statistics.median(walls):.0f} ms, "
        f"max {1e3 * max(walls):.0f} ms over {len(walls)} runs (target ≤ 100 ms); the daemon splices "
        "the stop before it replies, so the robot brakes from the next packet after the reply"
    )
    # where the time goes: the interpreter alone, and the CLI's imports up to the verb
    floor = [_wall([sys.executable, "-c", "pass"]) for _ in range(args.runs)]
    imports = [
        _wall(
            [
                sys.executable,
                "-c",
                "import cli.main, cli.client_cmd, layla_tools.client, "
                "layla_planner.bus, layla_planner.cell, layla_planner.messages",
            ]
        )
        for _ in range(args.runs)
    ]
    print(
        f"  of which: Python start-up {1e3 * statistics.median(floor):.0f} ms, + imports "
        f"{1e3 * (statistics.median(imports) - statistics.median(floor)):.0f} ms; the rest is the cell file, "
        "the Zenoh session (open, find the daemon, close) and the query"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
