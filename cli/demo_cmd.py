"""``layla demo``: the whole cell on loopback — emulator, planner and daemon — laying a sample.

Starts the RSI emulator (the robot), the planner and the daemon as separate processes, enqueues
both layers of the shipped ``demo`` laminate and two courses of the curved ``demoCurved`` sample
(:data:`CURVED`: one laid on the mold reconstructed from that file's waypoints, one −45° course
whose columns the export sorted independently, repaired as ``layla enqueue --repair`` does),
shows the live status (or progress lines), prints a summary of what was laid and stops
everything. Files go to ``./layla-demo/`` (cell file, queue, process logs, records).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path

from layla_tools.processes import (
    cell_running,
    free_udp_port,
    start_emulator,
    start_services,
    stop_processes,
    write_cell,
)

from .common import add_selection_options, output_path

#: The demo's cell name: fixed, so that a second terminal finds it (``--cell DIR/cell.toml``).
DEMO_CELL = "layla-demo"
#: The curved courses the demo lays after the flat laminate (with ``--repair``): a shipped
#: [+45/−45/0/90] laminate on a cylinder (R 0.3 m, heights terraced as design exports give them);
#: layer 1 course 3 is a +45° course over the curve, layer 2 course 2 a steered −45° course
#: exported with each column sorted on its own.
CURVED = ("demoCurved", ((1, 3), (2, 2)))


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="run the whole cell on loopback and lay a sample laminate (emulated robot)",
        description="Start the RSI emulator (a simulated KUKA KR C4), the planner and the daemon as "
        "separate processes on loopback, enqueue the shipped demo laminate (two layers, "
        "six flat courses) and two courses on a curved mold (the demoCurved sample: one "
        "laid on the mold reconstructed from its waypoints, roller normal to it; one -45° "
        "course whose export sorted each column on its own, repaired as 'layla enqueue "
        "--repair' does), follow the deposition and print a summary. --laminate or "
        "--layer lay only that laminate (layers), without the curved courses. Nothing to install "
        "beside LayLa; files go to ./layla-demo/. The cell is named layla-demo: watch it "
        "from another terminal with 'layla status --cell layla-demo/cell.toml' (or 'layla "
        "view --live --cell ...'); 'layla report layla-demo' reports the last run.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--laminate", metavar="FILE", help="laminate to lay instead (default: the shipped demo and the curved courses)"
    )
    add_selection_options(p, layer_help="layers to lay", course_help=None, short=False)
    p.add_argument("--dir", default="layla-demo", metavar="DIR", help="working directory (default ./layla-demo)")
    p.add_argument("--timeout", type=float, default=180.0, metavar="S", help="give up after S seconds (default 180)")
    p.add_argument("--plain", action="store_true", help="progress lines instead of the live view")
    p.add_argument(
        "--name",
        default=DEMO_CELL,
        metavar="NAME",
        help=f"cell name (default {DEMO_CELL}: 'layla status --cell DIR/cell.toml' attaches from "
        "another terminal; give another name to run two demos at once)",
    )
    p.set_defaults(func=run)


def _last_line(log: Path) -> str:
    try:
        lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1] if lines else ""


def _wait_daemon(s, keys, procs: dict[str, subprocess.Popen], work: Path, timeout: float = 30.0) -> None:
    """Until the daemon answers ``status``; a planner or daemon that exited meanwhile (e.g. a
    demo of the same name already running) is reported with the last line of its log."""
    from layla_planner import bus
    from layla_planner.messages import Empty, Status

    from .common import CommandError

    t_end = time.monotonic() + timeout
    while True:
        for name, p in procs.items():
            if p.poll() is not None:
                log = work / f"{name}.log"
                raise CommandError(f"the {name} process exited ({p.returncode}): {_last_line(log)} (log: {log})", 1)
        try:
            bus.call(s, keys.cmd("status"), Empty(), Status, timeout=min(2.0, max(t_end - time.monotonic(), 0.1)))
            return
        except bus.BusTimeout:
            if time.monotonic() >= t_end:
                raise


def curved_items():
    """CourseSpecs of the :data:`CURVED` courses, in laying order."""
    from layla_planner.messages import CourseSpec

    from .common import resolve_laminate

    name, courses = CURVED
    src = str(resolve_laminate(name).resolve())
    return [CourseSpec(source=src, layer=la, course=c) for la, c in courses]


def run(args) -> int:
    from layla_planner import bus
    from layla_planner.cell import load_cell
    from layla_planner.messages import FINAL_STATES, Command, CommandReply, Empty, Status

    from .client_cmd import call, course_data, expand, send_enqueue, signed
    from .common import CommandError, is_terminal, make_console
    from layla_tools.status_view import render, status_line

    console = make_console()
    if cell_running(args.name):  # its clients would talk to that daemon, not to ours
        raise CommandError(
            f"a cell named {args.name!r} is already running on this machine (another "
            f"'layla demo'?): watch it with 'layla status --cell DIR/cell.toml', or give this "
            f"demo another --name"
        )
    work = output_path(args.dir, directory=True, option="--dir").resolve()
    work.mkdir(exist_ok=True)
    records = work / "records"
    queue = work / "queue.sqlite"
    for f in (queue, Path(str(queue) + "-wal"), Path(str(queue) + "-shm")):
        f.unlink(missing_ok=True)
    rsi_port = free_udp_port()
    cell_file = work / "cell.toml"
    write_cell(cell_file, args.name, rsi_port, records, queue)
    cell = load_cell(cell_file)
    items = expand([args.laminate or "demo"], args.layer, None, False)
    curved = [] if (args.laminate or args.layer) else curved_items()
    what = f"{len(items)} courses of {Path(items[0].source).name}"
    if curved:
        what += f" and {len(curved)} curved ones of {Path(curved[0].source).name} (one repaired)"
    console.print(f"LayLa demo: {what} on an emulated KUKA KR 210 (RSI on UDP 127.0.0.1:{rsi_port}); files in {work}")
    t0 = time.monotonic()
    procs = start_services(work, cell_file, records, queue)
    keys = bus.Keys(cell.name)
    ok = False
    st = None
    try:
        with bus.session(cell.zenoh, cell=cell.name, role="client") as s:
            _wait_daemon(s, keys, procs, work)
            console.print(
                f"watch it from another terminal:  layla status --cell {cell_file}\n"
                f"                             or  layla view --live --cell {cell_file}"
            )
            start_emulator(procs, work, rsi_port)  # the robot starts RSI
            data = course_data(items, cell) + course_data(curved, cell, repair=True)
            _msg, ids = send_enqueue(cell, data, 30.0, session=s)
            ids = set(ids)
            # the daemon holds until an operator says go: the demo is that operator
            call(cell, "resume", signed(cell, Command()), 10.0, session=s)
            live = None
            if is_terminal() and not args.plain:
                from rich.live import Live

                live = Live(console=console, refresh_per_second=6)
                live.start()
            last_line = 0.0
            try:
                while time.monotonic() - t0 < args.timeout:
                    for name, p in procs.items():
                        if p.poll() is not None:
                            log = work / f"{name}.log"
                            raise CommandError(
                                f"the {name} process exited ({p.returncode}): {_last_line(log)} (log: {log})", 1
                            )
                    st = bus.call(s, keys.cmd("status"), Empty(), Status, timeout=5.0)
                    if live is not None:
                        live.update(render(st))
                    elif time.monotonic() - last_line >= 1.0:
                        print(status_line(st), flush=True)
                        last_line = time.monotonic()
                    finished = sum(st.queue.get(k, 0) for k in FINAL_STATES)
                    if finished >= len(ids) and st.state == "idle" and not st.current:
                        ok = True
                        break
                    time.sleep(0.2)
            finally:
                if live is not None:
                    live.stop()
            jobs = bus.call(s, keys.cmd("queue"), Empty(), CommandReply, timeout=5.0).jobs
    finally:
        codes = stop_processes(procs)
    elapsed = time.monotonic() - t0
    return _summary(console, jobs, records, elapsed, ok, codes, work, args.timeout)


def _summary(console, jobs, records: Path, elapsed: float, ok: bool, codes, work: Path, timeout: float) -> int:
    from rich.table import Table
    from layla_planner.messages import LAID_STATES, JobState

    t = Table(title="what was laid", title_justify="left")
    for c in (
        "job",
        "file",
        "layer",
        "course",
        "state",
        "normals",
        "planned mm/s",
        "measured mm/s",
        "max speed err mm/s",
        "max TCP lag mm",
        "late (robot)",
        "latency p99 µs",
    ):
        t.add_column(c, justify="left" if c in ("file", "state", "normals") else "right")
    repaired = []
    n_done = 0
    for j in jobs:
        summ = None
        if j.record_dir:
            f = Path(j.record_dir) / f"L{j.layer}_C{j.course}_job{j.id}.json"
            if f.exists():
                summ = json.loads(f.read_text())
        n_done += j.state in LAID_STATES  # deviated: laid, outside a tolerance
        name = Path(j.source).stem
        if summ:
            # where the roller's normals came from (the mold), and a mark on a repaired course
            normals = summ.get("normals_source", "") + (" (repaired)" if summ.get("repairs") else "")
            repaired += [f"  job {j.id} {name} L{j.layer} C{j.course} repaired: {r}" for r in summ.get("repairs", [])]
            t.add_row(
                str(j.id),
                name,
                str(j.layer),
                str(j.course),
                j.state,
                normals,
                f"{summ['planned_speed'] * 1e3:.1f}",
                f"{summ['measured_speed_mean'] * 1e3:.2f}",
                f"{summ['speed_error_max'] * 1e3:.2f}",
                f"{summ['tcp_tracking_error_max'] * 1e3:.2f}",
                str(summ.get("robot_late", summ["late_replies"])),
                f"{summ['latency_p99_us']:.0f}",
            )
        else:
            t.add_row(str(j.id), name, str(j.layer), str(j.course), j.state, "", "", "", "", "", "", "")
    console.print(t)
    for line in repaired:
        console.print(line, soft_wrap=True, highlight=False, markup=False)  # "(x[n−1−i], y[i])" is no markup
    for j in jobs:
        if j.state != JobState.DONE:
            console.print(
                f"  job {j.id} {Path(j.source).stem} L{j.layer} C{j.course} {j.state}: {j.reason}", markup=False
            )
    console.print(f"{n_done} of {len(jobs)} courses laid in {elapsed:.1f} s; records in {records}")
    console.print(f"accuracy report of this run: layla report {work} --out {work / 'report'}")
    bad = {k: v for k, v in codes.items() if v not in (0, None, -15)}
    if bad:
        console.print(f"process exit codes: {bad} (logs in {work})")
    if not ok:
        console.print(f"[red]the demo did not finish within {timeout:.0f} s[/red] (logs in {work})")
        return 1
    return 0 if n_done == len(jobs) else 1
