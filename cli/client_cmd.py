"""Operator commands sent to the running daemon: enqueue, queue, pause, resume, abort, cancel, reset.

Every command but ``queue`` carries the cell's operator token (the file the daemon made,
:mod:`layla_daemon.auth`). ``enqueue`` reads the laminate files HERE, with this user's
permissions (regular files only, bounded size and line length), and sends the courses as laid:
the daemon never opens a file a client names."""

from __future__ import annotations

import argparse

from layla_tools.client import (
    call,
    check_laminate_file,
    course_data,
    operator_token,
    require_daemon,
    send_enqueue,
    signed,
)

from .common import add_cell_option, add_selection_options


def _cell_arg(p) -> None:
    add_cell_option(p)
    p.add_argument("--timeout", type=float, default=5.0, metavar="S", help="seconds to wait for the daemon (default 5)")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "enqueue",
        help="add courses to the daemon's queue",
        description="Add whole layers or chosen courses of one or more laminate files to the queue of the "
        "running daemon. The daemon plans them (through the planner process) and lays them in order. "
        "Whole layers are put in the order with the shortest transfers (planned here first, as "
        "'layla plan --sequence' does; --file-order keeps the file's order); chosen courses keep "
        "the order given. The files are read here, with your permissions (regular files only), "
        "and the courses are sent to the daemon as laid; it needs the cell's operator token file.",
        epilog="examples:\n  layla enqueue demo --layer 1\n  layla enqueue part.txt --layer 5 --course 3,4,9\n"
        "  layla enqueue part.txt --layer 1-3 --course 1-10\n"
        "  layla enqueue a.txt b.txt            (every course of both files)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("files", nargs="+", metavar="FILE", help="laminate file(s), or the name of a shipped sample")
    add_selection_options(p, course_help="course numbers in the layer(s), laid in the order given")
    p.add_argument("--reverse", action="store_true", help="lay the courses in the opposite direction")
    p.add_argument(
        "--file-order",
        action="store_true",
        help="lay whole layers in file order (default: each layer ordered for the shortest "
        "transfers, as 'layla plan --sequence' plans it; chosen courses (--course) are "
        "always laid in the order given)",
    )
    p.add_argument(
        "--allow-reverse",
        action="store_true",
        help="when ordering whole layers, a course may be laid in either direction",
    )
    p.add_argument(
        "--repair",
        action="store_true",
        help="let the planner repair the export defects whose repair is certain (e.g. x stored "
        "in reverse order relative to y), as 'layla plan --repair' does; without it such a "
        "course fails, naming the defect (see 'layla check')",
    )
    _cell_arg(p)
    p.set_defaults(func=run_enqueue)
    for verb, text in (
        ("queue", "show the daemon's queue (open to every user)"),
        ("pause", "hold after the current course"),
        ("resume", "continue after pause or abort (a fault is cleared by 'layla reset')"),
        ("abort", "stop now: decelerate along the course (laser off), mark it interrupted"),
    ):
        q = subparsers.add_parser(
            verb,
            help=text,
            description=text[0].upper()
            + text[1:]
            + "."
            + ("" if verb == "queue" else " Needs the cell's operator token file."),
        )
        _cell_arg(q)
        q.set_defaults(func=run_simple, verb=verb)
    c = subparsers.add_parser(
        "cancel",
        help="remove jobs that have not started (JOB, RANGE or --all)",
        description="Cancel jobs that are not being laid: queued, being planned, ready, or already prepared in "
        "the stream (withdrawn from it). A course being laid is not cancelled: 'layla abort' stops it. "
        "The answer says what was cancelled and what was not, and why. Needs the cell's operator "
        "token file.",
        epilog="examples:\n  layla cancel 12\n  layla cancel 12-20 25\n  layla cancel --all",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    c.add_argument("jobs", nargs="*", metavar="JOB|RANGE", help="job ids or ranges (12-20)")
    c.add_argument("--all", action="store_true", help="every job that has not started")
    _cell_arg(c)
    c.set_defaults(func=run_cancel)
    r = subparsers.add_parser(
        "reset",
        help="clear a fault, naming it (the robot stays holding until 'layla resume')",
        description="Acknowledge and clear the daemon's fault. Name the fault you acknowledge (the name "
        "'layla status' shows after FAULT); clearing a fault never moves the robot: "
        "'layla resume' does.",
        epilog="example:\n  layla reset following-error",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    r.add_argument("fault", metavar="FAULT", help="the name of the fault to clear, as 'layla status' shows it")
    _cell_arg(r)
    r.set_defaults(func=run_reset)


def expand(
    files,
    layers,
    courses,
    reverse,
    *,
    order: str = "sequence",
    allow_reverse: bool = False,
    cell=None,
    report=None,
    placement=None,
    repair: bool = False,
):
    """CourseSpec list for files × layers × courses (validated against the files' indexes).

    Whole layers (``courses`` None) are put in laying order by
    :func:`layla_planner.sequencing.plan_laminate` (``order="sequence"``, the default: the
    robot starts at home, each file continues where the previous one ended; courses the planner
    cannot plan follow the others of their layer, where the daemon reports them failed) or kept
    in file order (``order="file"``). Chosen courses are kept in the order given. ``report`` is
    called ``report(path, laminate_plan)`` for every sequenced file. ``placement``
    (:class:`layla_planner.placement.Placement`, default: auto stacking, no offset) is the one the
    daemon will lay the courses with; ``repair``: the planner will repair export defects (the
    ordering plans them so too).
    """
    from layla_planner.laminate import index_laminate
    from layla_planner.messages import CourseSpec

    from .common import resolve_laminate

    if order not in ("sequence", "file"):
        raise ValueError(f"order must be 'sequence' or 'file', got {order!r}")
    items = []
    todo = []
    lim = cell.commands if cell is not None else None
    for f in files:
        path = resolve_laminate(f)
        if lim is None:
            from layla_planner.cell import CommandsConfig

            lim = CommandsConfig()
        check_laminate_file(path, lim.max_laminate_bytes, lim.max_line_bytes)
        todo.append((path, index_laminate(path)))
    q_prev = None
    for i, (path, idx) in enumerate(todo):
        source = str(path.resolve())
        if courses is None and order == "sequence":
            from layla_planner.cell import default_cell
            from layla_planner.planner import PlanOptions
            from layla_planner.sequencing import plan_laminate

            for layer in layers or ():
                idx.courses(layer)  # unknown layer: the LaminateError listing the layers
            from layla_planner.placement import Placement

            lp = plan_laminate(
                idx,
                cell or default_cell(),
                layers=list(layers) if layers else None,
                placement=placement or Placement(),
                options=PlanOptions(reverse=reverse, repair=repair),
                allow_reverse=allow_reverse,
                start=q_prev,
                end="home" if i == len(todo) - 1 else None,
                compare=report is not None,
            )
            if lp.sequence.steps:
                q_prev = lp.sequence.steps[-1].course.q_end
            if report is not None:
                report(path, lp)
            items += [CourseSpec(source=source, layer=la, course=c, reversed=rev) for la, c, rev in lp.laying_order()]
            continue
        for entry in idx.select(layers or None, courses):
            items.append(CourseSpec(source=source, layer=entry.layer, course=entry.course, reversed=reverse))
    return items


def _report_sequence(path, lp) -> None:
    """What the ordering of whole layers found (printed by ``layla enqueue``)."""
    seq, base = lp.sequence, lp.file_order
    line = f"{path.name}: {len(seq.steps)} course(s) ordered for the shortest transfers"
    if base is not None and base is not seq and base.total > 0:
        line += (
            f" (transfers {seq.transfer_time:.1f} s instead of {base.transfer_time:.1f} s in file order, "
            f"{base.total - seq.total:.1f} s of {base.total:.0f} s saved)"
        )
    print(line)
    if lp.unplanned:
        why = {(p.layer, p.course): p.message for p in lp.problems}
        print(f"warning: {len(lp.unplanned)} course(s) cannot be planned and will fail:")
        for la, c in lp.unplanned[:10]:
            print(f"  L{la} C{c}: {why.get((la, c), '?')}")
        if len(lp.unplanned) > 10:
            print(f"  … and {len(lp.unplanned) - 10} more")


def run_enqueue(args) -> int:
    from .common import load_cell_arg
    from layla_planner.laminate import LaminateError

    from layla_daemon.commands import escape

    from .common import CommandError

    from layla_planner import bus

    cell = load_cell_arg(args)
    operator_token(cell)  # no token: say so before reading and planning the files
    with bus.session(cell.zenoh, cell=cell.name, role="client") as s:
        require_daemon(cell, s, args.timeout)  # no daemon: say so before planning, not after
        try:
            specs = expand(
                args.files,
                args.layer,
                args.course,
                args.reverse,
                order="file" if args.file_order else "sequence",
                allow_reverse=args.allow_reverse,
                cell=cell,
                report=_report_sequence,
                repair=args.repair,
            )
            items = course_data(specs, cell, repair=args.repair)
        except LaminateError as e:
            raise CommandError(escape(str(e), 500)) from None
        message, ids = send_enqueue(cell, items, args.timeout, session=s)
    print(f"{message}: job(s) {_ranges_text(ids)}")
    return 0


def _ranges_text(ids) -> str:
    from layla_daemon.commands import id_ranges

    return id_ranges(ids)


def parse_job_ids(words) -> list[int]:
    """``['12', '14-20']`` → [12, 14, 15, …, 20] (argparse type errors for anything else)."""
    out: list[int] = []
    for w in words:
        a, sep, b = w.partition("-")
        try:
            lo = int(a)
            hi = int(b) if sep else lo
        except ValueError:
            raise argparse.ArgumentTypeError(f"{w!r} is not a job id or a range like 12-20") from None
        if lo < 1 or hi < lo:
            raise argparse.ArgumentTypeError(f"{w!r}: job ids are positive, a range goes up (12-20)")
        if hi - lo >= 100_000:
            raise argparse.ArgumentTypeError(f"{w!r}: at most 100000 jobs in one range")
        out.extend(range(lo, hi + 1))
    return list(dict.fromkeys(out))


def run_cancel(args) -> int:
    from .common import load_cell_arg
    from layla_planner.messages import CancelRequest

    from .common import CommandError

    if bool(args.jobs) == bool(args.all):
        raise CommandError(
            "name the jobs to cancel (e.g. `layla cancel 12` or `layla cancel 12-20`) or --all", status=2
        )
    try:
        ids = parse_job_ids(args.jobs or [])
    except argparse.ArgumentTypeError as e:
        raise CommandError(str(e), status=2) from None
    cell = load_cell_arg(args)
    print(call(cell, "cancel", signed(cell, CancelRequest(ids=ids, all=args.all)), args.timeout).message)
    return 0


def run_simple(args) -> int:
    from .common import load_cell_arg
    from layla_planner.messages import Command, Empty

    cell = load_cell_arg(args)
    msg = Empty() if args.verb == "queue" else signed(cell, Command())
    reply = call(cell, args.verb, msg, args.timeout)
    if args.verb == "queue":
        print_queue(reply.jobs, reply.message)
    else:
        print(reply.message)
    return 0


def run_reset(args) -> int:
    from .common import load_cell_arg
    from layla_planner.messages import ResetRequest

    cell = load_cell_arg(args)
    print(call(cell, "reset", signed(cell, ResetRequest(fault=args.fault)), args.timeout).message)
    return 0


def print_queue(jobs, summary: str = "") -> None:
    from rich.table import Table

    from .common import make_console

    t = Table(title=f"queue: {summary}" if summary else "queue", title_justify="left")
    for col in ("job", "file", "layer", "course", "state", "reason"):
        t.add_column(col, overflow="fold")
    from pathlib import Path

    for j in jobs:
        t.add_row(
            str(j.id),
            Path(j.source).name,
            str(j.layer),
            str(j.course) + (" (rev)" if j.reversed else ""),
            j.state,
            j.reason,
        )
    make_console().print(t)
