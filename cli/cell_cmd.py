"""``layla cell init|show|schema``: a cell file to start from, the effective cell, its schema."""

from __future__ import annotations

import argparse
import sys

from .common import CommandError, add_cell_option

DESCRIPTION = """\
The cell file (TOML) describes one cell: robot, tool, where the laminate lies, process, limits,
RSI and Zenoh settings, where records and the queue go. Every command that takes --cell finds it
in this order: --cell FILE, $LAYLA_CELL, ./cell.toml, /etc/layla/cell.toml, else the built-in
reference cell (KR 210 R2700 extra on a flat table, RSI on 127.0.0.1:49152)."""

EPILOG = """\
examples:
  layla cell init                       # ./cell.toml: every key, its default and what it means
  layla cell init /etc/layla/cell.toml --name press-2
  layla cell show                       # which file is used, and its effective values
  layla cell schema > cell.schema.json  # for editors (e.g. Taplo / Even Better TOML)"""

#: The first lines of the file ``layla cell init`` writes.
INIT_HEADER = """\
LayLa cell file: every key with its default value and what it means ('layla cell init').
Lengths in metres, angles in degrees (keys ending in _deg), speeds in m/s, times in s.
Delete what you keep at its default, or leave it: a key left out takes its default.
Commands find this file by --cell FILE, $LAYLA_CELL, ./cell.toml or /etc/layla/cell.toml.
Check it with 'layla cell show --cell FILE'."""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "cell",
        help="cell file: write a commented one, show the effective cell, JSON Schema",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(title="commands", metavar="COMMAND", dest="cell_command")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    i = sub.add_parser(
        "init",
        help="write a cell file with every key, its default and its meaning",
        description="Write a commented cell file: every key with its default value. "
        "Refuses to overwrite an existing file unless --force.",
    )
    i.add_argument(
        "path",
        nargs="?",
        default="cell.toml",
        metavar="PATH",
        help="file to write (default ./cell.toml; '-' for standard output)",
    )
    i.add_argument("--name", help="cell name (the Zenoh key prefix layla/<name>/; default cell1)")
    i.add_argument("--force", action="store_true", help="overwrite an existing file")
    i.set_defaults(func=run_init)
    s = sub.add_parser(
        "show",
        help="print the effective cell and which file it came from",
        description="Print the cell the other commands would use (same lookup as "
        "theirs), after defaults: every key, values that differ from the "
        "defaults marked '# default: ...'.",
    )
    add_cell_option(s)
    s.set_defaults(func=run_show)
    j = sub.add_parser(
        "schema",
        help="print the JSON Schema of the cell file",
        description="Print the JSON Schema of the cell file (generated from the "
        "configuration types), for editors that validate TOML.",
    )
    j.set_defaults(func=run_schema)


def init_text(name: str | None = None) -> str:
    """The text ``layla cell init`` writes."""
    import msgspec

    from layla_planner.cell import cell_toml, default_cell

    cfg = default_cell()
    if name is not None:
        cfg = msgspec.structs.replace(cfg, name=name)
    return cell_toml(cfg, header=INIT_HEADER)


def run_init(args) -> int:
    from pathlib import Path

    if args.name is not None and not args.name.replace("-", "").replace("_", "").isalnum():
        raise CommandError(f"--name {args.name!r}: use letters, digits, '-' and '_' (it is a Zenoh key part)")
    text = init_text(args.name)
    if args.path == "-":
        sys.stdout.write(text)
        return 0
    path = Path(args.path)
    if path.exists() and not args.force:
        raise CommandError(f"{path}: exists; not overwritten (--force to replace it)")
    if not path.parent.is_dir():
        raise CommandError(f"{path.parent}: no such directory")
    path.write_text(text)
    print(
        f"wrote {path}: edit it, check it with 'layla cell show --cell {path}', "
        f"use it with --cell {path} or LAYLA_CELL={path.resolve()}",
        file=sys.stderr,
    )
    return 0


def run_show(args) -> int:
    from layla_planner.cell import cell_toml, default_cell, locate_cell

    cell, src = locate_cell(args.cell)
    sys.stdout.write(
        cell_toml(cell, comments=False, defaults=default_cell(), header=f"cell {cell.name!r}: {src.describe()}")
    )
    return 0


def run_schema(args) -> int:
    import msgspec

    from layla_planner.cell import cell_schema

    sys.stdout.write(msgspec.json.format(msgspec.json.encode(cell_schema()), indent=2).decode() + "\n")
    return 0
