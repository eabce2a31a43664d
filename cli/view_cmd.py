"""``layla view``: a 3D view of the cell in the browser — planned playback, live, or a recorded run.

The scene and the controllers are in :mod:`layla_tools.viewer`; this module parses the command
line, starts the viewer, prints the URL and waits (Ctrl-C to stop).
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys

from .common import add_cell_option, add_selection_options, laydown_speed, positive_mm

NAME = "view"
HELP = "3D view of the cell in the browser: planned playback, live deposition, recorded runs"

DESCRIPTION = """\
Serve a 3D view of the cell (robot, table and mold, laminate and TCP frames, courses) to a web
browser and print its URL. Three ways to use it:

  layla view FILE [--layer L] [--course C]   plan the courses (as 'layla plan' does) and play
                                             the robot laying them at real speed
                                             (--speed-factor to go faster); failed courses red
  layla view --live [--cell CELL]            follow the daemon: actual joints, every course of
                                             the laminate's layers coloured by its queue state
                                             (queued, laying, done, failed …), the TCP trail
  layla view --live --cell NAME              follow any cell on the bus (the router) by its name:
                                             the bus settings (and the robot and frames drawn)
                                             are those of the cell file found as usual
                                             ($LAYLA_CELL, ./cell.toml …; 'layla status --all'
                                             lists the cells)
  layla view --record RUN_DIR                replay a run of the daemon's records

The view opens framed on the laminate's courses; the Frame buttons (laminate, whole cell) point
the camera at them or at the whole cell with the arm. The TCP trail is coloured by laydown speed
(grey where the laser is off); the planned approach and retract are drawn next to each course.
The Collision folder shows the collision model the planner checks (the arm's and head's
capsules, table, mold, [[obstacle]] boxes) and, in playback, the closest pair of each course
and transfer: a segment between the two closest points, labelled with their distance, and a
button that jumps to that moment.
The page needs no internet: the viewer (viser) serves
every asset itself. It listens on 127.0.0.1 unless --host says otherwise."""

EPILOG = """\
examples:
  layla view demo                                  # the shipped demo laminate, all layers
  layla view ExampleAndreFlat --layer 1 --speed-factor 5
  layla view part.txt --layer 2 --course 1-4 --port 8090
  layla view --live --cell /etc/layla/cell.toml
  LAYLA_CELL=office.toml layla view --live --cell press2   # a cell on the shop's router
  layla view --record /var/lib/layla/records       # its newest run
  layla view --record records/run-20260101-120000 --speed-factor 2

Then open the printed URL (e.g. http://127.0.0.1:8080). From another machine use an SSH tunnel
(ssh -L 8080:127.0.0.1:8080 cellhost) rather than --host 0.0.0.0."""


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return v


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a TCP port, got {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"port {v} is not in 0..65535")
    return v


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        NAME, help=HELP, description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "file",
        metavar="FILE",
        nargs="?",
        help="laminate file to plan and play (or a shipped sample's name, e.g. demo); with "
        "--live or --record: a laminate whose courses to draw",
    )
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--live", action="store_true", help="follow the daemon of the cell over Zenoh")
    mode.add_argument(
        "--record",
        metavar="RUN_DIR",
        help="replay a run directory of the daemon's records (or a records directory: its newest run)",
    )
    add_selection_options(
        p,
        layer_help="planned playback: these layers",
        course_help="planned playback: these courses (of --layer, or of every layer)",
        short=False,
    )
    p.add_argument(
        "--speed",
        type=laydown_speed,
        metavar="V",
        help="planned playback: requested laydown speed, "
        "0.1 (m/s), 100mm/s or 6m/min (default: the cell's process.laydown_speed)",
    )
    p.add_argument(
        "--max-deviation",
        type=positive_mm,
        metavar="MM",
        help="planned playback: accept a smoothed course this far from jagged waypoints (mm; or 300um)",
    )
    p.add_argument(
        "--speed-factor",
        type=_positive,
        default=1.0,
        metavar="F",
        help="playback speed, multiple of real time (default 1; also in the page)",
    )
    p.add_argument("--no-loop", action="store_true", help="stop at the end instead of playing again")
    p.add_argument("--paused", action="store_true", help="start paused")
    add_cell_option(p)
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    p.add_argument(
        "--port", type=_port, default=8080, help="TCP port (default 8080; the next free one if taken; 0: any free port)"
    )
    p.add_argument("--duration", type=_positive, metavar="S", help="stop after S seconds (default: Ctrl-C)")
    p.set_defaults(func=run)
    return p


def _live_cell(args):
    """The cell ``--live`` follows. ``--cell NAME`` (a cell name, not a file here): the cell of that
    name on the bus of the cell file found as usual ($LAYLA_CELL, ./cell.toml, …: its ``[zenoh]``
    section, e.g. the shop's router; the robot, frames and mold are drawn from it too). Says on
    stderr which daemon it follows, or that none of that name answers yet (naming those that do)."""
    import re

    import msgspec

    from layla_planner import bus
    from layla_planner.messages import Empty, Status

    from .common import load_cell_arg

    name = args.cell
    if name is None or Path(name).exists() or name.endswith(".toml") or not re.fullmatch(r"[A-Za-z0-9_.\-]+", name):
        return load_cell_arg(args)
    args.cell = None
    base = load_cell_arg(args)
    cell = msgspec.structs.replace(base, name=name)
    say = lambda text: print(text, file=sys.stderr, flush=True)  # noqa: E731
    where = args.cell_source.describe() if args.cell_source.path is not None else "the built-in cell"
    with bus.session(cell.zenoh, cell=name, role="client") as s:
        try:
            st = bus.call(s, bus.Keys(name).cmd("status"), Empty(), Status, timeout=3.0)
        except bus.BusError:
            from layla_tools.status_view import every_cell

            others = [n for n, _st, _pl in every_cell(s, 2.0)]
            say(
                f"layla view: no daemon of cell {name!r} answers yet ({cell.zenoh.mode} mode, bus of {where}); "
                + (f"cells that answer: {', '.join(others)}" if others else "no cell answers")
                + " — the view waits for it"
            )
        else:
            say(f"layla view: following cell {name!r} ({st.state}; bus, robot and frames of {where})")
    return cell


def run(args) -> int:
    from layla_tools.viewer import (
        LiveFollower,
        Playback,
        ViewerApp,
        ViewerError,
        build_planned,
        build_record,
        require_viser,
        short_reason,
    )
    from .common import load_cell_arg

    from .common import CommandError, resolve_laminate

    if not (args.live or args.record or args.file):
        raise CommandError("give a laminate FILE to plan and play, --live or --record RUN_DIR (layla view --help)")
    if (args.live or args.record) and (args.layer is not None or args.course or args.speed or args.max_deviation):
        raise CommandError(
            "--layer, --course, --speed and --max-deviation are for planned playback (a FILE without --live/--record)"
        )
    try:
        require_viser()
    except ViewerError as e:
        raise CommandError(str(e)) from None
    cell = _live_cell(args) if args.live else load_cell_arg(args)
    laminate = resolve_laminate(args.file) if args.file else None
    say = lambda text: print(text, file=sys.stderr, flush=True)  # noqa: E731
    scenario = None
    if not args.live:
        try:
            if args.record:
                scenario = build_record(cell, args.record, laminate)
            else:
                scenario = build_planned(
                    cell,
                    laminate,
                    args.layer,
                    args.course,
                    args.speed,
                    None if args.max_deviation is None else args.max_deviation / 1e3,
                )
        except ViewerError as e:
            raise CommandError(str(e)) from None
    try:
        app = ViewerApp(cell, host=args.host, port=args.port)
    except ViewerError as e:
        raise CommandError(str(e)) from None
    controller: Playback | LiveFollower
    try:
        if args.live:
            controller = LiveFollower(app, cell, [laminate] if laminate else [])
            what = f"live view of cell {cell.name}"
        else:
            controller = Playback(app, scenario, args.speed_factor, loop=not args.no_loop, playing=not args.paused)
            failed = [it for it in scenario.items if it.state == "failed"]
            what = f"{scenario.title} ({scenario.timeline.duration:.1f} s)"
            for it in failed[:10]:
                say(f"  {it.label} failed: {short_reason(it.reason, 200)}")
            if len(failed) > 10:
                say(f"  … and {len(failed) - 10} more failed courses")
        app.start(controller)
        if args.port and app.port != args.port:
            say(f"layla view: port {args.port} is taken, serving on {app.port}")
        print(f"layla view: {app.url}  —  {what}", flush=True)
        if args.host not in ("127.0.0.1", "localhost", "::1"):
            say(f"layla view: listening on {args.host}: anyone who can reach this machine can watch")
        say("open the URL in a browser; Ctrl-C to stop")
        app.wait(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()
    return 0
