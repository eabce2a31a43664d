"""Operator commands sent to the running daemon: enqueue, queue, pause, resume, abort, cancel."""

from __future__ import annotations

import argparse


def _cell_arg(p) -> None:
    p.add_argument("--cell", metavar="CELL.toml", help="cell configuration (default: the reference cell)")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S", help="seconds to wait for the daemon (default 5)")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "enqueue", help="add courses to the daemon's queue",
        description="Add whole layers or chosen courses of one or more laminate files to the queue of the "
                    "running daemon. The daemon plans them (through the planner process) and lays them in order. "
                    "Whole layers are put in the order with the shortest transfers (planned here first, as "
                    "'layla plan --sequence' does; --file-order keeps the file's order); chosen courses keep "
                    "the order given.",
        epilog="examples:\n  layla enqueue demo --layer 1\n  layla enqueue part.txt --layer 5 --course 3 4 9\n"
               "  layla enqueue a.txt b.txt            (every course of both files)",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("files", nargs="+", metavar="FILE", help="laminate file(s), or the name of a shipped sample")
    p.add_argument("--layer", "-l", type=int, action="append", metavar="L",
                   help="layer number (repeat for several; default: every layer)")
    p.add_argument("--course", "-c", type=int, nargs="+", metavar="C", help="course numbers in the layer (default: all)")
    p.add_argument("--reverse", action="store_true", help="lay the courses in the opposite direction")
    p.add_argument("--file-order", action="store_true",
                   help="lay whole layers in file order (default: each layer ordered for the shortest "
                        "transfers, as 'layla plan --sequence' plans it; chosen courses (--course) are "
                        "always laid in the order given)")
    p.add_argument("--allow-reverse", action="store_true",
                   help="when ordering whole layers, a course may be laid in either direction")
    _cell_arg(p)
    p.set_defaults(func=run_enqueue)
    for verb, text in (("queue", "show the daemon's queue"),
                       ("pause", "hold after the current course"),
                       ("resume", "continue after pause, abort or a fault"),
                       ("abort", "stop now: decelerate along the course (laser off), mark it interrupted"),
                       ("cancel", "remove every queued course that has not started")):
        q = subparsers.add_parser(verb, help=text, description=text[0].upper() + text[1:] + ".")
        _cell_arg(q)
        q.set_defaults(func=run_simple, verb=verb)
    r = subparsers.add_parser(
        "reset", help="clear a fault, naming it (the robot stays holding until 'layla resume')",
        description="Acknowledge and clear the daemon's fault. Name the fault you acknowledge (the name "
                    "'layla status' shows after FAULT); clearing a fault never moves the robot: "
                    "'layla resume' does.",
        epilog="example:\n  layla reset following-error", formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("fault", metavar="FAULT", help="the name of the fault to clear, as 'layla status' shows it")
    _cell_arg(r)
    r.set_defaults(func=run_reset)


def call(cell, verb: str, msg, timeout: float):
    """One command to the daemon; returns its CommandReply (raises CommandError if not ok)."""
    from layla_planner import bus
    from layla_planner.messages import CommandReply

    from .common import CommandError

    with bus.session(cell.zenoh, cell=cell.name, role="client") as s:
        try:
            reply = bus.call(s, bus.Keys(cell.name).cmd(verb), msg, CommandReply, timeout=timeout)
        except bus.BusTimeout as e:
            raise CommandError(f"{e}", status=1) from None
    if not reply.ok:
        raise CommandError(reply.message, status=1)
    return reply


def expand(files, layers, courses, reverse, *, order: str = "sequence", allow_reverse: bool = False,
           cell=None, report=None, placement=None):
    """CourseSpec list for files × layers × courses (validated against the files' indexes).

    Whole layers (``courses`` None) are put in laying order by
    :func:`layla_planner.sequencing.plan_laminate` (``order="sequence"``, the default: the
    robot starts at home, each file continues where the previous one ended; courses the planner
    cannot plan follow the others of their layer, where the daemon reports them failed) or kept
    in file order (``order="file"``). Chosen courses are kept in the order given. ``report`` is
    called ``report(path, laminate_plan)`` for every sequenced file. ``placement``
    (:class:`layla_planner.placement.Placement`, default: auto stacking, no offset) is the one the
    daemon will lay the courses with.
    """
    from layla_planner.laminate import index_laminate
    from layla_planner.messages import CourseSpec

    from .common import resolve_laminate

    if order not in ("sequence", "file"):
        raise ValueError(f"order must be 'sequence' or 'file', got {order!r}")
    items = []
    todo = []
    for f in files:
        path = resolve_laminate(f)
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

            lp = plan_laminate(idx, cell or default_cell(), layers=list(layers) if layers else None,
                               placement=placement or Placement(),
                               options=PlanOptions(reverse=reverse), allow_reverse=allow_reverse,
                               start=q_prev, end="home" if i == len(todo) - 1 else None,
                               compare=report is not None)
            if lp.sequence.steps:
                q_prev = lp.sequence.steps[-1].course.q_end
            if report is not None:
                report(path, lp)
            items += [CourseSpec(source=source, layer=la, course=c, reversed=rev)
                      for la, c, rev in lp.laying_order()]
            continue
        for layer in (layers or idx.layers()):
            for entry in idx.select(layer, courses):
                items.append(CourseSpec(source=source, layer=entry.layer, course=entry.course,
                                        reversed=reverse))
    return items


def _report_sequence(path, lp) -> None:
    """What the ordering of whole layers found (printed by ``layla enqueue``)."""
    seq, base = lp.sequence, lp.file_order
    line = f"{path.name}: {len(seq.steps)} course(s) ordered for the shortest transfers"
    if base is not None and base is not seq and base.total > 0:
        line += (f" (transfers {seq.transfer_time:.1f} s instead of {base.transfer_time:.1f} s in file order, "
                 f"{base.total - seq.total:.1f} s of {base.total:.0f} s saved)")
    print(line)
    if lp.unplanned:
        why = {(p.layer, p.course): p.message for p in lp.problems}
        print(f"warning: {len(lp.unplanned)} course(s) cannot be planned and will fail:")
        for la, c in lp.unplanned[:10]:
            print(f"  L{la} C{c}: {why.get((la, c), '?')}")
        if len(lp.unplanned) > 10:
            print(f"  … and {len(lp.unplanned) - 10} more")


def run_enqueue(args) -> int:
    from layla_planner.cell import load_cell
    from layla_planner.messages import EnqueueRequest

    cell = load_cell(args.cell)
    items = expand(args.files, args.layer, args.course, args.reverse,
                   order="file" if args.file_order else "sequence", allow_reverse=args.allow_reverse,
                   cell=cell, report=_report_sequence)
    reply = call(cell, "enqueue", EnqueueRequest(items=items), args.timeout)
    print(f"{reply.message}: job(s) {', '.join(map(str, reply.ids))}")
    return 0


def run_simple(args) -> int:
    from layla_planner.cell import load_cell
    from layla_planner.messages import Empty

    cell = load_cell(args.cell)
    reply = call(cell, args.verb, Empty(), args.timeout)
    if args.verb == "queue":
        print_queue(reply.jobs, reply.message)
    else:
        print(reply.message)
    return 0


def run_reset(args) -> int:
    from layla_planner.cell import load_cell
    from layla_planner.messages import ResetRequest

    cell = load_cell(args.cell)
    print(call(cell, "reset", ResetRequest(fault=args.fault), args.timeout).message)
    return 0


def print_queue(jobs, summary: str = "") -> None:
    from rich.table import Table

    from .common import make_console

    t = Table(title=f"queue: {summary}" if summary else "queue", title_justify="left")
    for col in ("job", "file", "layer", "course", "state", "reason"):
        t.add_column(col, overflow="fold")
    from pathlib import Path

    for j in jobs:
        t.add_row(str(j.id), Path(j.source).name, str(j.layer), str(j.course) + (" (rev)" if j.reversed else ""),
                  j.state, j.reason)
    make_console().print(t)
