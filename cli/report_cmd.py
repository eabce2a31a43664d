"""``layla report``: what the robot did against what was planned, from the daemon's records.

The module top level imports only the standard library (``layla --help`` imports it); numpy,
the planner and matplotlib are imported in :func:`run`. The analysis is
:mod:`layla_tools.report`, the figures :mod:`layla_tools.report_plots`.
"""

from __future__ import annotations
from typing import Any

import argparse
import json
import os
import subprocess
import time
from pathlib import Path

from .common import EXIT_FAILED, EXIT_OK, CommandError, add_selection_options, make_console, output_path

NAME = "report"
HELP = "accuracy report of executed courses: path, laydown speed, joints, RSI, laser (PNG + report.md)"

DESCRIPTION = """\
Turn the daemon's course records into a report: for every executed course, the executed TCP
path (forward kinematics of the actual joints) against the fitted course and the waypoints,
with the servo delay estimated from the data and removed; the laydown speed planned, commanded
and measured (Kalman-smoothed feedback) and the share of the deposit within ±1 % / ±0.5 %; the
joints' request, command and actual motion against their limits; RSI reply latency, late
replies, lost packets; the laser power against the power the measured speed needs.

RUN_DIR is a daemon run directory (records_dir/run-YYYYmmdd-HHMMSS), a records directory, a
'layla demo' directory or a single record CSV; several may be given. Of a directory holding
several runs only the newest is reported, unless --all. Each course is re-planned
from its laminate file with the cell it was laid with: --cell, else the nearest cell.toml in
or above the record's directory (a 'layla demo' directory has one), else the cell every
command finds ($LAYLA_CELL, ./cell.toml, /etc/layla/cell.toml, else the built-in one).

Output in --out: report.md (tables and figures), report.json (every figure, SI units), PNG
plots per course (top view, path error, laydown speed, laser, joint position / velocity /
acceleration, latency histogram, servo delay) and a summary table on the terminal.

--reference lays the two reference courses (circularPath, the single arc, and simplePath, the
S-course with an inflection point) on the RSI emulator first (two 'layla demo' runs, about a
minute) and compares them with the published results of the original system on a real KR 210."""

EPILOG = """\
examples:
  layla report layla-demo --out report/                      # the last demo
  layla report /var/lib/layla/records/run-20250101-120000 --layer 3 --course 5,6 --out r/
  layla report --reference --out reference/                  # lay and compare the reference courses

exit status: 0 every selected course reported, 1 some record could not be analysed (the others
are reported), 2 usage or input error (nothing to report, bad cell file)."""

#: Laminates laid by --reference (shipped samples), in report order.
REFERENCE_LAMINATES = ("circularPath", "simplePath")


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        NAME, help=HELP, description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("runs", nargs="*", metavar="RUN_DIR", help="run directory, records directory or record CSV")
    add_selection_options(
        p,
        layer_help="only records of these layers",
        course_help="only records of these courses (of --layer, or of any layer)",
    )
    p.add_argument(
        "--out", "-o", default="layla-report", metavar="DIR", help="output directory (default ./layla-report)"
    )
    p.add_argument("--cell", metavar="CELL.toml", help="cell the courses were laid with (default: see above)")
    p.add_argument(
        "--all",
        action="store_true",
        help="every run under each RUN_DIR (default: only the newest run in each, e.g. the last "
        "'layla demo' of a demo directory)",
    )
    p.add_argument("--no-plots", action="store_true", help="tables only (no matplotlib needed)")
    p.add_argument(
        "--reference",
        action="store_true",
        help="lay circularPath and simplePath on the emulator first and compare with the published real-robot results",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=150.0,
        metavar="S",
        help="--reference: give up on one emulated run after S seconds (default 150)",
    )
    p.set_defaults(func=run)
    return p


def find_cell_file(record: Path, levels: int = 3) -> Path | None:
    """The nearest ``cell.toml`` in the record's directory or up to ``levels`` above it."""
    d = record.resolve().parent
    for _ in range(levels + 1):
        f = d / "cell.toml"
        if f.is_file():
            return f
        if d.parent == d:
            break
        d = d.parent
    return None


def lay_reference(out: Path, console, timeout: float = 150.0, attempts: int = 2) -> list[Path]:
    """Lay the reference courses on the emulator (one ``layla demo`` each); their run directories.

    A run that fails (on a loaded machine the emulated robot can stop with an RSI timeout) is
    tried again, up to ``attempts`` times."""
    from layla_tools.processes import demo_argv

    dirs = []
    for name in REFERENCE_LAMINATES:
        for attempt in range(1, attempts + 1):
            d = out / "reference" / name
            d.mkdir(parents=True, exist_ok=True)
            log = d / "demo.out"
            console.print(f"laying {name} on the RSI emulator (layla demo, log {log}) …")
            t0 = time.monotonic()
            with open(log, "w") as f:
                try:
                    rc = subprocess.run(
                        demo_argv(d, f"layla-reference-{os.getpid()}", "--laminate", name, "--timeout", str(timeout)),
                        stdout=f,
                        stderr=subprocess.STDOUT,
                        timeout=timeout + 60,
                    ).returncode
                except subprocess.TimeoutExpired:
                    rc = -1
            runs = sorted((d / "records").glob("run-*"))  # the newest run: the directory may hold older ones
            laid = bool(runs) and any(
                json.loads(j.read_text()).get("outcome") == "done" for j in runs[-1].glob("L*_C*_job*.json")
            )
            if laid:
                if rc != 0:  # e.g. the emulator stopped on the way home after the course
                    console.print(f"  (the demo ended with exit {rc} after the course was laid; see {log})")
                break
            if attempt == attempts:
                raise CommandError(f"the emulated run of {name} failed (exit {rc}); see {log}", status=EXIT_FAILED)
            console.print(f"  the emulated run of {name} failed (exit {rc}, see {log}); trying again")
        console.print(f"  {name} laid in {time.monotonic() - t0:.0f} s")
        dirs.append(runs[-1])
    return dirs


def run(args) -> int:
    console = make_console()
    out = output_path(args.out, directory=True)
    runs = [Path(r) for r in args.runs]
    if not runs and not args.reference:
        raise CommandError("nothing to report: give RUN_DIR(s) or --reference")
    plots: Any = None
    if not args.no_plots:
        try:
            from layla_tools import report_plots as plots
        except ImportError as e:
            raise CommandError(f"the plots need matplotlib ({e}): pip install 'layla[report]', or use --no-plots")
    from layla_tools import report as rp
    from layla_planner.cell import find_cell_file as lookup_cell_file
    from layla_planner.cell import load_cell

    records = []
    for r in runs:
        found = rp.find_records(r)
        if not found:
            raise CommandError(f"{r}: no course records (L*_C*_job*.csv) found")
        if not args.all:
            found, older = rp.newest_run(found)
            if older:
                console.print(
                    f"{r}: the newest run, {found[0].parent}; {len(older)} older run(s) left out "
                    f"(--all to report them too)"
                )
        records += found
    out.mkdir(exist_ok=True)
    if args.reference:
        for d in lay_reference(out, console, args.timeout):
            records += rp.find_records(d)
    if args.layer or args.course:
        sel = []
        for f in records:
            js = f.with_suffix(".json")
            try:
                s = json.loads(js.read_text())
            except (OSError, ValueError):
                continue
            if (not args.layer or int(s.get("layer", -1)) in args.layer) and (
                not args.course or int(s.get("course", -1)) in args.course
            ):
                sel.append(f)
        if not sel:
            from layla_planner.laminate import _ranges

            raise CommandError(
                "no record of "
                + " ".join(
                    f"{k} {v}" for k, v in (("layer", _ranges(args.layer)), ("course", _ranges(args.course))) if v
                )
            )
        records = sel

    cells: dict[str, Any] = {}
    robots: dict[str, Any] = {}
    reports, failed = [], []
    for f in records:
        cell_file = Path(args.cell) if args.cell else find_cell_file(f)
        if cell_file is None:  # no cell file beside the records: the commands' lookup
            cell_file = lookup_cell_file(None).path
        ck = str(cell_file) if cell_file else ""
        if ck not in cells:
            cells[ck] = load_cell(cell_file)
            robots[ck] = cells[ck].robot_model()
        try:
            rep = rp.analyse_record(f, cells[ck], robots[ck])
        except (ValueError, OSError) as e:  # LaminateError, PlanningError are ValueErrors
            failed.append((f, str(e)))
            console.print(f"[red]{f}: cannot report this course: {e}[/red]")
            continue
        reports.append((rep, ck))
    if not reports:
        raise CommandError("no course could be analysed", status=EXIT_FAILED)

    course_reports = [r for r, _ in reports]
    images: dict[str, dict[str, str]] = {}
    run_images: dict[str, str] = {}
    if plots is not None:
        used: set[str] = set()
        for rep, _ in reports:
            base, k = rep.key, 2
            while rep.key in used:  # the same job of the same laminate in two runs
                rep.key = f"{base}_{k}"
                k += 1
            used.add(rep.key)
            images[rep.key] = plots.plot_course(rep, out)
        run_images["latency (all courses)"] = plots.plot_run_latency(course_reports, out)
    cell_note = ", ".join(sorted({ck or "the reference cell" for _, ck in reports}))
    context = (
        f"Generated {time.strftime('%Y-%m-%d %H:%M:%S')} by `layla report` from "
        f"{len({str(Path(r.csv).parent) for r in course_reports})} run directory(ies); courses re-planned "
        f"with {cell_note}."
    )
    (out / "report.md").write_text(rp.markdown(course_reports, images, run_images, context=context))
    (out / "report.json").write_text(
        json.dumps(
            {
                "run": rp.run_summary(course_reports),
                "reference": rp.reference_comparison(course_reports),
                "courses": [r.to_dict() for r in course_reports],
                "failed": [{"csv": str(f), "error": e} for f, e in failed],
            },
            indent=1,
            default=_json_default,
        )
    )
    _print_tables(console, course_reports, rp)
    console.print(
        f"report: {out / 'report.md'}"
        + (f" ({sum(len(v) for v in images.values()) + len(run_images)} figures)" if images else "")
    )
    return EXIT_FAILED if failed else EXIT_OK


def _json_default(o):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _print_tables(console, reports, rp) -> None:
    from rich.table import Table

    t = Table(title="what the robot did against the plan (deposit, servo delay removed)", title_justify="left")
    cols = (
        "course",
        "state",
        "delay\nms",
        "path error\nmean/max mm",
        "speed mm/s\nplanned→measured",
        "speed err\nmax mm/s",
        "within\n±1 %",
        "within\n±0.5 %",
        "late/resent/\nlost",
        "latency\np99 µs",
        "highest joint\nusage (actual)",
    )
    for c in cols:
        t.add_column(c, justify="left" if c.startswith(("course", "state", "highest")) else "right", no_wrap=True)
    short = {"velocity": "vel", "acceleration": "acc", "jerk": "jerk"}
    for r in reports:
        f = r.figures
        joint, kind = (f["limiting_joint_actual"].split(" ") + [""])[:2]
        t.add_row(
            f"{r.name} L{r.layer} C{r.course} #{r.job_id}",
            r.outcome,
            f"{f['delay'] * 1e3:.1f}",
            f"{f['path_error_mean'] * 1e3:.4f}/{f['path_error_max'] * 1e3:.4f}",
            f"{f['planned_speed'] * 1e3:.1f}→{f['measured_speed_mean'] * 1e3:.2f}",
            f"{f['speed_error_max'] * 1e3:.2f}",
            f"{f['speed_within_1pct'] * 100:.1f} %",
            f"{f['speed_within_05pct'] * 100:.1f} %",
            f"{f['late_replies']}/{f['resent_samples']}/{f['lost_packets']}",
            f"{f['latency_p99_us']:.0f}",
            f"{joint} {short.get(kind, kind)} {f['limiting_usage_actual']:.0f} %",
        )
    console.print(t)
    for r in reports:
        for w in r.warnings:
            console.print(f"[yellow]{r.key}: {w}[/yellow]")
    ref = rp.reference_comparison(reports)
    if ref:
        t = Table(title="against the published real-robot results (original system, real KR 210)", title_justify="left")
        for c in (
            "course",
            "published\nmean path\nerror mm",
            "measured\nmean path\nerror mm",
            "published\nmax speed\nerror mm/s",
            "measured\nmax speed\nerror mm/s",
            "measured without\nRSI events\nmm/s",
        ):
            t.add_column(c, justify="left" if c == "course" else "right", no_wrap=True)
        for x in ref:
            t.add_row(
                f"{x['course']} ({x['description']})",
                f"{x['published_path_error_mean'] * 1e3:.2f}",
                f"{x['path_error_mean'] * 1e3:.4f}",
                f"{x['published_speed_error_max'] * 1e3:.1f}",
                f"{x['speed_error_max'] * 1e3:.2f}",
                f"{x['speed_error_max_quiet'] * 1e3:.2f}",
            )
        console.print(t)
