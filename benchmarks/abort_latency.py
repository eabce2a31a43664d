"""How long `layla abort`, typed in a shell, takes to stop the robot.

    python benchmarks/abort_latency.py [--runs 3]

A cell on loopback (planner, daemon, the RSI emulator with its tick log) lays a demo course;
mid-deposit the benchmark runs ``layla abort --cell …`` as a new process, the way an operator
does, and measures:

* shell → reply: the wall time of the ``layla abort`` process (start-up, Zenoh session, the
  query; the daemon splices the stop before it replies);
* stop → robot: from the daemon's reply to the first robot tick that applied a stop sample,
  in robot cycles (the emulator's log; the daemon computes the stop on its loop and splices it
  at the first sample not yet sent).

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

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from layla_daemon.localcell import Cell  # noqa: E402
from robot_view import robot_log  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3, help="aborts to time (default 3)")
    args = ap.parse_args()
    walls, cycles = [], []
    work = Path(tempfile.mkdtemp(prefix="layla-abort-bench-"))
    with Cell(work) as c:
        c.start_planner()
        c.start_daemon()
        for k in range(args.runs):
            emu = c.start_emulator_process(log=True)
            c.wait_for(lambda: c.status().rsi.connected, 30, "the robot")
            if c.status().fault_kind:
                c.call("reset", __import__("layla_planner.messages", fromlist=["ResetRequest"]).ResetRequest(
                    fault=c.status().fault_kind))
            (jid,) = c.enqueue([(3, 7)])
            c.resume()
            c.wait_for(lambda: (s := c.status()).current is not None and s.current.phase == "deposit"
                       and s.current.s > 0.05, 60, "the deposit")
            t0 = time.monotonic()
            p = subprocess.run([sys.executable, "-m", "cli", "abort", "--cell", str(c.cell_file)],
                               capture_output=True, text=True)
            t_reply = time.monotonic()
            walls.append(t_reply - t0)
            job = c.wait_final([jid], 30)[jid]
            time.sleep(0.5)
            c.stop_emulator()
            log = robot_log(emu)
            csv = c.record_csv(job)
            stop_rows = np.flatnonzero(csv["phase"] == "stop")
            # robot ticks between the last course sample the daemon sent and the first stop
            # sample the robot applied (the stop goes out with the reply to the next packet)
            first_stop_ipoc = csv["ipoc"][stop_rows[0]] if stop_rows.size else None
            if first_stop_ipoc is not None:
                applied = int(np.flatnonzero(log.ipoc > first_stop_ipoc)[0])
                cycles.append(applied - int(np.flatnonzero(log.ipoc == first_stop_ipoc)[0]))
            print(f"run {k + 1}: layla abort {1e3 * walls[-1]:.0f} ms (rc {p.returncode}: {p.stdout.strip()[:80]})",
                  file=sys.stderr, flush=True)
    print(f"layla abort from the shell: median {1e3 * statistics.median(walls):.0f} ms, "
          f"max {1e3 * max(walls):.0f} ms over {len(walls)} runs (target ≤ 100 ms)")
    if cycles:
        print(f"first stop sample applied by the robot {max(cycles)} cycle(s) after the daemon sent it "
              "(the stop is spliced at the first sample not yet sent)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
