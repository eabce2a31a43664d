"""Helpers shared by the ``layla`` subcommands.

Kept light on purpose (standard library only at import time): ``layla --help`` imports every
subcommand module, so anything heavy (numpy, pinocchio, the planner) is imported inside the
command's ``run`` function, not at module level.
"""

from __future__ import annotations

import argparse
import errno
import math
import os
import sys
from pathlib import Path

from layla_tools.client import ClientError

#: Exit statuses shared by all subcommands.
EXIT_OK = 0
EXIT_FAILED = 1
"""The command ran but part of the work failed (e.g. some courses could not be planned)."""
EXIT_USAGE = 2
"""Bad command line or bad input (file missing or malformed, unknown layer, bad cell file)."""

#: Environment variable that turns user-error messages back into full tracebacks.
DEBUG_ENV = "LAYLA_DEBUG"


#: A problem the user caused or can fix, reported as one ``layla: error: ...`` line: the client
#: library's error, so what it raises and what the subcommands raise are caught alike.
CommandError = ClientError


#: BLAS thread count for the planning and daemon processes (and their workers) unless the
#: environment sets one: LayLa's matrices are small, and OpenBLAS's idle threads spin — one
#: worker per CPU with several BLAS threads each spent about a third of the CPU time waiting,
#: CPU a busy cell's reply path needs.
BLAS_THREADS = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def one_blas_thread() -> None:
    """One BLAS thread per process unless the environment says otherwise; call before numpy
    is imported (child processes inherit it)."""
    for name, value in BLAS_THREADS.items():
        os.environ.setdefault(name, value)


def debug_enabled() -> bool:
    """True when ``LAYLA_DEBUG`` is set to anything but empty/``0``."""
    return os.environ.get(DEBUG_ENV, "") not in ("", "0")


# --------------------------------------------------------------------------------------------
# shipped sample laminates
# --------------------------------------------------------------------------------------------
def _samples_dir():
    from importlib import resources

    return resources.files("layla_planner") / "data" / "laminates"


def shipped_laminates() -> list[str]:
    """File names of the sample laminates shipped in the ``layla_planner`` package."""
    try:
        return sorted(p.name for p in _samples_dir().iterdir() if p.name.endswith(".txt"))
    except (FileNotFoundError, ModuleNotFoundError):  # pragma: no cover - broken install
        return []


def resolve_laminate(name: str) -> Path:
    """The laminate file ``name``: a path if it exists, else a shipped sample of that name.

    A sample is looked up only for a bare name (no directory part), with or without ``.txt``
    (``simplePath`` and ``simplePath.txt`` both work). Raises :class:`FileNotFoundError` whose
    message lists the samples.
    """
    path = Path(name)
    if path.exists():
        if path.is_dir():
            raise IsADirectoryError(errno.EISDIR, "is a directory, expected a laminate file", name)
        return path
    if path.name != name or name in ("", ".", ".."):
        raise FileNotFoundError(errno.ENOENT, "no such file", name)
    for candidate in (name, name + ".txt"):
        sample = _samples_dir() / candidate
        if sample.is_file():
            return Path(str(sample))
    samples = ", ".join(s.removesuffix(".txt") for s in shipped_laminates())
    raise FileNotFoundError(errno.ENOENT, f"no such file, nor a shipped sample of that name (samples: {samples})", name)


# --------------------------------------------------------------------------------------------
# output
# --------------------------------------------------------------------------------------------
def output_path(out: str, *, directory: bool, option: str = "--out") -> Path:
    """The path ``option`` names, checked before any work is done. Nothing makes directories the
    user did not name: a file goes into a directory that exists; a ``directory`` output is made
    if missing, but only itself, inside one that exists. A :class:`CommandError` says which
    directory does not exist (or what is in the way)."""
    path = Path(out)
    if directory and path.is_dir():
        return path
    if path.exists() and (directory or path.is_dir()):
        raise CommandError(f"{option} {out}: exists and is not a {'directory' if directory else 'file'}")
    parent = path.parent
    if not parent.is_dir():
        what = "is not a directory" if parent.exists() else "does not exist"
        raise CommandError(
            f"{option} {out}: the directory {parent} {what} (create it first, or name a path in an existing directory)"
        )
    return path


def is_terminal(stream=None) -> bool:
    stream = sys.stdout if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def make_console(stream=None):
    """A rich Console on ``stream`` (default: the current ``sys.stdout``).

    Not a terminal (pipe, file, CI log): no colours, no cursor tricks and a fixed width of 160
    columns (unless ``COLUMNS`` says otherwise) so report tables are not squeezed to 80.
    """
    from rich.console import Console

    stream = sys.stdout if stream is None else stream
    if is_terminal(stream) or os.environ.get("COLUMNS"):
        return Console(file=stream, highlight=False)
    return Console(file=stream, width=160, highlight=False, no_color=True, soft_wrap=False)


def course_numbers(text: str) -> list[int]:
    """``"5"``, ``"1-4"``, ``"1,3,7-9"`` → list of course numbers."""
    out: list[int] = []
    for part in text.replace(" ", "").split(","):
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            hint = ""
            if ":" in text:
                lay, _, crs = text.partition(":")
                hint = f" (a LAYER:COURSE pair? say --layer {lay} --course {crs})"
            raise argparse.ArgumentTypeError(f"expected numbers like 5, 1-4 or 1,3,7-9; got {text!r}{hint}") from None
        if a < 0 or b < a:
            raise argparse.ArgumentTypeError(f"bad course range {part!r}")
        if b - a > 100000:
            raise argparse.ArgumentTypeError(f"course range {part!r} is too large")
        out.extend(range(a, b + 1))
    if not out:
        raise argparse.ArgumentTypeError(f"no course number in {text!r}")
    return out


class _NumberList(argparse.Action):
    """Collects ``--layer``/``--course`` values: each a :func:`course_numbers` spec; several
    values and repeated options add up, in the order given, duplicates dropped."""

    def __call__(self, parser, namespace, values, option_string=None):
        groups = values if self.nargs not in (None, "?") else [values]
        out = list(getattr(namespace, self.dest, None) or [])
        for group in groups:
            out += [n for n in group if n not in out]
        setattr(namespace, self.dest, out)


#: The one selection grammar, for every command's help.
SELECTION_HELP = "5, 1-4 or 1,3,7-9; may be repeated"


def add_selection_options(
    parser: argparse.ArgumentParser, *, layer_help: str = "", course_help: str | None = "", short: bool = True
) -> None:
    """``--layer`` and ``--course`` (``course_help=None``: no ``--course``) of a command that
    selects courses, in the one grammar of :func:`course_numbers` (``--layer 1,3 --course 1-3,7``).

    Both end up as a list of numbers (or None: every layer / course). ``--course`` also takes
    several specs after one flag (``--course 6 7 8``); ``--layer`` one per flag, so that a file
    argument after it is not taken for a layer."""
    lflags = ["--layer", "-l"] if short else ["--layer"]
    parser.add_argument(
        *lflags,
        type=course_numbers,
        action=_NumberList,
        metavar="L",
        help=(layer_help or "layer numbers") + f" ({SELECTION_HELP}; default: every layer)",
    )
    if course_help is not None:
        cflags = ["--course", "-c"] if short else ["--course"]
        parser.add_argument(
            *cflags,
            type=course_numbers,
            action=_NumberList,
            nargs="+",
            metavar="C",
            help=(course_help or "course numbers") + f" ({SELECTION_HELP}, or several after "
            "one --course; default: every course)",
        )


#: Units a speed or a length may be typed in, with their factor to m/s or m.
SPEED_UNITS = {"m/s": 1.0, "mm/s": 1e-3, "m/min": 1.0 / 60.0, "mm/min": 1e-3 / 60.0}
LENGTH_UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6, "µm": 1e-6}


def quantity(text: str, units: dict[str, float], default: str, what: str) -> float:
    """``text`` as a number with an optional unit of ``units`` (``100mm/s``, ``0.1 m/s``); a bare
    number is in ``default``. Returns the value in SI (m/s or m)."""
    s = text.strip().replace(" ", "")
    for unit in sorted(units, key=len, reverse=True):
        if s.lower().endswith(unit):
            num, u = s[: -len(unit)], unit
            break
    else:
        num, u = s, default
    try:
        v = float(num)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a {what} ({', '.join(units)}; a bare number is {default}), got {text!r}"
        ) from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite {what}, got {text!r}")
    return v * units[u]


def laydown_speed(text: str) -> float:
    """A laydown speed, m/s: ``0.1``, ``0.1m/s``, ``100mm/s`` or ``6m/min``; bare numbers are m/s."""
    v = quantity(text, SPEED_UNITS, "m/s", "speed")
    if not (0.0 < v < 2.0):
        hint = ""
        if text.strip().replace(".", "", 1).isdigit() and 0.0 < v * 1e-3 < 2.0:
            hint = f" — did you mean {text.strip()}mm/s ({v * 1e-3:g} m/s)?"
        raise argparse.ArgumentTypeError(f"laydown speed {v:g} m/s is not in (0, 2){hint}")
    return v


def positive_mm(text: str) -> float:
    """A positive length in mm: ``0.3``, ``0.3mm``, ``300um`` or ``0.0003m``; bare numbers are mm.
    Returns mm (what the options that take it expect)."""
    v = quantity(text, LENGTH_UNITS, "mm", "length") * 1e3
    if not v > 0.0:
        raise argparse.ArgumentTypeError(f"must be a positive length, got {text}")
    if v > 50.0:
        raise argparse.ArgumentTypeError(
            f"{v:g} mm is not a plausible deviation (at most 50 mm; a bare number is in mm)"
        )
    return v


# --------------------------------------------------------------------------------------------
# the cell file: one lookup for every command
# --------------------------------------------------------------------------------------------
CELL_HELP = (
    "cell file (default: $LAYLA_CELL, else ./cell.toml, else /etc/layla/cell.toml, else the "
    "built-in reference cell; 'layla cell show' tells which)"
)


def add_cell_option(parser: argparse.ArgumentParser, help: str = CELL_HELP) -> None:
    """The ``--cell CELL.toml`` option every command that talks to or plans for a cell takes."""
    parser.add_argument("--cell", metavar="CELL.toml", help=help)


def load_cell_arg(args, *, log: bool = False):
    """The cell of ``args.cell`` by the lookup order of :func:`layla_planner.cell.find_cell_file`.

    Says which file it uses: with ``log`` (the long-running processes) always, as a log record of
    ``layla.cell``; otherwise on stderr when a file was found without being named with
    ``--cell`` ($LAYLA_CELL, ./cell.toml, /etc/layla/cell.toml: the user did not say which, so
    they are told; the built-in cell, the plain default, goes unsaid). Returns the
    configuration; ``args.cell_source`` keeps where it came from."""
    from layla_planner.cell import locate_cell

    cell, src = locate_cell(getattr(args, "cell", None))
    args.cell_source = src
    if log:
        import logging

        logging.getLogger("layla.cell").info("cell %r: %s", cell.name, src.describe())
    elif src.path is not None and src.origin != "--cell":
        print(f"layla: cell {cell.name!r}: {src.describe()}", file=sys.stderr)
    return cell
