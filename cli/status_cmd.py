"""``layla status``: the live status view with keys (Textual), or plain lines when piped."""

from __future__ import annotations

import argparse

from .common import add_cell_option


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "status",
        help="live status of the daemon, with keys to pause, resume, abort",
        description="Follow the daemon's status (published at 10 Hz).\n\n"
        "On a terminal, a live view: the current course (phase, progress, time left, planned\n"
        "and measured speed, laser set-point), the RSI link as the robot saw it, the queue with\n"
        "each course's verdict and the last events. The first line says how old the status is\n"
        "('updated 0.3 s ago'); a red DAEMON SILENT when the daemon stops answering.\n"
        "Keys: p pause, r resume, a abort (asks; y to confirm), q quit — sent as\n"
        "'layla pause/resume/abort' send them, with the cell's operator token (without it the\n"
        "view still shows everything, the keys are refused).\n\n"
        "Piped, or with --plain: one line per --period seconds.",
        epilog="examples:\n  layla status --cell cell.toml\n  layla status --plain --period 5 >> status.log\n"
        "  layla status --once",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_cell_option(p)
    p.add_argument(
        "--plain",
        action="store_true",
        help="one line per --period seconds instead of the live view (the default when stdout is not a terminal)",
    )
    p.add_argument("--once", action="store_true", help="print one snapshot and exit")
    p.add_argument(
        "--all",
        action="store_true",
        help="one line for every cell whose daemon answers on the router (the cell file's [zenoh] "
        "section says which router), then exit; waits --timeout seconds for the answers (default 2)",
    )
    p.add_argument("--period", type=float, default=1.0, metavar="S", help="seconds between plain lines (default 1)")
    p.add_argument("--duration", type=float, metavar="S", help="stop following after S seconds")
    p.add_argument(
        "--timeout",
        type=float,
        default=None,
        metavar="S",
        help="seconds to wait for the daemon's first status and for each command (default 5; --all: 2)",
    )
    p.set_defaults(func=run)


def run(args) -> int:
    from layla_tools.status_view import BusStatusSource, ClientCommands, plain_lines, render, status_line

    from .common import CommandError, is_terminal, load_cell_arg, make_console

    cell = load_cell_arg(args)
    if args.all:
        return _every_cell(cell, 2.0 if args.timeout is None else args.timeout)
    if args.timeout is None:
        args.timeout = 5.0
    source = BusStatusSource(cell)
    try:
        st = source.query(args.timeout)
        if st is None:
            raise CommandError(
                f"no status from the daemon of cell '{cell.name}' within {args.timeout:g} s: "
                "is it running ('layla daemon --cell …')?",
                status=1,
            )
        if args.once:
            if is_terminal():
                make_console().print(render(st))
            else:
                print(status_line(st))
            return 0
        if args.plain or not is_terminal():
            try:
                for line in plain_lines(source, args.period, args.duration):
                    print(line, flush=True)
            except KeyboardInterrupt:
                pass
            return 0
        from layla_tools.status_app import StatusApp

        StatusApp(source, ClientCommands(cell, args.timeout, session=source.session), duration=args.duration).run()
        return 0
    finally:
        source.close()


def _every_cell(cell, timeout: float) -> int:
    from layla_planner import bus
    from layla_tools.status_view import cells_table, every_cell

    from .common import CommandError

    with bus.session(cell.zenoh, cell=cell.name, role="client") as s:
        cells = every_cell(s, timeout)
    if not cells:
        where = ", ".join(cell.zenoh.connect) or "loopback"
        raise CommandError(f"no daemon answered within {timeout:g} s ({cell.zenoh.mode} mode, {where})", status=1)
    for line in cells_table(cells):
        print(line)
    return 0
