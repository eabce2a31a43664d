"""Operator commands sent to the running daemon: enqueue, queue, pause, resume, abort, cancel, reset.

Every command but ``queue`` carries the cell's operator token (the file the daemon made,
:mod:`layla_daemon.auth`). ``enqueue`` reads the laminate files HERE, with this user's
permissions (regular files only, bounded size and line length), and sends the courses as laid:
the daemon never opens a file a client names."""

from __future__ import annotations

import argparse

from .common import add_cell_option, add_selection_options


def _cell_arg(p) -> None:
    add_cell_option(p)
    p.add_argument("--timeout", type=float, default=5.0, metavar="S", help="seconds to wait for the daemon (default 5)")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "enqueue", help="add courses to the daemon's queue",
        description="Add whole layers or chosen courses of one or more laminate files to the queue of the "
                    "running daemon. The daemon plans them (through the planner process) and lays them in order. "
                    "Whole layers are put in the order with the shortest transfers (planned here first, as "
                    "'layla plan --sequence' does; --file-order keeps the file's order); chosen courses keep "
                    "the order given. The files are read here, with your permissions (regular files only), "
                    "and the courses are sent to the daemon as laid; it needs the cell's operator token file.",
        epilog="examples:\n  layla enqueue demo --layer 1\n  layla enqueue part.txt --layer 5 --course 3,4,9\n"
               "  layla enqueue part.txt --layer 1-3 --course 1-10\n"
               "  layla enqueue a.txt b.txt            (every course of both files)",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("files", nargs="+", metavar="FILE", help="laminate file(s), or the name of a shipped sample")
    add_selection_options(p, course_help="course numbers in the layer(s), laid in the order given")
    p.add_argument("--reverse", action="store_true", help="lay the courses in the opposite direction")
    p.add_argument("--file-order", action="store_true",
                   help="lay whole layers in file order (default: each layer ordered for the shortest "
                        "transfers, as 'layla plan --sequence' plans it; chosen courses (--course) are "
                        "always laid in the order given)")
    p.add_argument("--allow-reverse", action="store_true",
                   help="when ordering whole layers, a course may be laid in either direction")
    p.add_argument("--repair", action="store_true",
                   help="let the planner repair the export defects whose repair is certain (e.g. x stored "
                        "in reverse order relative to y), as 'layla plan --repair' does; without it such a "
                        "course fails, naming the defect (see 'layla check')")
    _cell_arg(p)
    p.set_defaults(func=run_enqueue)
    for verb, text in (("queue", "show the daemon's queue (open to every user)"),
                       ("pause", "hold after the current course"),
                       ("resume", "continue after pause or abort (a fault is cleared by 'layla reset')"),
                       ("abort", "stop now: decelerate along the course (laser off), mark it interrupted")):
        q = subparsers.add_parser(verb, help=text, description=text[0].upper() + text[1:] + "."
                                  + ("" if verb == "queue" else " Needs the cell's operator token file."))
        _cell_arg(q)
        q.set_defaults(func=run_simple, verb=verb)
    c = subparsers.add_parser(
        "cancel", help="remove jobs that have not started (JOB, RANGE or --all)",
        description="Cancel jobs that are not being laid: queued, being planned, ready, or already prepared in "
                    "the stream (withdrawn from it). A course being laid is not cancelled: 'layla abort' stops it. "
                    "The answer says what was cancelled and what was not, and why. Needs the cell's operator "
                    "token file.",
        epilog="examples:\n  layla cancel 12\n  layla cancel 12-20 25\n  layla cancel --all",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    c.add_argument("jobs", nargs="*", metavar="JOB|RANGE", help="job ids or ranges (12-20)")
    c.add_argument("--all", action="store_true", help="every job that has not started")
    _cell_arg(c)
    c.set_defaults(func=run_cancel)
    r = subparsers.add_parser(
        "reset", help="clear a fault, naming it (the robot stays holding until 'layla resume')",
        description="Acknowledge and clear the daemon's fault. Name the fault you acknowledge (the name "
                    "'layla status' shows after FAULT); clearing a fault never moves the robot: "
                    "'layla resume' does.",
        epilog="example:\n  layla reset following-error", formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("fault", metavar="FAULT", help="the name of the fault to clear, as 'layla status' shows it")
    _cell_arg(r)
    r.set_defaults(func=run_reset)


def operator_token(cell) -> str:
    """The cell's operator token (the file the daemon made), or a CommandError saying why not."""
    from layla_daemon.auth import TokenError, read_token, token_path

    from .common import CommandError

    try:
        return read_token(token_path(cell))
    except TokenError as e:
        raise CommandError(str(e), status=1) from None


def signed(cell, msg):
    """``msg`` (a :class:`~layla_planner.messages.Command`) with the operator token and who sends it."""
    from layla_daemon.auth import client_name

    msg.token = operator_token(cell)
    msg.client = client_name()
    return msg


def call(cell, verb: str, msg, timeout: float, session=None):
    """One command to the daemon; returns its CommandReply (raises CommandError if not ok)."""
    from layla_planner import bus
    from layla_planner.messages import CommandReply

    from .common import CommandError

    def ask(s):
        try:
            return bus.call(s, bus.Keys(cell.name).cmd(verb), msg, CommandReply, timeout=timeout)
        except bus.BusTimeout as e:
            raise CommandError(f"{e}", status=1) from None

    if session is not None:
        reply = ask(session)
    else:
        with bus.session(cell.zenoh, cell=cell.name, role="client") as s:
            reply = ask(s)
    if not reply.ok:
        raise CommandError(reply.message, status=1)
    return reply


def check_laminate_file(path, max_bytes: int, max_line: int) -> None:
    """Refuse what is not a laminate file this user may read, before parsing it: not a regular
    file (FIFO, device, directory), larger than ``max_bytes``, a line longer than ``max_line``
    bytes. Messages name the file and the line, never quote its content, and escape control
    characters of the name. Opens without blocking (a FIFO never hangs the client)."""
    import errno
    import os
    import stat

    from layla_daemon.commands import escape

    from .common import CommandError

    name = escape(str(path), 200)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | getattr(os, "O_CLOEXEC", 0))
    except OSError as e:
        hint = " (you may only enqueue laminate files you can read)" if e.errno in (errno.EACCES, errno.EPERM) else ""
        raise CommandError(f"{name}: cannot open it: {e.strerror}{hint}") from None
    with os.fdopen(fd, "rb", buffering=0) as f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode):
            kind = ("a FIFO" if stat.S_ISFIFO(st.st_mode) else "a character device" if stat.S_ISCHR(st.st_mode)
                    else "a block device" if stat.S_ISBLK(st.st_mode) else "a directory" if stat.S_ISDIR(st.st_mode)
                    else "a socket" if stat.S_ISSOCK(st.st_mode) else "not a regular file")
            raise CommandError(f"{name}: is {kind}, not a laminate file (only regular files are read)")
        if st.st_size > max_bytes:
            raise CommandError(f"{name}: {st.st_size} bytes, larger than the {max_bytes} bytes a laminate file "
                               "may have ([commands] max_laminate_bytes in the cell file)")
        line, run, total = 1, 0, 0
        while True:
            try:
                chunk = f.read(1 << 20)
            except OSError as e:
                raise CommandError(f"{name}: cannot read it: {e.strerror}") from None
            if not chunk:
                break
            total += len(chunk)
            if total > max_bytes:
                raise CommandError(f"{name}: grew past {max_bytes} bytes while being read")
            start = 0
            while True:
                nl = chunk.find(b"\n", start)
                seg = (nl if nl != -1 else len(chunk)) - start
                if run + seg > max_line:
                    raise CommandError(f"{name}:{line}: line longer than {max_line} bytes: not a laminate file "
                                       "([commands] max_line_bytes in the cell file)")
                if nl == -1:
                    run += seg
                    break
                run, line, start = 0, line + 1, nl + 1


def course_data(specs, cell, limits=None, repair: bool = False):
    """The courses of ``specs`` (CourseSpec list from :func:`expand`) as the daemon lays them,
    read here with this user's permissions: each stacked on the plies below it
    (:func:`layla_planner.placement.course_as_laid`) with its file's mold box and the mold surface
    of its layer (:func:`layla_planner.surface.laminate_mold`, as ``layla plan`` builds it: the
    cell's ``[mold] mesh``, whose digest only is sent — the planner reads its own cell's mesh —
    else reconstructed from all waypoints of the file). ``repair``: ``--repair``."""
    from layla_planner.laminate import index_laminate
    from layla_planner.messages import CourseData, MoldData
    from layla_planner.placement import MoldBox, Placement, course_as_laid, resolve_stacking
    from layla_planner.surface import SurfaceError, file_digest, laminate_mold

    from .common import CommandError

    files = {}
    out = []
    for sp in specs:
        f = files.get(sp.source)
        if f is None:
            lim = limits or cell.commands
            check_laminate_file(sp.source, lim.max_laminate_bytes, lim.max_line_bytes)
            idx = index_laminate(sp.source)
            stacking = resolve_stacking(idx, cell, "auto")
            try:
                mesh = cell.mold.mesh
                mold = (laminate_mold(idx, cell, stacking.mode, mesh=mesh), file_digest(mesh) if mesh else "")
            except SurfaceError as e:
                raise CommandError(str(e)) from None
            f = files[sp.source] = (idx, stacking, MoldBox.from_index(idx, cell, Placement(), stacking), mold)
        idx, stacking, box, (mold, digest) = f
        c = course_as_laid(idx, sp.layer, sp.course, cell, stacking=stacking)
        out.append(CourseData.for_course(c, sp.reversed, box, MoldData.of(mold, sp.layer, digest), repair))
    return out


def enqueue_requests(cell, items, max_bytes: int | None = None):
    """EnqueueRequests (signed) for ``items`` (CourseData), each under the daemon's size cap."""
    from layla_planner import bus
    from layla_planner.messages import EnqueueRequest

    from .common import CommandError

    limit = int(0.95 * (max_bytes or cell.commands.max_enqueue_bytes)) - 1024
    parts, cur, size = [], [], 0
    for it in items:
        n = len(bus.pack(it))
        if n > limit:
            raise CommandError(f"{it.source} L{it.layer} C{it.course}: {n} bytes of course data, more than one "
                               f"enqueue message may carry ({limit}; [commands] max_enqueue_bytes)")
        if cur and size + n > limit:
            parts.append(cur)
            cur, size = [], 0
        cur.append(it)
        size += n
    if cur:
        parts.append(cur)
    return [signed(cell, EnqueueRequest(items=p)) for p in parts]


def send_enqueue(cell, items, timeout: float, session=None):
    """Enqueue CourseData ``items`` (in several messages when large); returns (message, ids)."""
    from .common import CommandError

    reqs = enqueue_requests(cell, items)
    ids, msg = [], ""
    for k, req in enumerate(reqs):
        try:
            reply = call(cell, "enqueue", req, timeout, session=session)
        except CommandError as e:
            if not ids:
                raise
            raise CommandError(f"{e} — after {k} of {len(reqs)} parts of this enqueue were queued "
                               f"(jobs {ids[0]}–{ids[-1]}); `layla cancel {ids[0]}-{ids[-1]}` removes them",
                               status=1) from None
        ids += reply.ids
        msg = reply.message
    if len(reqs) > 1:
        msg = msg.replace(f"enqueued {len(reqs[-1].items)} course(s)", f"enqueued {len(ids)} course(s) in {len(reqs)} parts")
    return msg, ids


def expand(files, layers, courses, reverse, *, order: str = "sequence", allow_reverse: bool = False,
           cell=None, report=None, placement=None, repair: bool = False):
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
    lim = (cell.commands if cell is not None else None)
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

            lp = plan_laminate(idx, cell or default_cell(), layers=list(layers) if layers else None,
                               placement=placement or Placement(),
                               options=PlanOptions(reverse=reverse, repair=repair), allow_reverse=allow_reverse,
                               start=q_prev, end="home" if i == len(todo) - 1 else None,
                               compare=report is not None)
            if lp.sequence.steps:
                q_prev = lp.sequence.steps[-1].course.q_end
            if report is not None:
                report(path, lp)
            items += [CourseSpec(source=source, layer=la, course=c, reversed=rev)
                      for la, c, rev in lp.laying_order()]
            continue
        for entry in idx.select(layers or None, courses):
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
    from .common import load_cell_arg
    from layla_planner.laminate import LaminateError

    from layla_daemon.commands import escape

    from .common import CommandError

    cell = load_cell_arg(args)
    operator_token(cell)  # no token: say so before reading and planning the files
    try:
        specs = expand(args.files, args.layer, args.course, args.reverse,
                       order="file" if args.file_order else "sequence", allow_reverse=args.allow_reverse,
                       cell=cell, report=_report_sequence, repair=args.repair)
        items = course_data(specs, cell, repair=args.repair)
    except LaminateError as e:
        raise CommandError(escape(str(e), 500)) from None
    message, ids = send_enqueue(cell, items, args.timeout)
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
        raise CommandError("name the jobs to cancel (e.g. `layla cancel 12` or `layla cancel 12-20`) or --all",
                           status=2)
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
        t.add_row(str(j.id), Path(j.source).name, str(j.layer), str(j.course) + (" (rev)" if j.reversed else ""),
                  j.state, j.reason)
    make_console().print(t)
