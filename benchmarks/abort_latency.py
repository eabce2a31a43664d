"""How long `layla abort`, typed in a shell, takes to stop the robot.

    python benchmarks/abort_latency.py [--runs 20] [--busy]

A cell on loopback (planner, daemon, the RSI emulator) lays a demo course; mid-deposit the
benchmark runs ``layla abort --cell …`` as a new process, the way an operator does (the
``layla`` entry point's own code, with compiled bytecode as an installed package has it), and
measures:

* shell → answer: from starting the process to its answer on stdout. The daemon computes the
  stop on its loop and splices it at the first sample not yet sent *before* it replies, so the
  robot brakes from the next 4 ms packet after the answer (the end-to-end abort test checks
  that stop against the robot's log): this is the figure of the target;
* shell → exit: the process also closes its Zenoh session and the interpreter.

Then, where the time goes: the interpreter's start-up alone, and the steps of ``layla abort``
timed inside one process (imports, the parser, the cell file, the token, the Zenoh session to
the daemon, the query). ``--busy`` runs everything next to a process spinning on one core.

Target (issue 13): ≤ 100 ms from the shell; the stop within two cycles of reaching the daemon.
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

from layla_tools.localcell import Cell

REPO = Path(__file__).resolve().parents[1]
#: What the ``layla`` console script runs (``cli.main:main``).
ENTRY = "import sys; from cli.main import main; sys.exit(main())"

#: The steps of ``layla abort`` (cli.main → client_cmd.run_simple → layla_tools.client.call),
#: each timed; prints one JSON line of milliseconds.
STEPS = """
import json, sys, time
T = [time.perf_counter()]
import cli.main, cli.client_cmd, cli.common, layla_tools.client, layla_planner.bus
import layla_planner.cell, layla_planner.messages, layla_daemon.auth
T.append(time.perf_counter())
argv = ["abort", "--cell", sys.argv[1]]
modules = cli.main.command_modules(argv) if hasattr(cli.main, "command_modules") else None  # (older trees)
args = cli.main.build_parser(modules).parse_args(argv)
T.append(time.perf_counter())
cell = cli.common.load_cell_arg(args)
T.append(time.perf_counter())
msg = layla_tools.client.signed(cell, layla_planner.messages.Command())
T.append(time.perf_counter())
layla_tools.client.call(cell, "abort", msg, 5.0)
T.append(time.perf_counter())
names = ["imports", "parser", "cell file", "token", "Zenoh session to the daemon + query + close"]
print(json.dumps({n: 1e3 * (b - a) for n, a, b in zip(names, T, T[1:])}))
"""


def child_env(pycache: Path) -> dict[str, str]:
    """The environment of the timed processes: this tree first on the path, bytecode written
    and read (in ``pycache``, not the source tree) as an installed package has it."""
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    env["PYTHONPYCACHEPREFIX"] = str(pycache)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def timed_abort(cell_file: Path, env: dict[str, str]) -> tuple[float, float, int, str]:
    """(s to the answer on stdout, s to the exit, exit status, the answer) of one ``layla abort``."""
    t0 = time.monotonic()
    p = subprocess.Popen(
        [sys.executable, "-c", ENTRY, "abort", "--cell", str(cell_file)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        env=env,
        text=True,
    )
    assert p.stdout is not None
    first = p.stdout.readline()
    t_answer = time.monotonic() - t0
    rest = p.stdout.read()
    rc = p.wait()
    return t_answer, time.monotonic() - t0, rc, (first + rest).strip()


def _wall(argv: list[str], env: dict[str, str]) -> float:
    t0 = time.monotonic()
    subprocess.run(argv, capture_output=True, env=env)
    return time.monotonic() - t0


def _p90(xs: list[float]) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, round(0.9 * (len(s) - 1)))]


def _figures(xs: list[float]) -> str:
    return f"median {1e3 * statistics.median(xs):.0f} ms, p90 {1e3 * _p90(xs):.0f} ms, max {1e3 * max(xs):.0f} ms"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=20, help="aborts to time (default 20)")
    ap.add_argument("--busy", action="store_true", help="with a process spinning on one core all along")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="layla-abort-bench-"))
    env = child_env(work / "pycache")
    busy = None
    if args.busy:
        busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    answers: list[float] = []
    exits: list[float] = []
    failed = 0
    load0 = os.getloadavg()[0]
    try:
        with Cell(work) as c:
            c.start_all()
            c.wait_for(lambda: c.status().rsi.connected, 30, "the robot")
            for _ in range(2):  # bytecode written, caches warm (nothing is being laid: no motion)
                timed_abort(c.cell_file, env)
            for k in range(args.runs):
                (jid,) = c.enqueue([(3, 7)])
                c.resume()
                c.wait_deposit()
                t_answer, t_exit, rc, text = timed_abort(c.cell_file, env)
                final = c.wait_final([jid], 30)[jid]
                ok = rc == 0 and "stopping along the course" in text and final.state == "interrupted"
                failed += not ok
                answers.append(t_answer)
                exits.append(t_exit)
                print(
                    f"run {k + 1}: answer {1e3 * t_answer:.0f} ms, exit {1e3 * t_exit:.0f} ms (rc {rc}, "
                    f"job {final.state}: {text[:70]})",
                    file=sys.stderr,
                    flush=True,
                )
            # where the time goes, against the same daemon (idle: the query is answered at once)
            floor = [_wall([sys.executable, "-c", "pass"], env) for _ in range(args.runs)]
            steps: dict[str, list[float]] = {}
            for _ in range(args.runs):
                out = subprocess.run(
                    [sys.executable, "-c", STEPS, str(c.cell_file)], capture_output=True, text=True, env=env
                )
                if out.returncode != 0:
                    raise RuntimeError(f"the timed steps failed: {out.stderr.strip()[-500:]}")
                for name, ms in json.loads(out.stdout.strip().splitlines()[-1]).items():
                    steps.setdefault(name, []).append(ms)
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()
    load1 = os.getloadavg()[0]
    print(
        f"layla abort from the shell{' (next to a busy process)' if args.busy else ''}, {len(answers)} runs "
        f"mid-deposit, load average {load0:.1f} → {load1:.1f} on {os.cpu_count()} CPUs:"
    )
    print(f"  shell → answer (the stop is spliced before it): {_figures(answers)} (target ≤ 100 ms)")
    print(f"  shell → exit:                                   {_figures(exits)}")
    if failed:
        print(f"  {failed} run(s) did not stop the course as the answer said")
    print(f"  where the time goes (medians): Python start-up {1e3 * statistics.median(floor):.0f} ms", end="")
    for name, ms in steps.items():
        print(f", {name} {statistics.median(ms):.1f} ms", end="")
    print()
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
