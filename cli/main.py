# PYTHON_ARGCOMPLETE_OK  (argcomplete: this entry point completes; see `layla completion`)
"""The ``layla`` command: one entry point, one module per subcommand.

Adding a subcommand
-------------------
Write a module ``cli/<name>_cmd.py`` exposing ``register(subparsers)``; it adds its parser with
``subparsers.add_parser(name, help=<one line>, description=...)`` and
``set_defaults(func=run)`` where ``run(args) -> int`` returns the exit status. Then name each
command it adds in :data:`COMMANDS`. A command line naming a command builds that module's
parsers only (``layla abort`` starts without importing the other ten); ``layla --help``, an
unknown command and shell completion build them all. Keep the module's top level cheap
(standard library only); import numpy/planner/zenoh inside ``run``.

Errors
------
``run`` reports problems the user caused by raising: :class:`cli.common.CommandError`, a
``LaminateError``, ``PlanningError`` or ``ConfigError`` of the planner, ``msgspec`` validation
and decode errors, or ``FileNotFoundError`` & co. for input files. :func:`main` prints those as
one line ``layla: error: <message>`` on stderr and returns 2 (a ``CommandError`` may carry
another status); ``LAYLA_DEBUG=1`` shows the traceback instead. A subcommand may extend
:data:`USER_ERRORS` in its ``register``. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from .common import EXIT_USAGE, CommandError, debug_enabled

#: Each command and the module that registers it, in the order ``layla --help`` lists them.
COMMANDS: dict[str, str] = {
    "plan": "cli.plan_cmd",
    "check": "cli.check_cmd",
    "cell": "cli.cell_cmd",
    "demo": "cli.demo_cmd",
    **dict.fromkeys(("enqueue", "queue", "pause", "resume", "abort", "cancel", "reset"), "cli.client_cmd"),
    "status": "cli.status_cmd",
    "daemon": "cli.service_cmd",
    "planner": "cli.service_cmd",
    "router": "cli.service_cmd",
    "view": "cli.view_cmd",
    "krl": "cli.krl_cmd",
    "rsi": "cli.rsi_cmd",
    "report": "cli.report_cmd",
    "completion": "cli.completion_cmd",
}

#: Subcommand modules, in the order ``layla --help`` lists them.
COMMAND_MODULES: list[str] = list(dict.fromkeys(COMMANDS.values()))

#: Exception classes reported as user errors, as ``(module, class name)``. Looked up only in
#: modules already imported (an exception of a class whose module was never imported cannot
#: occur), so ``layla --help`` does not pay for importing the planner.
USER_ERRORS: list[tuple[str, str]] = [
    ("layla_planner.laminate", "LaminateError"),
    ("layla_planner.pathsearch", "PlanningError"),
    ("layla_planner.cell", "ConfigError"),
    ("msgspec", "ValidationError"),
    ("msgspec", "DecodeError"),
    ("layla_planner.bus", "BusError"),
]

_OS_USER_ERRORS = (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError, FileExistsError)

DESCRIPTION = """\
LayLa (Laying Laminates) plans and runs automated fiber placement on an industrial robot.

From the tow centerlines of a laminate design (a text file of Layer/Course blocks of x y z
waypoints) it plans, per course, a joint trajectory sampled at every 4 ms RSI tick that lays
the tow at one constant laydown speed within the robot's joint limits, and (cell daemon) streams
it to a KUKA KR C4 controller through RSI."""

EPILOG = """\
Run 'layla COMMAND --help' for the options of a command.
exit status: 0 success, 1 some of the work failed (reported), 2 usage or input error.
Set LAYLA_DEBUG=1 to see a traceback instead of the one-line error message."""


def version() -> str:
    try:
        from importlib.metadata import PackageNotFoundError, version as _version

        return _version("layla")
    except PackageNotFoundError:  # pragma: no cover - running from a source tree
        return "unknown"


class _VersionAction(argparse.Action):
    """``--version``: the version is looked up only when asked (importlib.metadata costs a
    command like ``layla abort`` about 40 ms of start-up)."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings=option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"{parser.prog} {version()}")
        parser.exit()


def build_parser(modules: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``layla`` parser with the subcommands of ``modules`` (default :data:`COMMAND_MODULES`)."""
    parser = argparse.ArgumentParser(
        prog="layla", description=DESCRIPTION, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--version", action=_VersionAction, help="show the version and exit")
    subparsers = parser.add_subparsers(title="commands", metavar="COMMAND", dest="command")
    for name in COMMAND_MODULES if modules is None else modules:
        importlib.import_module(name).register(subparsers)
    return parser


def user_error_message(exc: BaseException) -> str | None:
    """The one-line message for an error the user caused, ``None`` for anything else (a bug)."""
    if isinstance(exc, CommandError):
        return str(exc)
    if isinstance(exc, _OS_USER_ERRORS):
        if exc.filename is not None:
            return f"{exc.filename}: {exc.strerror or exc}"
        return str(exc)
    for module, cls_name in USER_ERRORS:
        mod = sys.modules.get(module)
        cls = getattr(mod, cls_name, None) if mod is not None else None
        if isinstance(cls, type) and isinstance(exc, cls):
            return " ".join(str(exc).split("\n")) or cls_name
    return None


def _exit_code(code: object) -> int:
    if code is None:
        return 0
    if isinstance(code, int):
        return code
    print(code, file=sys.stderr)
    return 1


def command_modules(argv: Sequence[str]) -> list[str] | None:
    """The modules to build the parser of ``argv`` from: the one registering the command it
    names (its first word that is not an option: ``layla`` has no option taking a value), or
    ``None`` (all) for ``layla --help``, no or an unknown command, and shell completion."""
    if "_ARGCOMPLETE" in os.environ:
        return None
    for word in argv:
        if word == "--":
            return None
        if not word.startswith("-"):
            module = COMMANDS.get(word)
            return [module] if module else None
    return None


def _complete(parser: argparse.ArgumentParser) -> None:
    """Shell completion: argcomplete's shell hook runs ``layla`` with ``_ARGCOMPLETE`` set; this
    prints the candidates and exits. Without argcomplete, nothing (the command runs as typed)."""
    try:
        import argcomplete
    except ImportError:
        return
    argcomplete.autocomplete(parser)


def _chosen_parser(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.ArgumentParser:
    """The (sub)parser of the (sub)command ``argv`` names, e.g. ``layla cell init``'s."""
    while True:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        nxt = next((w for w in argv if subs and w in subs[0].choices), None)
        if nxt is None:
            return parser
        parser = subs[0].choices[nxt]
        argv = argv[argv.index(nxt) + 1 :]


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``layla`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    words = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(command_modules(words))
    if "_ARGCOMPLETE" in os.environ:
        _complete(parser)
    try:
        args, extra = parser.parse_known_args(words)
        if extra:  # said by the subcommand's parser: its usage, not the top level's
            _chosen_parser(parser, words).error(f"unrecognized arguments: {' '.join(extra)}")
    except SystemExit as e:  # --help, --version, usage errors (argparse already printed)
        return _exit_code(e.code)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help(sys.stderr)
        return EXIT_USAGE
    try:
        return int(func(args) or 0)
    except KeyboardInterrupt:
        if debug_enabled():
            raise
        print("layla: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `layla plan ... | head`: stop quietly
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return 1
    except Exception as e:
        message = user_error_message(e)
        if message is None or debug_enabled():
            raise
        print(f"layla: error: {message}", file=sys.stderr)
        return e.status if isinstance(e, CommandError) else EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
