"""Fault campaign: every fault scenario against real processes, judged by what the robot saw.

    python benchmarks/faults.py [--only NAME ...]

Each scenario starts a cell on loopback (planner, daemon, the RSI emulator as its own process
with its tick log), lays demo courses with the fault injected, and reads the emulator's log.
It prints one row per scenario:

* robot late — cycles the robot counted late (its log: no on-time reply);
* double steps — ticks where the robot applied a command step much larger than the steps
  before and after it (a skipped sample doubles one step), over the ticks it took (a sample
  skipped across held ticks counts);
* limits — largest share of the velocity / acceleration / jerk limits used by the applied
  commands (independent finite differences, held cycles excluded);
* data lost — jobs that ended without a record, or still 'executing';
* verdict — the jobs' final states, and the robot's end (running, stopped-ok, an error).
"""

from __future__ import annotations

import argparse
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from layla_tools.localcell import Cell  # noqa: E402
from layla_planner.cell import default_cell  # noqa: E402
from robot_view import robot_log  # noqa: E402  (the tests' oracle: the emulator's tick log)

ROBOT = default_cell().robot_model()
COURSES = [(1, 7), (3, 5)]


def _run(work: Path, emu_args: list[str], action=None, courses=COURSES, timeout: float = 90.0) -> dict:
    with Cell(work) as c:
        emu = c.start_all(emu_args, log=True)
        ids = c.enqueue(courses)
        c.resume()
        if action is not None:
            action(c)
        final = {"done", "deviated", "failed", "interrupted", "cancelled"}
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:  # every job final, or a fault holding the queue
            try:
                jobs = c.jobs()
                if all(jobs[i].state in final for i in ids):
                    break
            except Exception:
                pass  # the daemon is gone (SIGTERM scenario)
            try:
                st = c.status(timeout=2.0)
            except Exception:
                st = None  # the daemon was stopped (SIGTERM scenario)
            # a fault, or an operator's abort (paused), holding the queue with nothing being laid
            held = st is not None and (st.fault or (st.paused and st.state == "idle"))
            if (held and not any(jobs[i].state == "executing" for i in ids)) or (
                st is None and "daemon" not in c.procs
            ):
                time.sleep(1.0)
                break
            time.sleep(0.2)
        if "daemon" not in c.procs:
            c.start_daemon()  # read the queue as the restarted daemon sees it
        jobs = c.jobs()
        robot_end = emu.status if emu.proc.poll() is not None else "running"
        reason = emu.stop_reason or ""
        c.stop_emulator()
        log = robot_log(emu)
        lost = sum(
            1
            for i in ids
            if jobs[i].state == "executing"
            or (jobs[i].state in ("done", "deviated", "interrupted", "failed") and not jobs[i].record_dir)
        )
        return {"jobs": [jobs[i].state for i in ids], "robot": robot_end, "reason": reason, "log": log, "lost": lost}


def _sigterm(c: Cell) -> None:
    c.wait_deposit()
    p = c.procs.pop("daemon")
    p.send_signal(signal.SIGTERM)
    p.wait(30)


def _abort(c: Cell) -> None:
    c.wait_deposit()
    c.call("abort")


SCENARIOS = {
    "baseline": ([], None),
    "loss 1 %": (["--seed", "3", "--drop-in", "0.01", "--drop-out", "0.01"], None),
    "duplicates + reorder 1 %": (["--seed", "5", "--duplicate-out", "0.01", "--reorder", "0.01"], None),
    "replies lost 14 ms": (["--stall-at", "5.0", "--stall-kind", "replies", "--stall-for", "0.014"], None),
    "reply jitter 3 ms": (["--seed", "7", "--in-jitter", "3"], None),
    "axes blocked": (["--stall-after-laser", "1.0", "--stall-kind", "axes"], None),
    "link silent": (["--stall-at", "6.0", "--stall-kind", "link"], None),
    "operator abort": ([], _abort),
    "SIGTERM mid-course": ([], _sigterm),
}


def _judge(log) -> tuple[int, int, str]:
    late = log.late
    # a double step: a step between two commands the robot took much larger than both steps
    # around it — a skipped sample doubles one step. Counted over the ticks the robot took, so
    # a sample skipped across held (late) ticks counts too
    taken = log.cmd[~late]
    d = np.abs(np.diff(taken, axis=0)).max(axis=1)
    prev, nxt = np.r_[np.nan, d[:-1]], np.r_[d[1:], np.nan]
    with np.errstate(invalid="ignore"):
        doubles = int(np.sum((d > 1.6 * np.fmax(prev, nxt)) & (d > np.radians(1e-3))))
    use = log.usage(ROBOT)
    return int(late.sum()), doubles, " / ".join(f"{100 * u:.0f} %" for u in use.usage)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="*", help="run only these scenarios (names as printed)")
    args = ap.parse_args()
    rows = []
    for name, (emu_args, action) in SCENARIOS.items():
        if args.only and name not in args.only:
            continue
        t0 = time.monotonic()
        work = Path(tempfile.mkdtemp(prefix="layla-faults-"))
        try:
            r = _run(work, emu_args, action)
            late, doubles, limits = _judge(r["log"])
            verdict = ", ".join(r["jobs"]) + f"; robot {r['robot']}"
            rows.append((name, late, doubles, limits, r["lost"], verdict, r["reason"][:60]))
        except Exception as e:  # a scenario that breaks the harness is a finding too
            rows.append((name, -1, -1, "", -1, f"harness error: {e}"[:80], ""))
        print(f"{name}: done in {time.monotonic() - t0:.0f} s ({work})", file=sys.stderr, flush=True)
    head = ("scenario", "robot late", "double steps", "v / a / j of limits", "data lost", "verdict")
    w = [max(len(str(x[i])) for x in rows + [head]) for i in range(len(head))]
    print("  ".join(h.ljust(w[i]) for i, h in enumerate(head)))
    for r in rows:
        print("  ".join(str(r[i]).ljust(w[i]) for i in range(len(head))) + (f"  ({r[6]})" if r[6] else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
