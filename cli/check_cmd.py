"""``layla check``: lint a laminate file without planning it (defects, steering, reach, spacing, gaps)."""

from __future__ import annotations

from typing import Literal

import argparse
import sys
import time
from pathlib import Path

from .common import add_cell_option, EXIT_FAILED, EXIT_OK, CommandError, make_console, output_path

NAME = "check"
HELP = "lint a laminate file without planning: export defects, steering radius, reach, spacing, gaps"

DESCRIPTION = """\
Check a laminate file as a design tool exported it, without planning any trajectory.

Per course: export defects, named with file and line —
  columns sorted independently / reversed pairing: x stored in reverse order relative to y
    (a -θ course reads as a zig-zag +θ course; laying it as given is a fibre-angle error),
  duplicate and near-duplicate waypoints (closer than 1 µm / 0.1 mm to the previous one),
  a course coming back on itself or with waypoints out of order (turning back),
  a course shorter than process.min_course_length (20 mm),
  height terraces (heights climbing in steps of ≥ 0.5 mm where the design mesh is crossed),
  coordinates not in metres (beyond 50 m: a file written in millimetres),
  six-column normals pointing down into the mold (the sign flipped; --repair flips them);
the tightest steering radius of the smoothed course (the planner's fit) and its deviation from
the waypoints; whether the robot reaches the course in the cell's placement (the planner's
joint-path search; --no-reach skips it); on a curved mold (the cell's [mold] mesh, else the
surface reconstructed from the waypoints) how deep the roller would be in the mold outside its
contact patch (roller_sink in the JSON; named where it exceeds process.roller_compliance, as
`layla plan` warns). Per layer: the spacing between neighbouring courses
and how much the smoothing changes the gap/overlap between them against the design (max, rms,
where); --plot writes a PNG map of each ply coloured by that change.

--repair --out FIXED.txt writes the file with every certain repair applied (same LayLa text
format, floats at full precision); courses without a certain repair are written as given.
`layla plan FILE --repair` applies the same repairs while planning."""

EPILOG = """\
examples:
  layla check ExampleAndreFlat
  layla check ExampleAndreFlat --repair --out andre_fixed.txt && layla plan andre_fixed.txt
  layla check part.txt --json > part-check.json
  layla check ExampleRik2 --no-reach --plot rik2-gaps.png

exit status: 0 no defect found (with --repair --out: none left in the written file), 1 defects
found (or left after the repair), 2 usage or input error (bad file, bad cell file)."""


def register(subparsers) -> argparse.ArgumentParser:
    from .common import shipped_laminates

    samples = ", ".join(s.removesuffix(".txt") for s in shipped_laminates()) or "none"
    p = subparsers.add_parser(
        NAME, help=HELP, description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("file", metavar="FILE", help=f"laminate file, or the name of a shipped laminate: {samples}")
    add_cell_option(p)
    p.add_argument("--json", action="store_true", help="print the findings as JSON (SI units) instead of tables")
    p.add_argument("--all", action="store_true", help="list every course, not only those with findings")
    p.add_argument("--no-reach", action="store_true", help="skip the reach check (the slowest part)")
    p.add_argument("--repair", action="store_true", help="apply the certain repairs (needs --out)")
    p.add_argument("--out", "-o", metavar="FIXED.txt", help="with --repair: write the repaired laminate here")
    p.add_argument("--plot", metavar="MAP.png", help="write a PNG map of each ply's gap/overlap change")
    p.set_defaults(func=run)
    return p


def _mm(v, digits: int = 2) -> str:
    return "" if v is None else f"{v * 1e3:.{digits}f}"


def _radius(r) -> str:
    import math

    if r is None:
        return ""
    return "straight" if not math.isfinite(r) or r > 1e3 else f"{r * 1e3:.0f}"


def print_gaps(console, summaries: list[dict]) -> None:
    """Table of :meth:`layla_planner.coverage.LayerGaps.summary` dicts (shared with ``layla plan``)."""
    from rich import box
    from rich.table import Table
    from rich.text import Text

    if not summaries:
        return
    table = Table(
        box=box.SIMPLE_HEAD, header_style="bold", pad_edge=False, title="Neighbouring courses", title_justify="left"
    )
    for col in ("Layer", "Pairs", "Spacing mm\nmedian (min–max)", "Gap change mm\nmax", "rms", "Where (max)"):
        table.add_column(col, justify="left" if col.startswith(("Layer", "Where")) else "right", no_wrap=True)
    for s in summaries:
        if not s.get("stations"):
            table.add_row(str(s["layer"]), str(s["pairs"]), "", "", "", "no neighbouring courses")
            continue
        w = s["where"]
        table.add_row(
            str(s["layer"]),
            str(s["pairs"]),
            f"{s['spacing_median'] * 1e3:.1f} ({s['spacing_min'] * 1e3:.1f}–{s['spacing_max'] * 1e3:.1f})",
            f"{s['change_max'] * 1e3:+.3f}",
            f"{s['change_rms'] * 1e3:.3f}",
            f"C{w['courses'][0]}/C{w['courses'][1]} at x {w['xyz'][0]:.3f} y {w['xyz'][1]:.3f} m",
        )
    console.print(table)
    console.print(
        Text(
            "Gap change: distance between neighbouring smoothed centerlines minus the distance "
            "between their design waypoint polylines (+ wider gap, − more overlap).",
            style="dim",
        ),
        soft_wrap=True,
    )


def print_check(console, rep, *, source: str, show_all: bool, shorten) -> None:
    from rich import box
    from rich.table import Table
    from rich.text import Text

    d = rep.to_dict()
    t = d["totals"]
    console.print(
        Text(f"{source}: {t['courses']} courses in {len({c.layer for c in rep.courses})} layer(s)", style="bold"),
        soft_wrap=True,
    )
    rows = [c for c in rep.courses if show_all or c.defects or c.roller or c.reach not in ("ok", "not checked")]
    if rows:
        table = Table(box=box.SIMPLE_HEAD, header_style="bold", pad_edge=False)
        columns: tuple[tuple[str, Literal["left", "right"]], ...] = (
            ("Course", "left"),
            ("Pts", "right"),
            ("Length\nmm", "right"),
            ("Radius\nmm", "right"),
            ("Fit dev\nmm", "right"),
            ("Reach", "left"),
            ("Findings", "left"),
        )
        for col, just in columns:
            table.add_column(col, justify=just, no_wrap=col != "Findings" and col != "Reach")
        for c in rows:
            names = ", ".join(
                [*dict.fromkeys(x.kind.value for x in c.defects), *(["roller in the mold"] if c.roller else [])]
            )
            names = names or "—"
            style = "red" if c.blocking and c.repaired is None else ("yellow" if c.defects or c.roller else "")
            if c.blocking and c.repaired is not None:
                names += " (repairable)"
            reach = c.reach if len(c.reach) < 40 else c.reach.split(":")[0]
            table.add_row(
                f"L{c.layer} C{c.course}",
                str(c.waypoints),
                f"{c.length * 1e3:.1f}",
                _radius(c.steering_radius),
                _mm(c.fit_max_dev, 3),
                Text(reach, style="" if reach in ("ok", "not checked") else "red"),
                Text(names, style=style),
            )
        console.print(table)
    defects = rep.defects
    if defects:
        console.print(Text("Defects:", style="bold"))
        for x in defects:
            fix = ("repair certain" if x.certain else "no certain repair") + (
                ", not laid as given" if x.blocking else ""
            )
            console.print(
                Text(f"  {shorten(x.where)} L{x.layer} C{x.course}: {x.kind.value} — {x.message} [{fix}]"),
                soft_wrap=not console.is_terminal,
            )
    unreach = [c for c in rep.courses if c.reach not in ("ok", "not checked", "")]
    if unreach:
        console.print(Text("Out of reach in this placement:", style="bold red"))
        for c in unreach:
            console.print(Text(f"  L{c.layer} C{c.course}: {shorten(c.reach)}"), soft_wrap=not console.is_terminal)
    sunk = [c for c in rep.courses if c.roller]
    if sunk:
        console.print(Text("Roller deeper in the mold than its compliance (laid with a warning):", style="bold yellow"))
        for c in sunk:
            console.print(Text(f"  L{c.layer} C{c.course}: {c.roller}"), soft_wrap=not console.is_terminal)
    measured = [c for c in rep.courses if c.min_distance is not None]
    hits = [c for c in measured if c.min_distance < 0.0 or "collides" in c.closest]
    if hits:
        console.print(Text("Collisions along the joint path (arm, head, table, mold, obstacles):", style="bold red"))
        for c in hits:
            console.print(Text(f"  L{c.layer} C{c.course}: {c.closest}"), soft_wrap=not console.is_terminal)
    if measured:
        c = min(measured, key=lambda c: c.min_distance)
        console.print(
            Text(
                f"Closest approach of the collision bodies: L{c.layer} C{c.course} {c.closest} "
                "(every course's in the JSON: min_distance, closest)"
            ),
            soft_wrap=not console.is_terminal,
        )
    print_gaps(console, d["layers"])
    blocking = t["blocking"]
    line = (
        f"{t['defects']} defect(s) in {t['courses_with_defects']} of {t['courses']} courses"
        + (
            f"; {blocking} course(s) not laid as given, {sum(1 for c in rep.courses if c.blocking and c.repaired is not None)} "
            "of them repairable (--repair)"
            if blocking
            else ""
        )
        + (f"; {t['unreachable']} out of reach" if t["unreachable"] else "")
        + (
            f"; the roller would be deeper in the mold than its compliance on {t['roller_sink_over_compliance']}"
            if t["roller_sink_over_compliance"]
            else ""
        )
        + "."
    )
    console.print(
        Text(
            line
            if t["defects"]
            else f"No defects in {t['courses']} courses."
            + (f" {t['unreachable']} out of reach." if t["unreachable"] else "")
            + (
                f" The roller would be deeper in the mold than its compliance on {t['roller_sink_over_compliance']}."
                if t["roller_sink_over_compliance"]
                else ""
            ),
            style="bold" if t["defects"] else "bold green",
        ),
        soft_wrap=True,
    )


def run(args: argparse.Namespace) -> int:
    import msgspec

    from .common import load_cell_arg
    from layla_planner.check import check_laminate, count_defects
    from layla_planner.laminate import index_laminate, write_laminate

    from .common import resolve_laminate

    if args.repair and not args.out:
        raise CommandError("--repair writes the repaired laminate: give --out FIXED.txt")
    if args.out and not args.repair:
        raise CommandError("--out needs --repair (layla check writes only a repaired laminate)")
    path = resolve_laminate(args.file)
    if args.out and Path(args.out).resolve() == path.resolve():
        raise CommandError(f"--out {args.out}: would overwrite the file being checked")
    if args.out:
        output_path(args.out, directory=False)
    cell = load_cell_arg(args)
    index = index_laminate(path)
    for e in index.entries:  # every value checked before anything else (bad input → exit 2)
        index.read(e)
    t0 = time.perf_counter()
    from layla_planner.surface import SurfaceError

    try:
        rep = check_laminate(index, cell, reach=not args.no_reach)
    except SurfaceError as e:
        raise CommandError(str(e)) from None
    shipped = not Path(args.file).exists()
    source = f"{path.name} (shipped sample)" if shipped else str(path)
    shorten = (lambda m: m.replace(str(path), path.name)) if shipped else (lambda m: m)

    remaining = len(rep.defects)
    written = None
    if args.repair:
        out = Path(args.out)
        courses = rep.repaired_courses(index)
        headerless = len(index.entries) == 1 and index.entries[0].header_line == 0
        write_laminate(out, courses, headers=not headerless)
        written = {"file": str(out), "repaired_courses": sum(1 for c in rep.courses if c.repaired is not None)}
        fixed = index_laminate(out)
        remaining = count_defects(fixed, cell.process.min_course_length)
        written["defects_left"] = remaining
    if args.plot:
        from layla_planner.coverage import plot_gaps

        designs: dict[int, list] = {}
        for c in rep.courses:
            pts = c.repaired.points if c.repaired is not None else index.read(c.layer, c.course).points
            designs.setdefault(c.layer, []).append(pts)
        plot_gaps(rep.layers, designs, args.plot, title=f"{path.name}: gap/overlap change against the design")

    if args.json:
        doc = rep.to_dict()
        doc["laminate"] = str(path)
        doc["check_time"] = time.perf_counter() - t0
        if written:
            doc["repaired"] = written
        if args.plot:
            doc["plot"] = args.plot
        sys.stdout.write(msgspec.json.format(msgspec.json.encode(doc), indent=2).decode() + "\n")
    else:
        console = make_console(sys.stdout)
        print_check(console, rep, source=source, show_all=args.all, shorten=shorten)
        if written:
            console.print(
                f"Wrote {written['file']}: {written['repaired_courses']} course(s) repaired; "
                f"{remaining} defect(s) left in it.",
                soft_wrap=True,
            )
        if args.plot:
            console.print(f"Wrote the gap map to {args.plot}", soft_wrap=True)
    return EXIT_OK if remaining == 0 else EXIT_FAILED
