"""``layla plan``: plan courses of a laminate file offline, write trajectory CSVs, print a report.

The module top level imports only the standard library (``layla --help`` imports it); the planner
is imported in :func:`run`. The batch planning itself (one course per call, the worker pool, the
summary.json document) is :mod:`layla_planner.batch`; this module parses, calls it and prints.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    from layla_planner.batch import CourseOutcome

from .common import (
    add_cell_option,
    add_selection_options,
    EXIT_FAILED,
    EXIT_OK,
    CommandError,
    debug_enabled,
    is_terminal,
    one_blas_thread,
    laydown_speed,
    make_console,
    output_path,
    positive_mm,
)

NAME = "plan"
HELP = "plan courses of a laminate into 4 ms joint trajectories (CSV) and print a report"

DESCRIPTION = """\
Plan courses of a laminate file offline: fit each tow centerline, find a continuous joint path
and a constant laydown speed within the robot's joint velocity, acceleration and jerk limits,
and sample the trajectory at every 4 ms RSI tick. Prints a report per course.

Selection: --layer L --course C plans one course; omit --course to plan every course of the
layer; omit --layer to plan the whole laminate (--course alone looks the numbers up in every
layer). Numbers are those of the file's 'Layer N' / 'Course M' headers; both options take 5,
1-4 or 1,3,7-9 and may be repeated, as in every layla command that selects courses
(--layer 1,3 --course 1-3,7: courses 1-3 and 7 of layers 1 and 3).

Output (--out): for one course, PATH.csv receives the trajectory, columns
t,phase,a1,a2,a3,a4,a5,a6,laser (t in s from 0 at 4 ms, phase approach/deposit/retract, joints
in rad in the KUKA axis convention, laser power as a fraction of nominal in [0, 1]). For several
courses (or when PATH is an existing directory) PATH is a directory receiving L{layer}_C{course}.csv
per planned course and summary.json (per course: status, reason if failed, every planning
figure in SI units, repairs applied; totals; cell and speed used; gaps per layer). A stale
L*_C*.csv of a course that now fails is removed. Without --out only the report is printed.

Export defects (see 'layla check'): a course whose x column is stored in reverse order relative
to y (e.g. each column sorted on its own), one shorter than process.min_course_length, or one
that comes back on itself is not laid, and the report names the defect with file and line.
--repair applies the repairs that are certain (re-pairing the columns, dropping duplicate
waypoints) and lists each. Gaps: for every layer the report (and summary.json) gives how much
smoothing changes the distance between neighbouring planned courses against the design (max,
rms, where); --plot MAP.png draws it.

Stacking and placement: the courses of the k-th layer of the file (k-th distinct 'Layer' header,
whatever its number) are raised by (k-1) x the cell's process.ply_thickness along the mold normal
(--stacking auto: when the file does not already carry it, as in a flat file; ply: always; none:
never). --offset X Y Z (m) and --yaw DEG move the laminate on the table: waypoints are rotated by
DEG about the laminate frame's z axis, then shifted by X Y Z in the laminate frame.

Whole laminate (--sequence): plans every selected course (a reach report lists the courses the
robot cannot lay in this placement, and where), orders each layer's courses for the shortest
transfers (nearest neighbour + 2-opt on the ruckig transfer times; --allow-reverse lets a course
be laid in either direction), plans every transfer so that the tool clears the mold (retract,
move, descend; every 4 ms sample checked against the mold box) and prints the timeline:
deposition, transfers, total, share of time laying tow, and the saving against the file order.
--out FILE.json writes the sequence with every transfer; --out DIR/ writes DIR/sequence.json,
the course CSVs as laid (L{layer}_C{course}.csv) and each transfer (transfer_NNN.csv: t,a1..a6)."""

EPILOG = """\
examples:
  layla plan simplePath                                  # shipped sample, report only
  layla plan simplePath --out simple.csv
  layla plan ExampleAndreFlat --layer 1 --course 5 --speed 0.2 --out l1c5.csv
  layla plan ExampleAndreFlat --layer 2 --out plans/     # a whole layer
  layla plan part.txt --cell cell.toml --jobs 2 --out plans/
  layla plan ExampleAndreFlat --repair                   # re-pair the mis-sorted -θ courses
  layla plan ExampleAndreFlat --course 1-3,7 --max-deviation 0.8
  layla plan ExampleAndreFlat --sequence --repair        # whole-laminate timeline
  layla plan part.txt --sequence --allow-reverse --offset 0.1 0 0 --yaw 90 --out seq.json

exit status: 0 every requested course planned, 1 some courses failed (report printed, CSVs of
the others written; with --sequence also a transfer that cannot clear the mold), 2 usage or
input error (bad file, unknown layer/course, bad cell file)."""


# --------------------------------------------------------------------------------------------
# argument types
# --------------------------------------------------------------------------------------------
def _jobs(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of processes, got {text!r}") from None
    if n < 0:
        raise argparse.ArgumentTypeError("must be ≥ 0 (0 = one per CPU)")
    return n


def _finite(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite, got {text}")
    return v


def _nonneg_mm(text: str) -> float:
    v = _finite(text)
    if v < 0.0:
        raise argparse.ArgumentTypeError(f"must be a length ≥ 0 in mm, got {text}")
    return v


def register(subparsers) -> argparse.ArgumentParser:
    from .common import shipped_laminates

    samples = ", ".join(s.removesuffix(".txt") for s in shipped_laminates()) or "none"
    p = subparsers.add_parser(
        NAME, help=HELP, description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "file",
        metavar="FILE",
        help="laminate file (Layer/Course blocks of 'x y z' waypoints in m). When no "
        "such file exists, the name of a laminate shipped with LayLa, with or "
        f"without .txt: {samples}",
    )
    add_selection_options(p, course_help="course numbers in the layer(s), planned in the order given")
    p.add_argument(
        "--speed",
        type=laydown_speed,
        metavar="V",
        help="requested laydown speed: 0.1 (m/s), 100mm/s or 6m/min (default: the cell's process.laydown_speed, "
        "0.1). Reduced, and reported, where a joint limit requires",
    )
    add_cell_option(p)
    p.add_argument("--exact", action="store_true", help="interpolate the waypoints as given instead of smoothing them")
    p.add_argument(
        "--max-deviation",
        type=positive_mm,
        metavar="MM",
        help="accept a smoothed course deviating up to MM mm (or 300um) from the waypoints "
        "(default: the cell's process.max_fit_deviation, 0.5 mm)",
    )
    p.add_argument("--reverse", action="store_true", help="lay every course in the opposite direction")
    p.add_argument(
        "--repair",
        action="store_true",
        help="repair the export defects whose repair is certain (e.g. x stored in reverse "
        "order relative to y) and report each; without it such a course is not laid "
        "and the report names the defect (see 'layla check')",
    )
    p.add_argument(
        "--mold",
        metavar="MESH",
        help="mold surface mesh (STL, OBJ or PLY; metres, laminate frame; default: the "
        "cell's mold.mesh, else the surface is reconstructed from all waypoints of "
        "the file). Courses are laid on it, the roller along its normal",
    )
    p.add_argument(
        "--stacking",
        choices=("auto", "ply", "none"),
        default="auto",
        help="raise layer k by (k-1) ply thicknesses: auto (default: unless the file's "
        "z already carries it, e.g. a flat file is stacked), ply (always), none",
    )
    p.add_argument(
        "--offset",
        type=_finite,
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="move the laminate by X Y Z m (laminate frame axes)",
    )
    p.add_argument(
        "--yaw", type=_finite, metavar="DEG", help="turn the laminate by DEG degrees about the laminate frame's z axis"
    )
    p.add_argument(
        "--sequence",
        action="store_true",
        help="plan the whole selection as one laminate: reach report, course order, "
        "clear transfers, timeline (see above)",
    )
    p.add_argument(
        "--allow-reverse", action="store_true", help="with --sequence: a course may be laid in either direction"
    )
    p.add_argument("--file-order", action="store_true", help="with --sequence: keep the file order (timeline only)")
    p.add_argument(
        "--margin",
        type=_nonneg_mm,
        metavar="MM",
        help="with --sequence: distance transfers keep from the mold box (default 20)",
    )
    p.add_argument(
        "--clearance",
        type=_nonneg_mm,
        metavar="MM",
        help="with --sequence: height above the mold box transfers retract to (default 50)",
    )
    p.add_argument("--out", "-o", metavar="PATH", help="trajectory CSV for one course, else a directory (see above)")
    p.add_argument(
        "--plot",
        metavar="MAP.png",
        help="write a PNG map of each ply: how much the smoothing changes the gap/overlap "
        "between neighbouring planned courses against the design",
    )
    p.add_argument(
        "--jobs",
        "-j",
        type=_jobs,
        default=1,
        metavar="N",
        help="plan in N worker processes (default 1; 0 = one per CPU)",
    )
    p.add_argument("--quiet", "-q", action="store_true", help="no progress output (the report is still printed)")
    p.set_defaults(func=run)
    return p


# --------------------------------------------------------------------------------------------
# progress
# --------------------------------------------------------------------------------------------
class _Progress:
    """A rich progress bar on a terminal, plain lines on stderr otherwise; nothing if quiet."""

    def __init__(self, total: int, quiet: bool) -> None:
        self.total = total
        self.done = 0
        self.bar = None
        self.plain = False
        if quiet or total < 2:
            return
        if is_terminal(sys.stdout):
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self.bar = Progress(
                TextColumn("planning"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("{task.fields[last]}"),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
                console=make_console(sys.stdout),
                transient=True,
            )
            self.task = self.bar.add_task("plan", total=total, last="")
            self.bar.start()
        else:
            self.plain = True

    def advance(self, o: CourseOutcome) -> None:
        self.done += 1
        what = "ok" if o.ok else f"failed ({o.failure})"
        label = f"L{o.layer} C{o.course} {what}"
        if self.bar is not None:
            self.bar.update(self.task, advance=1, last=label)
        elif self.plain:
            width = len(str(self.total))
            print(
                f"[{self.done:{width}d}/{self.total}] {label} ({o.wall_time * 1e3:.0f} ms)",
                file=sys.stderr,
                flush=True,
            )

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()
            self.bar = None


# --------------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------------
def _peak(pcts: list[float]) -> tuple[float, str]:
    j = max(range(len(pcts)), key=pcts.__getitem__)
    return pcts[j], f"A{j + 1}"


def _reduced(o: CourseOutcome) -> bool:
    return o.info.laydown_speed < o.info.requested_speed * (1 - 1e-9)


def _status_text(o: CourseOutcome, with_reduction: bool):
    """Status cell: 'ok' (+ why the speed was reduced, + warnings) or 'FAILED: reason'."""
    from rich.text import Text

    if not o.ok:
        return Text(f"FAILED: {o.failure}", style="bold red")
    t = Text("ok", style="green")
    if with_reduction and _reduced(o):
        t.append(f", speed ↓ {o.info.speed_limited_by or 'reduced'}", style="yellow")
    n_warn = len(o.info.warnings)
    if n_warn:
        t.append(f", {n_warn} warning{'s' if n_warn != 1 else ''}", style="yellow")
    return t


def _plain_row(table, *cells) -> None:
    """``table.add_row`` with the plain strings made Text: figures and names carry no markup,
    and rich would otherwise parse each one for markup and emoji codes every time it measures
    or renders the cell (a laminate's report has thousands)."""
    from rich.text import Text

    table.add_row(*(Text(c) if isinstance(c, str) else c for c in cells))


def _wide_table(outcomes: list[CourseOutcome], flex_max: int | None = None):
    """One column per figure (needs ≈ 130 columns); ``flex_max`` caps the wrapping columns."""
    from rich import box
    from rich.table import Table
    from rich.text import Text

    table = Table(box=box.SIMPLE_HEAD, header_style="bold", pad_edge=False)
    table.add_column("Course", no_wrap=True)
    table.add_column("Length\nmm", justify="right", no_wrap=True)
    table.add_column("Time\ns", justify="right", no_wrap=True)
    table.add_column("Speed m/s\nachieved/req", justify="right", no_wrap=True)
    table.add_column("Speed\nreduced by", min_width=10, max_width=flex_max)
    table.add_column("Fit dev mm\nmax/mean", justify="right", no_wrap=True)
    table.add_column("Peak vel\n% limit", justify="right", no_wrap=True)
    table.add_column("Peak acc\n% limit", justify="right", no_wrap=True)
    table.add_column("Peak jerk\n% limit", justify="right", no_wrap=True)
    table.add_column("Limiting\njoint", justify="center", no_wrap=True)
    table.add_column("Plan\nms", justify="right", no_wrap=True)
    table.add_column("Status", min_width=12, max_width=flex_max)
    for o in outcomes:
        name = f"L{o.layer} C{o.course}"
        if not o.ok:
            _plain_row(table, name, *[""] * 9, f"{o.wall_time * 1e3:.0f}", _status_text(o, False))
            continue
        (pv, jv), (pa, ja), (pj, jj) = (
            _peak(getattr(o.info, k)) for k in ("peak_vel_pct", "peak_acc_pct", "peak_jerk_pct")
        )
        _plain_row(
            table,
            name,
            f"{o.info.length * 1e3:.1f}",
            f"{o.info.duration:.2f}",
            Text(f"{o.info.laydown_speed:.4f}/{o.info.requested_speed:.3f}", style="yellow" if _reduced(o) else ""),
            (o.info.speed_limited_by or "reduced") if _reduced(o) else "—",
            f"{o.info.fit_max_dev * 1e3:.3f}/{o.info.fit_mean_dev * 1e3:.3f}",
            f"{pv:.1f} {jv}",
            f"{pa:.1f} {ja}",
            f"{pj:.1f} {jj}",
            o.info.limiting_joint,
            f"{o.info.planning_time * 1e3:.0f}",
            _status_text(o, False),
        )
    return table


def _compact_table(outcomes: list[CourseOutcome], flex_max: int | None = None):
    """The same figures in fewer, narrower columns (fits ≈ 80 columns)."""
    from rich import box
    from rich.table import Table
    from rich.text import Text

    table = Table(box=box.SIMPLE_HEAD, header_style="bold", pad_edge=False, collapse_padding=True)
    table.add_column("Course", no_wrap=True)
    table.add_column("mm", justify="right", no_wrap=True)
    table.add_column("s", justify="right", no_wrap=True)
    table.add_column("m/s", justify="right", no_wrap=True)
    table.add_column("dev mm\nmax/mean", justify="right", no_wrap=True)
    table.add_column("peak %\nv/a/j", justify="right", no_wrap=True)
    table.add_column("lim", no_wrap=True)
    table.add_column("ms", justify="right", no_wrap=True)
    table.add_column("status", min_width=10, max_width=flex_max)
    for o in outcomes:
        name = f"L{o.layer}C{o.course}"
        if not o.ok:
            _plain_row(table, name, *[""] * 6, f"{o.wall_time * 1e3:.0f}", _status_text(o, False))
            continue
        peaks = "/".join(f"{max(getattr(o.info, k)):.0f}" for k in ("peak_vel_pct", "peak_acc_pct", "peak_jerk_pct"))
        _plain_row(
            table,
            name,
            f"{o.info.length * 1e3:.0f}",
            f"{o.info.duration:.1f}",
            Text(f"{o.info.laydown_speed:.3f}", style="yellow" if _reduced(o) else ""),
            f"{o.info.fit_max_dev * 1e3:.2f}/{o.info.fit_mean_dev * 1e3:.2f}",
            peaks,
            o.info.limiting_joint,
            f"{o.info.planning_time * 1e3:.0f}",
            _status_text(o, True),
        )
    return table


def _widest_rows(table) -> list[int]:
    """Indices of the rows holding the widest cell of some column (by its longest line), and of
    every row with a cell rich would measure differently (possible markup, not plain text)."""
    from rich.cells import cell_len
    from rich.text import Text

    keep: set[int] = set()
    for column in table.columns:
        best, best_i = -1, None
        for i, cell in enumerate(column.cells):
            if isinstance(cell, Text):
                text = cell.plain
            elif isinstance(cell, str) and "[" not in cell and ":" not in cell:
                text = cell
            else:
                keep.add(i)
                continue
            w = max((cell_len(line) for line in text.splitlines()), default=0)
            if w > best:
                best, best_i = w, i
        if best_i is not None:
            keep.add(best_i)
    return sorted(keep)


def _print_table(console, make, outcomes: list[CourseOutcome], full=None, rows: list[int] | None = None) -> None:
    """``console.print(make(outcomes))``: the same text in a fraction of the time for a long
    table on a console without styles (a pipe or file). rich measures and lays out each of the
    thousands of cells on its own (~1 ms a row).

    The column widths are those rich gives the rows holding each column's widest cell (they set
    the whole table's widths). With those widths fixed, each row is laid out here — its cells
    padded, a cell wider than its column wrapped as rich wraps it (``Text.wrap`` at the column's
    width, justify and overflow), the row's cells aligned at the top — after checking that this
    gives exactly rich's lines for each of those rows and for the first row with a wrapped cell,
    each rendered alone; a row with markup or a line break in a cell is rendered by rich alone
    at those widths. Whenever a check fails rich prints the whole table (at the fixed widths: no
    second measuring pass).

    ``full``, ``rows``: ``make(outcomes)`` and its :func:`_widest_rows` if the caller has them
    (:func:`print_report` measured them to choose the table)."""
    from rich.cells import cell_len
    from rich.text import Text

    if full is None:
        full = make(outcomes)
    if console.color_system is not None or len(outcomes) < 50:
        console.print(full)
        return
    if rows is None:
        rows = _widest_rows(full)
    sample = make([outcomes[i] for i in rows])
    ncol = len(sample.columns)
    pads = []
    for j in range(ncol):  # as rich.table.Table._get_cells: (left, right) padding of column j
        left, right = sample.padding[3], sample.padding[1]
        if sample.collapse_padding and j > 0:
            left = max(0, left - right)
        if not sample.pad_edge:
            left = 0 if j == 0 else left
            right = 0 if j == ncol - 1 else right
        pads.append((left, right))
    try:
        widths = sample._calculate_column_widths(
            console, console.options.update_width(console.width - sample._extra_width)
        )
    except Exception:  # rich's layout API changed: let rich lay it out
        console.print(full)
        return
    room = console.width - sample._extra_width
    if sum(widths) > room or any(w - p[0] - p[1] < 1 for w, p in zip(widths, pads)):
        console.print(full)  # over-wide: rich crops and squeezes it as it renders
        return

    def fixed(table, header: bool = True):
        for j, col in enumerate(table.columns):
            col.width = widths[j] - pads[j][0] - pads[j][1]
        table.show_header = header
        return table

    def render(table) -> list[str]:
        with console.capture() as cap:
            console.print(table)
        return cap.get().split("\n")[:-1]

    edge = " " if sample.show_edge else ""

    def cell_lines(text: str, j: int, col) -> list[str] | None:
        """The lines of one cell, padded to the column's width (rich's wrapping of a cell
        too wide for its column: Text.wrap at the column's justify and overflow)."""
        left, right = pads[j]
        inner = widths[j] - left - right
        if cell_len(text) <= inner:
            parts = [text]
        elif col.no_wrap:
            return None
        else:
            parts = [ln.plain for ln in Text(text).wrap(console, inner, justify=col.justify, overflow=col.overflow)]
        out = []
        for part in parts:
            room = inner - cell_len(part)
            if room < 0:
                return None
            if col.justify == "right":
                part = " " * room + part
            elif col.justify == "center":
                part = " " * (room // 2) + part + " " * (room - room // 2)
            else:
                part = part + " " * room
            out.append(" " * left + part + " " * right)
        return out

    def lines_of(cells: list) -> list[str] | None:
        """A row's lines as rich renders them at the fixed widths (cells aligned at the top),
        or None where that is not certain (markup, line breaks in a cell)."""
        columns = []
        for j, (cell, col) in enumerate(zip(cells, sample.columns)):
            text = cell.plain if isinstance(cell, Text) else cell
            if not isinstance(text, str) or "\n" in text or "[" in text:
                return None
            got = cell_lines(text, j, col)
            if got is None:
                return None
            columns.append(got)
        height = max(len(c) for c in columns)
        return [
            edge + " ".join(c[r] if r < len(c) else " " * widths[j] for j, c in enumerate(columns)) + edge
            for r in range(height)
        ]

    def cells_of(table, i: int) -> list:
        return [c._cells[i] for c in table.columns]

    lines = render(fixed(make([])))  # top edge, header, rule, bottom edge
    rule = next((i for i, line in enumerate(lines) if "─" in line), -1)
    head, foot = lines[: rule + 1], lines[rule + 1 :]

    def alone(o: CourseOutcome) -> list[str] | None:
        """The lines of one row as rich renders it at the fixed widths."""
        got = render(fixed(make([o]), header=False))
        n = len(got) - len(foot)
        return got[1:n] if rule >= 1 and n >= 2 and got[0] == lines[0] and got[n:] == foot else None

    checked = [(lines_of(cells_of(sample, k)), alone(outcomes[i])) for k, i in enumerate(rows)]
    ok = rule >= 1 and all(a is not None and (lo is None or a == lo) for lo, a in checked)
    ok = ok and any(lo is not None for lo, _ in checked)
    if not ok:
        console.print(fixed(full))
        return
    body: list[str] = []
    wrapped_checked = any(lo is not None and len(lo) > 1 for lo, _ in checked)
    for i, o in enumerate(outcomes):
        got = lines_of(cells_of(full, i))
        if got is not None and len(got) > 1 and not wrapped_checked:
            # the first row with a wrapped cell: the wrapping is checked against rich's once
            if got != alone(o):
                console.print(fixed(full))
                return
            wrapped_checked = True
        if got is None:
            got = alone(o)
            if got is None:
                console.print(fixed(full))
                return
        body += got
    console.out("\n".join(head + body + foot), highlight=False)


def _course_line(o: CourseOutcome):
    from rich.text import Text

    name = f"L{o.layer} C{o.course}"
    if not o.ok:
        return Text(f"{name} FAILED: {o.failure}", style="red")
    (pv, jv), (pa, ja), (pj, jj) = (
        _peak(getattr(o.info, k)) for k in ("peak_vel_pct", "peak_acc_pct", "peak_jerk_pct")
    )
    speed = f"{o.info.laydown_speed:.4f} of {o.info.requested_speed:.3f} m/s"
    if _reduced(o):
        speed += f" (reduced by {o.info.speed_limited_by or '?'})"
    return Text(
        f"{name} ok: {o.info.length * 1e3:.1f} mm, {o.info.duration:.2f} s, {speed}, fit dev "
        f"{o.info.fit_max_dev * 1e3:.3f}/{o.info.fit_mean_dev * 1e3:.3f} mm, peak vel {pv:.1f} % "
        f"{jv}, acc {pa:.1f} % {ja}, jerk {pj:.1f} % {jj}, limiting {o.info.limiting_joint}, "
        f"{o.info.planning_time * 1e3:.0f} ms"
    )


def print_report(
    console, outcomes: list[CourseOutcome], *, source: str, cell_name: str, speed: float, options, wall: float
) -> None:
    """Table of the planned/failed courses, then failures, warnings and a summary line.

    The table has one column per figure when the console is wide enough (≥ ~130 columns; a
    pipe or file gets 160), else a compact table.
    """
    from rich.measure import Measurement
    from rich.text import Text

    flags = [
        f
        for f, on in (
            ("exact", options.exact),
            ("reversed", options.reverse),
            ("repair", getattr(options, "repair", False)),
        )
        if on
    ]
    if options.max_deviation is not None:
        flags.append(f"max deviation {options.max_deviation * 1e3:g} mm")
    title = f"{source} — cell {cell_name}, requested laydown speed {speed:g} m/s" + (
        f" ({', '.join(flags)})" if flags else ""
    )
    console.print(Text(title, style="bold"))

    def fits(make, flex_max: int) -> tuple | None:
        """``(make(outcomes), its widest rows)`` if the table fits the console with its
        wrapping columns capped at ``flex_max``, else None. The whole table is built once: the
        cells do not depend on ``flex_max``, and the one printed is this one (uncapped)."""
        # a table is as wide as its widest cell per column: measure only the rows holding those
        full = make(outcomes)
        rows = _widest_rows(full)
        table = make([outcomes[i] for i in rows], flex_max=flex_max)
        unbounded = console.options.update_width(100_000)  # Measurement.get clamps to the width
        return (full, rows) if Measurement.get(console, unbounded, table).maximum <= console.width else None

    if (built := fits(_wide_table, 12)) is not None:
        _print_table(console, _wide_table, outcomes, *built)
    elif (built := fits(_compact_table, 10)) is not None:
        console.print(
            Text(
                "m/s: achieved laydown speed; dev: fit deviation; peak %: joint velocity/"
                "acceleration/jerk as % of the limit; lim: limiting joint",
                style="dim",
            )
        )
        _print_table(console, _compact_table, outcomes, *built)
    else:  # very narrow: one paragraph per course
        for o in outcomes:
            console.print(_course_line(o))

    failed = [o for o in outcomes if not o.ok]
    if failed:
        console.print(Text(f"Failed course{'s' if len(failed) != 1 else ''}:", style="bold red"))
        for o in failed:
            console.print(Text(f"  L{o.layer} C{o.course}: {o.reason}"), soft_wrap=not console.is_terminal)
    repaired = [o for o in outcomes if o.ok and o.info.repairs]
    if repaired:
        console.print(
            Text(f"Repaired ({len(repaired)} course{'s' if len(repaired) != 1 else ''}, --repair):", style="bold cyan")
        )
        for o in repaired:
            for r in o.info.repairs:
                console.print(Text(f"  L{o.layer} C{o.course}: {r}"), soft_wrap=not console.is_terminal)
    warned = [o for o in outcomes if o.ok and o.info.warnings]
    if warned:
        console.print(Text("Warnings:", style="bold yellow"))
        for o in warned:
            for w in o.info.warnings:
                console.print(Text(f"  L{o.layer} C{o.course}: {w}"), soft_wrap=not console.is_terminal)

    from layla_planner.batch import totals

    t = totals(outcomes)
    line = f"Planned {t['planned']} of {t['requested']} course{'s' if t['requested'] != 1 else ''}" + (
        f" ({t['failed']} failed)" if t["failed"] else ""
    )
    if t["planned"]:
        line += (
            f": deposit {t['deposit_length']:.3f} m in {t['deposit_time']:.1f} s, "
            f"trajectories {t['duration']:.1f} s in total"
        )
        if t["speed_reduced"]:
            line += f", laydown speed reduced on {t['speed_reduced']}"
    line += f"; planning took {wall:.2f} s."
    console.print(Text(line, style="bold"), soft_wrap=True)


# --------------------------------------------------------------------------------------------
# the command
# --------------------------------------------------------------------------------------------
def _dedupe(entries: list) -> list:
    seen, out = set(), []
    for e in entries:
        if (e.layer, e.course) not in seen:
            seen.add((e.layer, e.course))
            out.append(e)
    return out


def _output_mode(out: str | None, n_selected: int, single: bool) -> tuple[Path | None, bool]:
    """``(path, is_dir)`` of ``--out``, checked against the selection."""
    if out is None:
        return None, False
    path = Path(out)
    if path.is_dir() or out.endswith(("/", os.sep)):
        return output_path(out, directory=True), True
    if not single:
        if path.suffix.lower() == ".csv":
            raise CommandError(
                f"--out {out}: {n_selected} courses are selected, so --out must "
                "be a directory (it receives L{layer}_C{course}.csv files and "
                "summary.json); select one course with --layer and --course to "
                "write a single CSV"
            )
        return output_path(out, directory=True), True
    return output_path(out, directory=False), False


def run(args: argparse.Namespace) -> int:
    one_blas_thread()  # before numpy is imported here and in the workers
    from .common import load_cell_arg
    from layla_planner.laminate import index_laminate

    from .common import resolve_laminate

    from layla_planner.batch import (
        BatchError,
        CoursePlanner,
        GapReport,
        WorkerDied,
        WorkerPool,
        jobs_for,
        plan_all,
        start_layer_evidence,
        summary_json,
    )

    t_start = time.perf_counter()
    path = resolve_laminate(args.file)
    cell = load_cell_arg(args)
    index = index_laminate(path)
    courses = args.course
    entries = _dedupe(index.select(args.layer, courses))
    for flag in ("allow_reverse", "file_order", "margin", "clearance"):
        if getattr(args, flag, None) not in (None, False) and not args.sequence:
            raise CommandError(f"--{flag.replace('_', '-')} needs --sequence")
    single = len(entries) == 1 and (len(index) == 1 or (courses is not None and len(set(courses)) == 1))
    if not args.sequence:
        out, out_is_dir = _output_mode(args.out, len(entries), single)

    # the workers start (imports, robot model) while this process checks the file; the first
    # one ready builds the mold surface (this process then never imports the planner and SciPy)
    pool = None
    if not args.sequence and jobs_for(args.jobs, len(entries)) > 1:
        pool = WorkerPool(jobs_for(args.jobs, len(entries)), cell)
    try:
        from layla_planner.options import PlanOptions

        # Check every selected course's values before planning any (bad input → exit 2 up front);
        # the courses are kept: the workers that build the mold and check the layers get them
        index.load(entries)

        options = PlanOptions(
            speed=args.speed,
            exact=args.exact,
            reverse=args.reverse,
            repair=args.repair,
            max_deviation=None if args.max_deviation is None else args.max_deviation / 1e3,
        )
        speed = args.speed if args.speed is not None else cell.process.laydown_speed
        offset = tuple(args.offset) if args.offset else (0.0, 0.0, 0.0)
        yaw = args.yaw or 0.0
        phases = {"read": time.perf_counter() - t_start}  # wall time of each phase of the command, s
        # the mold phase includes waiting for the workers: the first task submitted waits until
        # the fork server has imported the planner and forked them
        t_mold = time.perf_counter()
        # what each layer's courses show about each other (mis-paired, duplicate, overlapping
        # courses): one worker works it out while another builds the mold surface
        layers_of = start_layer_evidence(pool, index, list(dict.fromkeys(e.layer for e in entries)))
        stacking, mold = _stacking_and_mold(args, index, cell, offset, yaw, pool)
        try:
            layer_evidence = layers_of()
        except WorkerDied as e:
            raise CommandError(str(e), status=EXIT_FAILED) from None
    except BaseException:
        if pool is not None:
            pool.shutdown(wait=False)
        raise
    phases["mold"] = time.perf_counter() - t_mold
    if args.sequence:
        return _run_sequence(
            args, path, cell, index, entries, options, speed, stacking, offset, yaw, t_start, mold, layer_evidence
        )
    if out is not None and out_is_dir:
        out.mkdir(exist_ok=True)  # its directory exists (_output_mode)

    planner = CoursePlanner(
        index,
        cell,
        options,
        out,
        out_is_dir,
        stacking=stacking.mode,
        offset=offset,
        yaw_deg=yaw,
        mold=mold,
        layers=layer_evidence,
    )
    progress = _Progress(len(entries), args.quiet)
    # each layer's gap report is computed (in the workers) as soon as its courses are planned
    gap_report = GapReport(pool, {la: index.courses(la) for la in dict.fromkeys(e.layer for e in entries)}, entries)

    def advance(o: CourseOutcome) -> None:
        progress.advance(o)
        gap_report.add(o)

    t_plan = time.perf_counter()
    try:
        outcomes = plan_all(planner, entries, args.jobs, advance, pool)
    except BatchError as e:
        raise CommandError(str(e), status=EXIT_FAILED if isinstance(e, WorkerDied) else 2) from None
    finally:
        progress.close()
    wall = time.perf_counter() - t_start
    phases["courses"] = time.perf_counter() - t_plan

    source = str(path)
    if not Path(args.file).exists():  # a shipped sample: its install path only makes lines long
        source = f"{path.name} (shipped sample)"
        for o in outcomes:
            o.reason = o.reason.replace(str(path), path.name)
    from .check_cmd import print_gaps

    t_report = time.perf_counter()
    lines = gap_report.lines
    try:
        console = make_console(sys.stdout)
        print_report(console, outcomes, source=source, cell_name=cell.name, speed=speed, options=options, wall=wall)
        t_gaps = time.perf_counter()
        layer_gaps = gap_report.result()
    finally:
        if pool is not None:
            pool.shutdown()
    gaps = [g.summary() for g in layer_gaps]
    phases["gaps"] = time.perf_counter() - t_gaps  # waited for (each layer's started when its courses were planned)
    print_gaps(console, gaps)
    _print_placement(console, index, entries, stacking, offset, yaw)
    if args.plot:
        from layla_planner.coverage import plot_gaps

        designs: dict[int, list] = {}
        for (la, _c), (design, _laid) in lines.items():
            designs.setdefault(la, []).append(design)
        plot_gaps(layer_gaps, designs, args.plot, title=f"{path.name}: gap/overlap change of the planned courses")
        console.print(f"Wrote the gap map to {args.plot}", soft_wrap=True)
    console.print(_mold_line(mold, outcomes), soft_wrap=True)
    near = [o for o in outcomes if o.ok and o.info.min_distance is not None]
    if near:
        o = min(near, key=lambda o: o.info.min_distance)
        s = o.info.closest_s
        from rich.text import Text

        console.print(
            Text(
                f"Closest approach of the collision bodies: {'–'.join(o.info.closest_pair)} "
                f"{o.info.min_distance * 1e3:.1f} mm (L{o.layer} C{o.course}"
                + (f" at arc length {s * 1e3:.1f} mm" if s is not None else "")
                + "; every course's in summary.json: min_distance, closest_pair, closest_s)."
            ),
            soft_wrap=True,
        )

    roller = _roller_line(outcomes, cell.process.roller_compliance)
    if roller:
        from rich.text import Text

        console.print(Text(roller, style="yellow"), soft_wrap=True)
    for line in (_lifts_line(outcomes), _edge_tilt_line(outcomes)):
        if line:
            from rich.text import Text

            console.print(Text(line, style="yellow"), soft_wrap=True)

    for o in outcomes:
        if o.traceback:
            print(
                f"layla: L{o.layer} C{o.course}: {o.reason} — this is a bug in LayLa, "
                "please report it" + ("" if debug_enabled() else " (LAYLA_DEBUG=1 shows the traceback)"),
                file=sys.stderr,
            )
            if debug_enabled():
                print(o.traceback, file=sys.stderr)

    n_ok = sum(o.ok for o in outcomes)
    phases["report"] = time.perf_counter() - t_report - phases["gaps"]
    if out is not None:
        if out_is_dir:
            from .main import version

            summary = out / "summary.json"
            summary.write_bytes(
                summary_json(
                    outcomes,
                    source=str(path),
                    cell=cell,
                    cell_file=args.cell,
                    speed=speed,
                    options=options,
                    jobs=args.jobs,
                    wall=wall,
                    phases=phases,
                    placement={
                        "stacking": stacking.mode,
                        "stacking_reason": stacking.reason,
                        "offset": list(offset),
                        "yaw_deg": yaw,
                    },
                    gaps=gaps,
                    mold={
                        "source": mold.source,
                        "detail": mold.detail,
                        "layer_offsets": {str(k): v for k, v in mold.offsets.items()},
                    },
                    layla_version=version(),
                )
            )
            console.print(
                f"Wrote {n_ok} trajectory CSV file{'s' if n_ok != 1 else ''} and summary.json to {out}", soft_wrap=True
            )
        elif n_ok:
            o = outcomes[0]
            console.print(f"Wrote {o.ticks} ticks ({o.info.duration:.3f} s) to {out}", soft_wrap=True)
    return EXIT_OK if n_ok == len(outcomes) else EXIT_FAILED


# --------------------------------------------------------------------------------------------
# stacking/placement line and the whole-laminate mode (--sequence)
# --------------------------------------------------------------------------------------------
def _print_placement(console, index, entries, stacking, offset, yaw) -> None:
    """One line on stacking and placement, when they change anything for the selection."""
    from rich.text import Text

    ranks = {layer: k + 1 for k, layer in enumerate(index.layers())}
    stacked = stacking.mode == "ply" and any(ranks[e.layer] > 1 for e in entries)
    moved = any(offset) or yaw
    if not (stacked or moved or (stacking.mode == "none" and len(ranks) > 1)):
        return
    parts = [f"Stacking {stacking.mode}: {stacking.reason}"]
    if moved:
        parts.append(f"placement offset ({offset[0]:g}, {offset[1]:g}, {offset[2]:g}) m, yaw {yaw:g}°")
    console.print(Text("; ".join(parts) + ".", style="dim"), soft_wrap=True)


def _stacking_and_mold(args, index, cell, offset, yaw, pool=None):
    """The stacking decision and the mold surface of the laminate (--mold, else the cell's
    mold.mesh, else reconstructed): worked out in a worker of ``pool`` when given (a curved
    file's layers are compared, its surface fitted with SciPy, which this process then never
    imports), else here."""
    from layla_planner.batch import WorkerDied
    from layla_planner.placement import resolve_stacking
    from layla_planner.surface import SurfaceError, laminate_mold

    def call(fn, *a, **kw):
        return pool.call(fn, *a, **kw) if pool is not None else fn(*a, **kw)

    mesh = args.mold or cell.mold.mesh
    if args.mold and not Path(args.mold).is_file():
        raise CommandError(f"--mold {args.mold}: no such file")
    try:
        stacking = call(resolve_stacking, index, cell, args.stacking)
        return stacking, call(laminate_mold, index, cell, stacking.mode, offset, yaw, mesh=mesh, repair=args.repair)
    except SurfaceError as e:
        raise CommandError(str(e)) from None
    except WorkerDied as e:
        raise CommandError(str(e), status=EXIT_FAILED) from None


def _lifts_line(outcomes) -> str:
    """The planned courses whose approach or lift runs beyond the area the mold surface was fitted
    to (there the surface is the fit's continuation, and the tool rises by an allowance for a mold
    bending up), or ''."""
    beyond = [o for o in outcomes if o.ok and o.info.lift_beyond_data > 0.0]
    if not beyond:
        return ""
    o = max(beyond, key=lambda o: o.info.lift_beyond_data)
    a = max(beyond, key=lambda o: o.info.lift_allowance)
    return (
        f"Lifts: on {len(beyond)} planned course{'s' if len(beyond) != 1 else ''} the approach or lift runs beyond "
        f"the area the mold surface was fitted to (up to {o.info.lift_beyond_data * 1e3:.0f} mm, L{o.layer} "
        f"C{o.course}), where the surface is the fit's continuation, not the mold: there the tool rises higher, "
        f"by an allowance for a mold that bends up as it does at the course's end (up to "
        f"{a.info.lift_allowance * 1e3:.0f} mm, L{a.layer} C{a.course}). A mold bending up more sharply can still "
        "be closer: give its mesh (--mold FILE, or [mold] mesh) to check the lifts on it (summary.json: "
        "lift_beyond_data, lift_allowance, totals.lifts_beyond_data)."
    )


def _edge_tilt_line(outcomes) -> str:
    """The planned courses whose roller may tilt more than 1° off the mold near an end at the edge
    of the waypoints (a reconstructed surface is fitted from one side there), or ''."""
    edge = [o for o in outcomes if o.ok and o.info.edge_tilt > math.radians(1.0)]
    if not edge:
        return ""
    o = max(edge, key=lambda o: o.info.edge_tilt)
    return (
        f"Normals: on {len(edge)} planned course{'s' if len(edge) != 1 else ''} the roller may tilt more than 1° "
        "off the mold near an end at the edge of the waypoints (up to "
        + (
            f"about {math.degrees(o.info.edge_tilt):.1f}°"
            if o.info.edge_tilt <= math.radians(10.0)
            else "more than 10°"
        )
        + f", L{o.layer} C{o.course}): the reconstructed surface is fitted from "
        "one side there. Give the mold's mesh (--mold FILE, or [mold] mesh) to lay them within 1° (summary.json: "
        "each course's edge_tilt, totals.edge_tilt_over_1deg)."
    )


def _roller_line(outcomes, compliance: float) -> str:
    """The courses whose roller would be deeper in the mold than its compliance outside its
    contact patch (each one's warning says where), or '' when there are none."""
    from layla_planner.batch import roller_over

    n = roller_over(outcomes, compliance)
    if not n:
        return ""
    o = max((o for o in outcomes if o.ok and o.info.roller_sink is not None), key=lambda o: o.info.roller_sink)
    return (
        f"Roller: on {n} planned course{'s' if n != 1 else ''} the roller would be deeper in the mold than the "
        f"{compliance * 1e3:.1f} mm its rubber gives (process.roller_compliance), outside its contact patch "
        f"(deepest {o.info.roller_sink * 1e3:.2f} mm, L{o.layer} C{o.course}; each one's warning says where and the "
        "mold's radius across the course there; laid, not refused; every course's in summary.json: roller_sink, "
        "totals.roller_sink_over_compliance)."
    )


def _closest_line(seq) -> str:
    """The closest approach of the collision bodies over the courses and over the transfers."""
    import numpy as np

    parts = []
    courses = [
        (s.course.trajectory.info.min_distance, s.course)
        for s in seq.steps
        if s.course.trajectory.info.min_distance is not None
    ]
    if courses:
        d, c = min(courses, key=lambda x: x[0])
        info = c.trajectory.info
        where = f" at arc length {info.closest_s * 1e3:.1f} mm" if info.closest_s is not None else ""
        parts.append(f"courses {'–'.join(info.closest_pair)} {d * 1e3:.1f} mm ({c.name}{where})")
    prev = ["start"] + [s.course.name for s in seq.steps]
    tr = [
        (t.clearance, f"{a} → {b}", t)
        for t, a, b in zip(seq.transfers, prev, [s.course.name for s in seq.steps] + ["end"])
        if np.isfinite(getattr(t, "clearance", np.inf))
    ]
    if tr:
        d, where, t = min(tr, key=lambda x: x[0])
        parts.append(f"transfers {'–'.join(t.closest)} {d * 1e3:.1f} mm ({where}, {t.closest_tick * t.dt:.2f} s in)")
    if not parts:
        return "Closest approach of the collision bodies: not measured."
    return "Closest approach of the collision bodies: " + "; ".join(parts) + " (each in the JSON: min_distance)."


def _mold_line(mold, outcomes: list[CourseOutcome]) -> str:
    """Where the roller's normals came from, for the report."""
    from collections import Counter

    used = Counter(o.info.normals_source for o in outcomes if o.ok)
    per = ", ".join(f"{n} course{'s' if n != 1 else ''} {src}" for src, n in used.items() if src)
    corr = [o.info.height_correction for o in outcomes if o.ok]
    text = f"Mold surface: {mold.source} — {mold.detail}"
    if per:
        text += f". Normals: {per}"
    if corr and max(corr) > 0.0:
        text += f"; waypoint heights corrected by up to {max(corr) * 1e3:.2f} mm"
    return text + "."


def _run_sequence(
    args, path, cell, index, entries, options, speed, stacking, offset, yaw, t_start, mold=None, layer_evidence=None
) -> int:
    import msgspec

    from layla_planner.batch import numpy_to_builtin
    from layla_planner.placement import Clearance, Placement
    from layla_planner.sequencing import plan_laminate

    clearance = Clearance(
        margin=0.02 if args.margin is None else args.margin / 1e3,
        height=max(
            0.05 if args.clearance is None else args.clearance / 1e3, 0.02 if args.margin is None else args.margin / 1e3
        ),
    )
    out = Path(args.out) if args.out else None
    out_dir = out is not None and (out.is_dir() or args.out.endswith(("/", os.sep)))
    if out is not None and not out_dir and out.suffix.lower() == ".csv":
        raise CommandError(f"--out {args.out}: with --sequence, --out is a .json file or a directory")
    if out is not None:
        out = output_path(args.out, directory=out_dir)  # before planning: say a missing directory now
    layers = []
    for e in entries:
        if e.layer not in layers:
            layers.append(e.layer)
    courses = None if args.course is None else sorted({e.course for e in entries})
    progress = _Progress(len(entries), args.quiet)
    try:
        lp = plan_laminate(
            index,
            cell,
            layers=layers,
            courses=courses,
            placement=Placement(args.stacking, offset, yaw),
            stacking=stacking,
            options=options,
            allow_reverse=args.allow_reverse,
            clearance=clearance,
            order="file" if args.file_order else "sequence",
            progress=progress.advance,
            mold=mold,
            layer_evidence=layer_evidence,
        )
    finally:
        progress.close()
    source = str(path) if Path(args.file).exists() else f"{path.name} (shipped sample)"
    console = make_console(sys.stdout)
    print_timeline(
        console,
        lp,
        source=source,
        cell_name=cell.name,
        speed=speed,
        options=options,
        wall=time.perf_counter() - t_start,
    )
    if out is not None:
        doc = lp.to_json()
        doc["cell"] = cell.name
        doc["cell_file"] = args.cell
        doc["requested_speed"] = speed
        data = msgspec.json.format(msgspec.json.encode(doc, enc_hook=numpy_to_builtin), indent=2) + b"\n"
        if out_dir:
            out.mkdir(exist_ok=True)
            (out / "sequence.json").write_bytes(data)
            _write_sequence_csvs(lp, out)
            console.print(
                f"Wrote sequence.json, {len(lp.sequence.steps)} course CSV file"
                f"{'s' if len(lp.sequence.steps) != 1 else ''} and the transfers to {out}",
                soft_wrap=True,
            )
        else:
            out.write_bytes(data)
            console.print(
                f"Wrote the sequence of {len(lp.sequence.steps)} courses with their transfers to {out}", soft_wrap=True
            )
    ok = not lp.unplanned and not lp.sequence.errors
    return EXIT_OK if ok else EXIT_FAILED


def _write_sequence_csvs(lp, out: Path) -> None:
    import numpy as np

    from layla_planner.batch import write_csv_atomic

    for st in lp.sequence.steps:
        write_csv_atomic(st.course.trajectory, out / f"L{st.course.layer}_C{st.course.course}.csv")
    for k, t in enumerate(lp.sequence.transfers):
        q = np.asarray(t.q)
        if not len(q):
            continue
        tt = (np.arange(1, len(q) + 1) * t.dt)[:, None]
        lines = ["t,a1,a2,a3,a4,a5,a6"] + [",".join(repr(float(x)) for x in row) for row in np.hstack((tt, q)).tolist()]
        (out / f"transfer_{k:03d}.csv").write_text("\n".join(lines) + "\n")


#: Reach problems printed one per line (the rest only in the --out JSON).
REACH_LINES = 20


def _mmss(t: float) -> str:
    m, s = divmod(t, 60.0)
    return f"{int(m)} min {s:04.1f} s"


def print_timeline(console, lp, *, source: str, cell_name: str, speed: float, options, wall: float) -> None:
    """Reach report, per-layer timeline, totals against the file order, planning time."""
    from collections import Counter

    from rich import box
    from rich.table import Table
    from rich.text import Text

    flags = []
    if lp.allow_reverse:
        flags.append("courses may be reversed")
    elif options.reverse:
        flags.append("every course reversed")
    if options.repair:
        flags.append("export defects repaired")
    if options.max_deviation is not None:
        flags.append(f"max deviation {options.max_deviation * 1e3:g} mm")
    console.print(
        Text(
            f"{source} — cell {cell_name}, whole laminate at {speed:g} m/s, "
            f"{'file order' if lp.order == 'file' else 'sequenced'}" + (f" ({', '.join(flags)})" if flags else ""),
            style="bold",
        ),
        soft_wrap=True,
    )
    pl = lp.placement
    line = f"Stacking {lp.stacking.mode}: {lp.stacking.reason}"
    if pl.moved:
        line += f"; placement offset ({pl.offset[0]:g}, {pl.offset[1]:g}, {pl.offset[2]:g}) m, yaw {pl.yaw_deg:g}°"
    console.print(Text(line + ".", style="dim"), soft_wrap=True)
    b = lp.box
    console.print(
        Text(
            f"Mold box (laminate frame) x {b.lo[0]:.3f}…{b.hi[0]:.3f}, y {b.lo[1]:.3f}…{b.hi[1]:.3f}, "
            f"z {b.lo[2]:.4f}…{b.hi[2]:.4f} m; transfers keep {lp.clearance.margin * 1e3:g} mm from it "
            f"and retract to {lp.clearance.height * 1e3:g} mm above it.",
            style="dim",
        ),
        soft_wrap=True,
    )

    # reach report
    n_sel = len(lp.planned) + len(lp.unplanned)
    reach = [p for p in lp.problems if p.reach]
    other = [p for p in lp.problems if not p.reach]
    shorten = (lambda m: m.replace(lp.source, Path(lp.source).name)) if "shipped" in source else (lambda m: m)
    if not reach:
        fitted = n_sel - len({(p.layer, p.course) for p in other if (p.layer, p.course) in lp.unplanned})
        console.print(
            Text(
                f"Reach: all {n_sel} courses within reach and joint limits in this placement."
                if fitted == n_sel
                else f"Reach: every course that could be fitted ({fitted} of {n_sel}) is within reach and "
                "joint limits in this placement.",
                style="green",
            ),
            soft_wrap=True,
        )
    else:
        n_reach = len({(p.layer, p.course) for p in reach})
        console.print(
            Text(
                f"Reach: {n_reach} of {n_sel} course(s) out of reach or joint limits in this placement:",
                style="bold red",
            ),
            soft_wrap=True,
        )
        for p in reach[:REACH_LINES]:
            d = " (reversed)" if p.reversed and lp.allow_reverse else ""
            laid = "" if (p.layer, p.course) in lp.unplanned else " — laid in the other direction"
            console.print(
                Text(f"  L{p.layer} C{p.course}{d}: {shorten(p.message)}{laid}"), soft_wrap=not console.is_terminal
            )
        if len(reach) > REACH_LINES:
            console.print(Text(f"  … and {len(reach) - REACH_LINES} more (all in the --out JSON)"))
    if other:
        by_reason: dict[str, list] = {}
        for p in other:
            by_reason.setdefault(p.reason, []).append(p)
        console.print(
            Text(
                f"Not plannable for other reasons: {len({(p.layer, p.course) for p in other})} course(s):",
                style="bold yellow",
            )
        )
        for reason, ps in by_reason.items():
            names = ", ".join(f"L{p.layer} C{p.course}" for p in ps[:12]) + (" …" if len(ps) > 12 else "")
            console.print(
                Text(f"  {reason} ({len(ps)}): {names}; e.g. L{ps[0].layer} C{ps[0].course}: {shorten(ps[0].message)}"),
                soft_wrap=not console.is_terminal,
            )
    if lp.unplanned:
        console.print(Text(f"{len(lp.unplanned)} course(s) left out of the timeline.", style="yellow"))

    seq, base = lp.sequence, lp.file_order
    if not seq.steps:
        console.print(Text("Nothing to lay.", style="bold red"))
        return
    base_layers = {f["layer"]: f for f in base.layer_figures()} if base is not None and base is not seq else {}
    table = Table(box=box.SIMPLE_HEAD, header_style="bold", pad_edge=False)
    columns: tuple[tuple[str, Literal["left", "right"]], ...] = (
        ("Layer", "left"),
        ("Courses", "right"),
        ("Laying tow\ns", "right"),
        ("On courses\ns", "right"),
        ("Transfers\ns", "right"),
        ("Total\ns", "right"),
        ("Tow\nshare", "right"),
    )
    for col, just in columns:
        table.add_column(col, justify=just, no_wrap=True)
    if base_layers:
        table.add_column("File order\ntotal s", justify="right", no_wrap=True)
        table.add_column("Saved\ns", justify="right", no_wrap=True)
    for f in seq.layer_figures():
        row = [
            str(f["layer"]),
            str(f["courses"]),
            f"{f['deposit_time']:.1f}",
            f"{f['course_time']:.1f}",
            f"{f['transfer_time']:.1f}",
            f"{f['total']:.1f}",
            f"{100 * f['share']:.1f} %",
        ]
        if base_layers:
            bf = base_layers.get(f["layer"])
            row += (
                [f"{bf['total']:.1f}", f"{bf['total'] - f['total'] + 0.0:.1f}".replace("-0.0", "0.0")]
                if bf
                else ["", ""]
            )
        table.add_row(*row)
    console.print(table)
    kinds = Counter(t.kind for t in seq.transfers)
    kind_names = {"direct": "direct", "lifted": "lifted over the mold", "raised": "raised higher", "failed": "FAILED"}
    console.print(
        Text(
            "Transfers: "
            + ", ".join(f"{n} {kind_names.get(k, k)}" for k, n in kinds.most_common())
            + f"; {len(seq.steps)} courses in "
            + ", ".join(f"layer {f['layer']}" for f in seq.layer_figures())
            + "."
        ),
        soft_wrap=True,
    )
    for err in seq.errors:
        console.print(Text(f"  transfer {err}", style="red"), soft_wrap=not console.is_terminal)
    console.print(Text(_closest_line(seq)), soft_wrap=True)
    text = (
        f"Whole laminate: deposition {seq.deposit_time:.1f} s laying tow, {seq.course_time:.1f} s on the "
        f"courses, transfers {seq.transfer_time:.1f} s, total {seq.total:.1f} s"
        f"{' (' + _mmss(seq.total) + ')' if seq.total >= 60 else ''}; "
        f"laying tow {100 * seq.share:.1f} % of the time."
    )
    console.print(Text(text, style="bold"), soft_wrap=True)
    if base is not None and base is not seq:
        saved = base.total - seq.total
        pct = 100 * saved / base.total if base.total > 0 else 0.0
        console.print(
            Text(
                f"File order: total {base.total:.1f} s (transfers {base.transfer_time:.1f} s, laying tow "
                f"{100 * base.share:.1f} %); the sequence saves {saved:.1f} s ({pct:.1f} % of the cycle, "
                f"{100 * saved / base.transfer_time if base.transfer_time > 0 else 0.0:.1f} % of the "
                "transfer time).",
                style="bold",
            ),
            soft_wrap=True,
        )
        if base.errors:
            console.print(
                Text(
                    f"  (the file order has {len(base.errors)} transfer(s) that cannot clear the mold, counted as 0 s)",
                    style="yellow",
                ),
                soft_wrap=True,
            )
    t = lp.times
    console.print(
        Text(
            f"Planning took {wall:.2f} s: courses {t['courses']:.2f} s, transfer matrix "
            f"{t.get('matrix', 0.0):.2f} s, ordering {t.get('ordering', 0.0):.2f} s "
            f"({t.get('exact_transfers', 0)} transfers planned exactly), final transfers "
            f"{t.get('transfers', 0.0):.2f} s.",
            style="dim",
        ),
        soft_wrap=True,
    )
