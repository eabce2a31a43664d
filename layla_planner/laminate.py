"""Laminate description files: index once, parse only the courses asked for.

File format
-----------
A laminate file is plain text. ``Layer N`` and ``Course M`` header lines open blocks; every other
non-blank line is one waypoint ``x y z`` (floats, metres, in the *laminate frame*: the frame of
the mold/part in which the fiber-distribution tool wrote the file; the cell configuration places
it in the robot cell). Optionally a waypoint has six columns ``x y z nx ny nz``, the last three
being the mold surface normal at the waypoint (laminate frame, any non-zero length; it is
normalised on reading). All waypoints of one course have the same number of columns (3 or 6);
different courses may differ.

Accepted variants (all occur in the shipped files or in files written on Windows):

* header numbers need not be consecutive (``Layer 1`` then ``Layer 5``) and the space is optional
  (``Layer1``, ``Course12``); keywords are case-insensitive; numbers are decimal integers;
* no ``Layer`` header at all: every course belongs to layer 1;
* no header at all: the whole file is one course, layer 1 course 1 (its ``header_line`` is 0);
* blank lines anywhere, CRLF line endings, tabs, trailing whitespace, a UTF-8 byte-order mark;
* repeated and near-duplicate waypoints are kept as given (see :func:`dedupe_waypoints`).

Not accepted, and named as what they are (not as a column count): UTF-16 or binary files,
lone-CR (old Mac) line ends, comment lines (``# …``), trailing comments and comma-separated
values. Line text quoted in a message is cut to :data:`SHOWN_MAX` characters.

A ``Layer`` header repeated with the same number is *not* an error: the courses that follow it
are added to that layer. It is an error only through its consequence, a course number occurring
twice in the same layer (reported as a duplicate course, naming both lines).

Two stages
----------
:func:`index_laminate` reads the file once, in binary chunks, and records for every course its
header line, first waypoint line, waypoint count, column count and byte range ``[start, end)``.
It converts no numbers (memory stays at a few chunk sizes whatever the file size) but checks
what is cheap: header syntax, unrecognised lines, waypoints before any ``Course`` header,
duplicate course numbers within a layer, courses with fewer than 2 waypoints and the column
count of each course's first waypoint. :meth:`LaminateIndex.read` then parses one course's byte
range with numpy and checks every value (numeric, finite, column count, non-zero normal).

Every problem raises :class:`LaminateError` (a :class:`ValueError`) whose message is the
user-facing text ``<file>:<line>: <what is wrong>``.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator, Sequence
from pathlib import Path

import msgspec
import numpy as np

__all__ = [
    "Course",
    "CourseEntry",
    "LaminateError",
    "LaminateIndex",
    "dedupe_waypoints",
    "format_laminate",
    "write_laminate",
    "index_laminate",
    "read_course",
]

#: Bytes read per step of the index pass (and per block of a course parse).
CHUNK_SIZE = 8 << 20
#: :meth:`LaminateIndex.load` keeps the courses it parsed while they hold at most this many
#: waypoints in all (~40 MB of arrays).
KEEP_POINTS = 2_000_000

#: Normals shorter than this (in the file's units) are rejected as zero-length.
MIN_NORMAL_LENGTH = 1e-9

_BOM = b"\xef\xbb\xbf"
# ASCII whitespace exactly as bytes.split() understands it.
_WS = b" \t\n\r\x0b\x0c"
_NONWS = np.ones(256, dtype=bool)
_NONWS[list(_WS)] = False
# Letters that cannot occur in a plain decimal number (e/E can) are mapped to 0x01 so that a
# translate + find locates candidate header lines at memchr speed.
_MARK = bytearray(range(256))
for _c in b"ABCDFGHIJKLMNOPQRSTUVWXYZabcdfghijklmnopqrstuvwxyz":
    _MARK[_c] = 1
_MARK_TABLE = bytes(_MARK)
del _MARK, _c

#: Longest line text quoted in a message (characters); longer lines are cut with "…".
SHOWN_MAX = 60

_HEADER_RE = re.compile(rb"(layer|course)[ \t\x0b\x0c]*(\d+)", re.IGNORECASE)
_KEYWORD_RE = re.compile(rb"(layer|course)", re.IGNORECASE)
_FLOAT_WORDS = frozenset({b"nan", b"inf", b"infinity"})


def _shown(text: bytes) -> str:
    """A file's text as quoted in a message: decoded, cut to :data:`SHOWN_MAX` characters."""
    t = text.decode("utf-8", "replace")
    return t if len(t) <= SHOWN_MAX else t[: SHOWN_MAX - 1] + "…"


def _is_number(token: bytes) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _comma_hint(token: bytes | str) -> str:
    """' (a decimal comma? …)' when ``token`` is a number written with a decimal comma, else ''."""
    t = token.decode("latin-1") if isinstance(token, bytes) else token
    if t.count(",") == 1 and _is_number(t.replace(",", ".").encode()):
        return " (a decimal comma? values are read with a decimal point: 0.3, not 0,3)"
    return ""


#: A word of a column header line as design tools write them: ``x``, ``Y``, ``nz``, ``x[mm]``, ``X(m)``.
_HEADER_WORD = re.compile(rb"[A-Za-z_]{1,3}\d?(\[\w+\]|\(\w+\))?")


def _not_a_waypoint(text: bytes) -> str | None:
    """Why a line that is no header is not a waypoint either (its first word is no number,
    e.g. a ``#`` comment; a later word is none, e.g. a trailing comment), or None."""
    words = text.split()
    bad = [k for k, w in enumerate(words) if not _is_number(w)]
    if bad and bad[0] > 0:
        return f"non-numeric value '{_shown(words[bad[0]])}' in column {bad[0] + 1}{_comma_hint(words[bad[0]])}"
    if words and not _is_number(words[0]):
        hint = ""
        for sep, name in ((b",", "commas"), (b";", "semicolons")):
            if sep in words[0]:
                hint = f" (values separated by spaces or tabs, not {name})"
                break
        else:
            if 2 <= len(words) <= 9 and all(_HEADER_WORD.fullmatch(w) for w in words):
                hint = " (a column header? the file has none: remove the line)"
        return f"unrecognised line '{_shown(text.strip())}': expected 'Layer N', 'Course N' or a waypoint 'x y z'{hint}"
    return None


def _encoding_problem(head: bytes) -> str | None:
    """What makes a file's first bytes unreadable as LayLa text (UTF-16, lone-CR line ends)."""
    if head.startswith((b"\xff\xfe", b"\xfe\xff")) or b"\x00" in head:
        return "the file is not plain text (UTF-16 or binary?): save it as UTF-8 or ASCII text"
    if b"\r" in head.strip() and b"\n" not in head:
        return "the lines end with a lone CR (old Mac line ends): save the file with LF or CRLF line ends"
    return None


class LaminateError(ValueError):
    """A laminate file that cannot be used, or a layer/course it does not contain.

    ``str(error)`` is the user-facing message, ``<source>:<line>: <reason>`` (no line part when
    the problem has no single line). The parts are kept as attributes for programs.
    """

    def __init__(self, source: str, line: int | None, reason: str) -> None:
        self.source = source
        self.line = line
        self.reason = reason
        where = f"{source}:{line}: " if line is not None else f"{source}: "
        super().__init__(where + reason)

    def __reduce__(self):  # keep pickling (multiprocessing) working with the custom __init__
        return (type(self), (self.source, self.line, self.reason))


class CourseEntry(msgspec.Struct, frozen=True):
    """Where one course lies in its file (produced by the index pass, no coordinates).

    Attributes:
        layer, course: the numbers of the ``Layer``/``Course`` headers (1 when absent).
        header_line: 1-based line of the ``Course`` header, 0 for a file without headers.
        first_line: 1-based line of the first waypoint.
        n_points: number of waypoint lines.
        start, end: byte range ``[start, end)`` in the file, from the start of the first
            waypoint line to just past the last waypoint line (blank lines inside included).
        columns: 3 (``x y z``) or 6 (``x y z nx ny nz``), from the first waypoint.
    """

    layer: int
    course: int
    header_line: int
    first_line: int
    n_points: int
    start: int
    end: int
    columns: int

    @property
    def has_normals(self) -> bool:
        return self.columns == 6


class Course(msgspec.Struct, frozen=True, eq=False):
    """The waypoints of one course, as given in the file (no deduplication, no resampling).

    Attributes:
        source: the laminate file name (``str`` of the path it was read from).
        layer, course: header numbers.
        line: 1-based line number of the first waypoint.
        points: (N, 3) float64, metres, laminate frame. Read-only.
        normals: (N, 3) float64 unit mold-surface normals in the laminate frame, or ``None`` for
            a 3-column course. Read-only.
        lines: (N,) int64, 1-based file line of each waypoint (for error messages downstream).
    """

    source: str
    layer: int
    course: int
    line: int
    points: np.ndarray
    normals: np.ndarray | None
    lines: np.ndarray

    def __len__(self) -> int:
        return len(self.points)

    @property
    def key(self) -> str:
        return f"L{self.layer}_C{self.course}"

    def error(self, index: int, reason: str) -> LaminateError:
        """A :class:`LaminateError` located at waypoint ``index`` (for downstream stages)."""
        return LaminateError(self.source, int(self.lines[index]), reason)


# --------------------------------------------------------------------------------------------
# index pass
# --------------------------------------------------------------------------------------------
class _Open:
    """A course being indexed (mutable builder)."""

    __slots__ = ("layer", "course", "header_line", "first_line", "n", "start", "end", "columns")

    def __init__(self, layer: int, course: int, header_line: int) -> None:
        self.layer = layer
        self.course = course
        self.header_line = header_line
        self.first_line = 0
        self.n = 0
        self.start = 0
        self.end = 0
        self.columns = 0


class _Indexer:
    def __init__(self, source: str) -> None:
        self.source = source
        self.entries: list[CourseEntry] = []
        self.seen: dict[tuple[int, int], int] = {}  # (layer, course) -> header line
        self.layer = 1
        self.layer_line = 0  # line of the latest Layer header, 0 = none yet
        self.any_header = False
        # Until a header appears, waypoints go to an implicit course (headerless file).
        self.open: _Open | None = _Open(1, 1, 0)

    def error(self, line: int | None, reason: str) -> LaminateError:
        return LaminateError(self.source, line, reason)

    # -- events ---------------------------------------------------------------------------
    def waypoints(
        self,
        chunk: bytes,
        base_offset: int,
        base_line: int,
        starts: np.ndarray,
        ends: np.ndarray,
        nb: np.ndarray,
        i0: int,
        i1: int,
    ) -> None:
        """Waypoint lines ``nb[i0:i1]`` (chunk line indices) follow the current header."""
        first = int(nb[i0])
        cur = self.open
        if cur is None:  # after a Layer header, before its first Course header
            raise self.error(
                base_line + first,
                f"waypoint after 'Layer {self.layer}' (line {self.layer_line}) before any Course header",
            )
        if cur.n == 0:
            s, e = int(starts[first]), int(ends[first])
            ncol = len(chunk[s:e].split())
            if ncol not in (3, 6):
                why = _not_a_waypoint(chunk[s:e])
                if why:
                    raise self.error(base_line + first, why)
                raise self.error(base_line + first, f"found {ncol} columns, expected 3 (x y z) or 6 (x y z nx ny nz)")
            cur.first_line = base_line + first
            cur.start = base_offset + s
            cur.columns = ncol
        cur.n += i1 - i0
        cur.end = base_offset + int(ends[int(nb[i1 - 1])])

    def header(self, line: int, kind: bytes, number: int) -> None:
        if not self.any_header:
            self.any_header = True
            implicit = self.open
            if implicit is not None and implicit.n:
                raise self.error(
                    implicit.first_line, f"waypoint before any Course header (the first header is on line {line})"
                )
            self.open = None
        self.close()
        if kind == b"layer":
            self.layer = number
            self.layer_line = line
            return
        key = (self.layer, number)
        if key in self.seen:
            raise self.error(
                line, f"duplicate course {number} in layer {self.layer} (already defined on line {self.seen[key]})"
            )
        self.seen[key] = line
        self.open = _Open(self.layer, number, line)

    def close(self) -> None:
        cur, self.open = self.open, None
        if cur is None or (cur.header_line == 0 and cur.n == 0):  # no implicit course
            return
        if cur.n < 2:
            what = f"layer {cur.layer} course {cur.course}" if cur.header_line else "the course"
            line = cur.header_line or cur.first_line or None
            raise self.error(line, f"{what} has {cur.n} waypoint{'s' if cur.n != 1 else ''}; a course needs at least 2")
        self.entries.append(
            CourseEntry(cur.layer, cur.course, cur.header_line, cur.first_line, cur.n, cur.start, cur.end, cur.columns)
        )

    # -- one chunk (whole lines) ------------------------------------------------------------
    def chunk(self, chunk: bytes, base_offset: int, base_line: int) -> None:
        """Scan ``chunk`` (whole lines) that starts at byte ``base_offset`` on line ``base_line``."""
        a = np.frombuffer(chunk, dtype=np.uint8)
        nlpos = np.flatnonzero(a == 10)
        starts = np.empty(len(nlpos) + 1, dtype=np.int64)
        starts[0] = 0
        starts[1:] = nlpos + 1
        ends = np.empty_like(starts)
        ends[:-1] = nlpos + 1
        ends[-1] = len(chunk)
        if starts[-1] == len(chunk):  # chunk ends with a newline: no partial last line
            starts, ends = starts[:-1], ends[:-1]
        nonblank = np.logical_or.reduceat(_NONWS[a], starts)
        nb = np.flatnonzero(nonblank)  # indices of non-blank lines

        # Header candidates: lines holding a letter that cannot be part of a number.
        headers: list[tuple[int, bytes, int]] = []  # (chunk line index, kind, number)
        marked = chunk.translate(_MARK_TABLE)
        p = marked.find(b"\x01")
        while p != -1:
            li = int(np.searchsorted(starts, p, side="right")) - 1
            s, e = int(starts[li]), int(ends[li])
            hit = self.classify(chunk[s:e].strip(), base_line + li)
            if hit is not None:
                headers.append((li, *hit))
            p = marked.find(b"\x01", e)

        # Waypoint runs between headers.
        bounds = [-1] + [h[0] for h in headers] + [len(starts)]
        lo = np.searchsorted(nb, np.asarray(bounds[:-1]) + 1)
        hi = np.searchsorted(nb, np.asarray(bounds[1:]))
        for k in range(len(bounds) - 1):
            i0, i1 = int(lo[k]), int(hi[k])
            if i1 > i0:
                self.waypoints(chunk, base_offset, base_line, starts, ends, nb, i0, i1)
            if k < len(headers):
                li, kind, number = headers[k]
                self.header(base_line + li, kind, number)

    def classify(self, text: bytes, line: int) -> tuple[bytes, int] | None:
        """``(kind, number)`` for a header line, ``None`` for a waypoint-like line."""
        m = _HEADER_RE.fullmatch(text)
        if m:
            return m.group(1).lower(), int(m.group(2))
        shown = _shown(text)
        if _KEYWORD_RE.match(text):
            kw = text[: len(_KEYWORD_RE.match(text).group(1))].decode().capitalize()
            raise self.error(line, f"bad header '{shown}': expected '{kw} <number>'")
        first = text.split()[0].lower().lstrip(b"+-")
        if first[:1].isalpha() and first not in _FLOAT_WORDS:
            raise self.error(line, _not_a_waypoint(text) or f"unrecognised line '{shown}'")
        if not first[:1].isalnum() and first[:1] != b".":  # e.g. a '#' comment
            raise self.error(line, _not_a_waypoint(text) or f"unrecognised line '{shown}'")
        return None  # a waypoint (perhaps with a bad value: checked when the course is read)

    def finish(self) -> list[CourseEntry]:
        self.close()
        if not self.entries:
            raise self.error(None, "no courses in the file (no waypoints)")
        return self.entries


def _chunks(f, size: int) -> Iterator[bytes]:
    """Successive pieces of the binary file ``f``, each ending at a line end (or at EOF)."""
    carry = b""
    while True:
        data = f.read(size)
        if not data:
            if carry:
                yield carry
            return
        buf = carry + data if carry else data
        cut = buf.rfind(b"\n")
        if cut == -1:  # a line longer than the chunk: keep reading
            carry = buf
            continue
        yield buf[: cut + 1]
        carry = buf[cut + 1 :]


def index_laminate(path: str | os.PathLike[str]) -> "LaminateIndex":
    """Index a laminate file in one pass (see the module docstring for format and checks).

    Memory use is bounded by a few :data:`CHUNK_SIZE` buffers plus one small entry per course.
    Raises :class:`LaminateError` for structural problems, :class:`OSError` if unreadable.
    """
    path = Path(path)
    source = str(path)
    ix = _Indexer(source)
    with open(path, "rb") as f:
        st = os.fstat(f.fileno())
        offset = 0
        head = f.read(1 << 16)
        why = _encoding_problem(head)
        if why:
            raise ix.error(1, why)
        f.seek(0)
        if head.startswith(_BOM):
            offset = 3
            f.seek(3)
        line = 1
        for chunk in _chunks(f, CHUNK_SIZE):
            ix.chunk(chunk, offset, line)
            offset += len(chunk)
            line += chunk.count(b"\n")
    return LaminateIndex(path, ix.finish(), _stamp=(st.st_size, st.st_mtime_ns))


# --------------------------------------------------------------------------------------------
# course parse
# --------------------------------------------------------------------------------------------
def _parse_block(block: bytes, line0: int, columns: int, source: str, first_line: int) -> tuple[np.ndarray, np.ndarray]:
    """Values (n, columns) and 1-based line numbers of the waypoint lines in ``block``."""
    a = np.frombuffer(block, dtype=np.uint8)
    nonws = _NONWS[a]
    tokstart = nonws.copy()
    tokstart[1:] &= ~nonws[:-1]
    tok_pos = np.flatnonzero(tokstart)
    tok_line = np.searchsorted(np.flatnonzero(a == 10), tok_pos)  # line index within block
    counts = np.bincount(tok_line, minlength=1)
    wl = np.flatnonzero(counts)
    bad = np.flatnonzero(counts[wl] != columns)
    if bad.size:
        li = int(wl[bad[0]])
        nl = np.flatnonzero(a == 10)
        text = block[(int(nl[li - 1]) + 1 if li else 0) : (int(nl[li]) if li < len(nl) else len(block))]
        why = _not_a_waypoint(text)
        if why:
            raise LaminateError(source, line0 + li, why)
        what = "x y z" if columns == 3 else "x y z nx ny nz"
        raise LaminateError(
            source,
            line0 + li,
            f"found {counts[li]} columns, expected {columns} ({what}) like the "
            f"course's first waypoint on line {first_line}",
        )
    tokens = block.split()
    try:
        vals = np.array(tokens, dtype=np.float64)
    except ValueError:
        for i, tok in enumerate(tokens):
            try:
                float(tok)
            except ValueError:
                shown = _shown(tok)
                raise LaminateError(
                    source,
                    line0 + int(tok_line[i]),
                    f"non-numeric value '{shown}' in column {i % columns + 1}{_comma_hint(tok)}",
                ) from None
        raise  # numpy rejected something float() accepts: should not happen
    vals = vals.reshape(-1, columns)
    ok = np.isfinite(vals)
    if not ok.all():
        r, c = (int(v[0]) for v in np.nonzero(~ok))
        shown = _shown(tokens[r * columns + c])
        raise LaminateError(source, line0 + int(wl[r]), f"non-finite value '{shown}' in column {c + 1}")
    return vals, line0 + wl.astype(np.int64)


def _check_stamp(f, source: str, stamp: tuple[int, int] | None) -> None:
    if stamp is not None:
        st = os.fstat(f.fileno())
        if (st.st_size, st.st_mtime_ns) != stamp:
            raise LaminateError(source, None, "file changed since it was indexed; index it again")


def _read_entry(path: Path, source: str, entry: CourseEntry, stamp: tuple[int, int] | None) -> Course:
    with open(path, "rb") as f:
        _check_stamp(f, source, stamp)
        f.seek(entry.start)
        data = f.read(entry.end - entry.start)
    return _parse_entry(data, source, entry)


def _parse_entry(data: bytes, source: str, entry: CourseEntry) -> Course:
    """The course of ``entry`` from its byte range ``data``, every value checked."""
    vals_parts, line_parts = [], []
    pos, line = 0, entry.first_line
    while pos < len(data):
        cut = data.rfind(b"\n", pos, pos + CHUNK_SIZE) if len(data) - pos > CHUNK_SIZE else -1
        stop = cut + 1 if cut != -1 else len(data)
        block = data[pos:stop]
        v, ln = _parse_block(block, line, entry.columns, source, entry.first_line)
        vals_parts.append(v)
        line_parts.append(ln)
        line += block.count(b"\n")
        pos = stop
    vals = np.concatenate(vals_parts) if len(vals_parts) != 1 else vals_parts[0]
    lines = np.concatenate(line_parts) if len(line_parts) != 1 else line_parts[0]
    if len(vals) != entry.n_points:
        raise LaminateError(
            source,
            entry.first_line,
            f"layer {entry.layer} course {entry.course}: found {len(vals)} "
            f"waypoints, the index counted {entry.n_points} (file changed?)",
        )
    points = np.ascontiguousarray(vals[:, :3])
    normals = None
    if entry.columns == 6:
        normals = np.ascontiguousarray(vals[:, 3:])
        length = np.linalg.norm(normals, axis=1)
        zero = np.flatnonzero(~(length >= MIN_NORMAL_LENGTH))
        if zero.size:
            raise LaminateError(source, int(lines[zero[0]]), "zero-length normal")
        normals /= length[:, None]
        normals.flags.writeable = False
    points.flags.writeable = False
    lines.flags.writeable = False
    return Course(
        source=source,
        layer=entry.layer,
        course=entry.course,
        line=entry.first_line,
        points=points,
        normals=normals,
        lines=lines,
    )


# --------------------------------------------------------------------------------------------
# index object
# --------------------------------------------------------------------------------------------
def _ranges(numbers: Sequence[int]) -> str:
    """Compact text of integers: ``[1, 2, 3, 5, 7, 8]`` → ``'1–3, 5, 7–8'``."""
    nums = sorted(set(numbers))
    out: list[str] = []
    i = 0
    while i < len(nums):
        j = i
        while j + 1 < len(nums) and nums[j + 1] == nums[j] + 1:
            j += 1
        out.append(str(nums[i]) if i == j else f"{nums[i]}–{nums[j]}")
        i = j + 1
    return ", ".join(out)


class LaminateIndex:
    """The courses of one laminate file, located but not parsed (see :func:`index_laminate`).

    Layers are listed in order of first appearance, courses in file order.
    """

    def __init__(self, path: Path, entries: list[CourseEntry], _stamp: tuple[int, int] | None = None) -> None:
        self.path = Path(path)
        self.entries: list[CourseEntry] = entries
        self._stamp = _stamp
        self._kept: dict[tuple[int, int], Course] = {}  # courses parsed by load(), by (layer, course)
        self._by_key = {(e.layer, e.course): e for e in entries}
        self._layers: dict[int, list[int]] = {}
        for e in entries:
            self._layers.setdefault(e.layer, []).append(e.course)

    @property
    def source(self) -> str:
        return str(self.path)

    def __len__(self) -> int:
        return len(self.entries)

    def __iter__(self) -> Iterator[CourseEntry]:
        return iter(self.entries)

    def __repr__(self) -> str:
        return f"LaminateIndex({self.source!r}, {len(self._layers)} layers, {len(self.entries)} courses)"

    def _layers_text(self) -> str:
        return ", ".join(
            f"{layer} ({len(cs)} course{'s' if len(cs) != 1 else ''})" for layer, cs in self._layers.items()
        )

    def _check_layer(self, layer: int) -> list[int]:
        try:
            return self._layers[layer]
        except KeyError:
            raise LaminateError(self.source, None, f"layer {layer} not found; layers: {self._layers_text()}") from None

    def layers(self) -> list[int]:
        """Layer numbers, in order of first appearance in the file."""
        return list(self._layers)

    def courses(self, layer: int) -> list[int]:
        """Course numbers of ``layer`` in file order (:class:`LaminateError` if no such layer)."""
        return list(self._check_layer(layer))

    def entry(self, layer: int, course: int) -> CourseEntry:
        """The entry of ``layer``/``course``; :class:`LaminateError` listing the contents if absent."""
        e = self._by_key.get((layer, course))
        if e is None:
            cs = self._check_layer(layer)
            raise LaminateError(
                self.source,
                None,
                f"course {course} not found in layer {layer}; layer {layer} has courses {_ranges(cs)}",
            )
        return e

    def select(
        self, layer: int | Sequence[int] | None = None, courses: Sequence[int] | None = None
    ) -> list[CourseEntry]:
        """Entries by layer and course numbers (``None`` = all).

        With ``courses`` given the entries come in the order asked (laying order is the
        caller's choice); otherwise in file order. With a ``layer`` every requested course must
        exist in it. With ``layer=None`` the course numbers are looked up in every layer (file
        order of layers) and a number present in no layer is an error. Several layers: the
        selection of each, in the order given.
        """
        if layer is not None and not isinstance(layer, int):
            return [e for lay in layer for e in self.select(int(lay), courses)]
        if layer is not None:
            self._check_layer(layer)
            if courses is None:
                return [e for e in self.entries if e.layer == layer]
            return [self.entry(layer, c) for c in courses]
        if courses is None:
            return list(self.entries)
        missing = [c for c in courses if not any((lay, c) in self._by_key for lay in self._layers)]
        if missing:
            raise LaminateError(
                self.source,
                None,
                f"course {_ranges(missing)} not found in any layer; "
                + "; ".join(f"layer {lay}: courses {_ranges(cs)}" for lay, cs in self._layers.items()),
            )
        return [self._by_key[(lay, c)] for lay in self._layers for c in courses if (lay, c) in self._by_key]

    def load(self, entries: Sequence[CourseEntry] | None = None) -> list[Course]:
        """Parse these courses (every one when None) in one read of the file, validating every
        value as :meth:`read` does, and keep them while they hold at most :data:`KEEP_POINTS`
        waypoints in all: :meth:`read` then returns them without reading the file again (the
        file as it was when loaded), and so does a copy of this index pickled to another process
        (the worker processes of ``layla plan``; :meth:`without_kept` is one without them)."""
        entries = self.entries if entries is None else list(entries)
        keep = sum(e.n_points for e in entries) + sum(len(c) for c in self._kept.values()) <= KEEP_POINTS
        out = []
        with open(self.path, "rb") as f:
            _check_stamp(f, self.source, self._stamp)
            for e in entries:
                c = self._kept.get((e.layer, e.course))
                if c is None:
                    f.seek(e.start)
                    c = _parse_entry(f.read(e.end - e.start), self.source, e)
                    if keep:
                        self._kept[(e.layer, e.course)] = c
                out.append(c)
        return out

    def without_kept(self) -> "LaminateIndex":
        """This index without the courses :meth:`load` kept (a small pickle)."""
        if not self._kept:
            return self
        copy = LaminateIndex.__new__(LaminateIndex)
        copy.__dict__.update(self.__dict__)
        copy._kept = {}
        return copy

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.__dict__.setdefault("_kept", {})
        for c in self._kept.values():  # pickling does not keep the arrays read-only
            for a in (c.points, c.normals, c.lines):
                if a is not None:
                    a.flags.writeable = False

    def read(self, entry_or_layer: CourseEntry | int, course: int | None = None) -> Course:
        """Parse one course: ``read(entry)`` or ``read(layer, course)``.

        Reads only that course's byte range and validates every value (a course kept by
        :meth:`load`: returned as parsed then).
        """
        if isinstance(entry_or_layer, CourseEntry):
            if course is not None:
                raise TypeError("read(entry) takes no course number")
            entry = entry_or_layer
        else:
            if course is None:
                raise TypeError("read(layer, course) needs a course number")
            entry = self.entry(int(entry_or_layer), int(course))
        kept = self._kept.get((entry.layer, entry.course))
        if kept is not None:
            return kept
        return _read_entry(self.path, self.source, entry, self._stamp)

    def summary(self) -> str:
        """Human-readable description: layers, courses, waypoints."""
        n_pts = sum(e.n_points for e in self.entries)
        nl = len(self._layers)
        lines = [
            f"{self.source}: {nl} layer{'s' if nl != 1 else ''}, "
            f"{len(self.entries)} course{'s' if len(self.entries) != 1 else ''}, "
            f"{n_pts} waypoints"
        ]
        for layer, cs in self._layers.items():
            es = [self._by_key[(layer, c)] for c in cs]
            counts = [e.n_points for e in es]
            normals = sum(e.columns == 6 for e in es)
            extra = f", {normals} with normals" if normals else ""
            lines.append(
                f"  layer {layer}: {len(cs)} course{'s' if len(cs) != 1 else ''} "
                f"({_ranges(cs)}), {sum(counts)} waypoints "
                f"({min(counts)}–{max(counts)} per course){extra}"
            )
        return "\n".join(lines)


def read_course(path: str | os.PathLike[str], layer: int, course: int) -> Course:
    """Index ``path`` and read one course (convenience for one-off use)."""
    return index_laminate(path).read(layer, course)


# --------------------------------------------------------------------------------------------
# helpers for the fitting stage
# --------------------------------------------------------------------------------------------
def dedupe_waypoints(
    points: np.ndarray, normals: np.ndarray | None = None, tol: float = 1e-6
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Drop waypoints closer than ``tol`` (metres) to the previous *kept* waypoint.

    The first and the last waypoint are always kept (they are the course's ends): when the last
    one is within ``tol`` of the previously kept one, that one is dropped instead. If every
    waypoint is within ``tol`` of the first, only the first is kept (the caller decides whether
    that is an error).

    Args:
        points: (N, 3) waypoints, metres, any frame.
        normals: (N, 3) per-waypoint normals or ``None``; filtered alongside.
        tol: minimum distance between consecutive kept waypoints, metres.

    Returns:
        ``(points[kept], normals[kept] or None, kept)`` where ``kept`` is an increasing
        integer index array into the input.
    """
    pts = np.asarray(points, dtype=np.float64)
    n = len(pts)
    if n < 2:
        kept = np.arange(n)
    else:
        step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        if not (step < tol).any():  # fast path: nothing to remove
            kept = np.arange(n)
        else:
            keep = [0]
            last = pts[0]
            for i in range(1, n):
                if np.linalg.norm(pts[i] - last) >= tol:
                    keep.append(i)
                    last = pts[i]
            if keep[-1] != n - 1 and len(keep) > 1:
                keep[-1] = n - 1  # keep the course end rather than the point before it
                while len(keep) > 2 and np.linalg.norm(pts[keep[-2]] - pts[-1]) < tol:
                    del keep[-2]
            kept = np.asarray(keep, dtype=np.intp)
    kept_normals = None if normals is None else np.asarray(normals)[kept]
    return pts[kept], kept_normals, kept


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------
def format_laminate(courses: Sequence[Course], headers: bool = True) -> str:
    """The LayLa text of ``courses`` (in the order given): ``Layer N`` / ``Course M`` headers and
    one ``x y z`` (or ``x y z nx ny nz``) line per waypoint, every float at full precision
    (``repr``: it reads back bit for bit). ``headers=False`` writes one headerless course."""
    if not headers and len(courses) != 1:
        raise ValueError("a file without headers holds exactly one course")
    out: list[str] = []
    layer = None
    for c in courses:
        if headers:
            if c.layer != layer:
                if out:
                    out.append("")
                out.append(f"Layer {c.layer}")
                layer = c.layer
            out += ["", f"Course {c.course}", ""]
        vals = np.asarray(c.points, float) if c.normals is None else np.hstack((c.points, c.normals))
        out += [" ".join(map(repr, row)) for row in vals.tolist()]
    return "\n".join(out) + "\n"


def write_laminate(path: str | os.PathLike[str], courses: Sequence[Course], headers: bool = True) -> None:
    """Write :func:`format_laminate` text to ``path`` (atomically: a temporary file renamed)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(format_laminate(courses, headers))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
