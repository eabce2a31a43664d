"""Tests of the laminate file index/parser (layla_planner.laminate)."""

from __future__ import annotations

import os
import pickle
import re
from pathlib import Path

import msgspec
import numpy as np
import pytest

from layla_planner import laminate
from layla_planner.laminate import (
    Course,
    CourseEntry,
    LaminateError,
    LaminateIndex,
    dedupe_waypoints,
    index_laminate,
    read_course,
)

DATA = Path(laminate.__file__).parent / "data" / "laminates"
SHIPPED = sorted(DATA.glob("*.txt"))


def naive_parse(path: Path) -> dict[tuple[int, int], tuple[list[int], list[list[float]]]]:
    """Independent, obviously-correct reference parser: {(layer, course): (lines, rows)}."""
    out: dict[tuple[int, int], tuple[list[int], list[list[float]]]] = {}
    layer, key = 1, None
    for no, raw in enumerate(path.read_text().splitlines(), 1):
        s = raw.strip()
        if not s:
            continue
        m = re.fullmatch(r"(?i)(layer|course)\s*(\d+)", s)
        if m:
            if m.group(1).lower() == "layer":
                layer, key = int(m.group(2)), None
            else:
                key = (layer, int(m.group(2)))
                assert key not in out
                out[key] = ([], [])
            continue
        if key is None:
            key = (1, 1)
            out[key] = ([], [])
        out[key][0].append(no)
        out[key][1].append([float(t) for t in s.split()])
    return out


def write(tmp_path: Path, text: str, name: str = "lam.txt", newline: str = "\n") -> Path:
    p = tmp_path / name
    p.write_bytes(text.replace("\n", newline).encode())
    return p


def raises_at(path: Path, line: int | None, *fragments: str, read: tuple | None = None):
    """Assert indexing (or reading ``read``) fails with a message naming file, line, reason."""
    with pytest.raises(LaminateError) as ei:
        ix = index_laminate(path)
        if read is not None:
            ix.read(*read)
    msg = str(ei.value)
    assert str(path) in msg
    if line is not None:
        assert msg.startswith(f"{path}:{line}: "), msg
        assert ei.value.line == line
    for f in fragments:
        assert f in msg, msg
    return ei.value


# --------------------------------------------------------------------------------------------
# shipped files
# --------------------------------------------------------------------------------------------
EXPECTED = {  # file: (layers, total courses); numbers from the data README, checked below
    "ExampleAndreFlat.txt": ([1, 2, 3, 4], 126),
    "ExampleRik2.txt": ([1, 5], 156),
    "ExampleRik3.txt": ([1, 5], 211),
    "ExampleRik4.txt": ([1, 5], 160),
    "complexPath.txt": ([1], 75),
    "simplePath.txt": ([1], 1),
    "demo.txt": ([1, 3], 6),  # LayLa's demo: ExampleAndreFlat L1 C6–8 and L3 C5–7
    "demoCurved.txt": ([1, 2, 3, 4], 30),  # the demo's curved courses: [+45/−45/0/90] on a cylinder
    "circularPath.txt": ([1], 1),
    "3dSimplePath.txt": ([1], 1),
    "weirdPath.txt": ([1], 1),
}


def test_all_shipped_files_are_covered():
    assert sorted(p.name for p in SHIPPED) == sorted(EXPECTED)


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_structure_matches_reference_parse(path: Path):
    ix = index_laminate(path)
    ref = naive_parse(path)
    layers, total = EXPECTED[path.name]
    assert ix.layers() == layers
    assert len(ix.entries) == total == len(ref)
    assert [(e.layer, e.course) for e in ix.entries] == list(ref)
    for e in ix.entries:
        lines, rows = ref[(e.layer, e.course)]
        assert e.n_points == len(rows)
        assert e.first_line == lines[0]
        assert e.columns == 3
        assert e.n_points >= 2
    for layer in layers:
        assert ix.courses(layer) == [c for (lay, c) in ref if lay == layer]


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_courses_read_like_reference_parse(path: Path):
    ix = index_laminate(path)
    ref = naive_parse(path)
    for e in ix.entries:
        c = ix.read(e)
        lines, rows = ref[(e.layer, e.course)]
        assert c.points.shape == (len(rows), 3)
        assert c.points.dtype == np.float64
        np.testing.assert_array_equal(c.points, np.array(rows))
        np.testing.assert_array_equal(c.lines, lines)
        assert c.normals is None
        assert (c.layer, c.course, c.line, c.source) == (e.layer, e.course, lines[0], str(path))


def test_shipped_specific_facts():
    flat = index_laminate(DATA / "ExampleAndreFlat.txt")
    assert [len(flat.courses(l)) for l in flat.layers()] == [34, 34, 29, 29]
    rik2 = index_laminate(DATA / "ExampleRik2.txt")  # headed 'Layer1' / 'Layer5'
    assert rik2.layers() == [1, 5]
    assert rik2.courses(1) == list(range(1, 77))
    assert rik2.courses(5) == list(range(1, 81))
    complex_ = index_laminate(DATA / "complexPath.txt")
    assert {e.layer for e in complex_.entries} == {1}
    assert complex_.courses(1) == list(range(1, 76))
    simple = index_laminate(DATA / "simplePath.txt")  # no headers, no final newline
    (e,) = simple.entries
    assert (e.layer, e.course, e.header_line, e.first_line, e.n_points) == (1, 1, 0, 1, 88)
    c = read_course(DATA / "simplePath.txt", 1, 1)
    np.testing.assert_array_equal(c.points[0], [0.069704, 0.0, 0.0])
    np.testing.assert_array_equal(c.points[-1], [0.572384, 0.4, 0.0])
    length = np.linalg.norm(np.diff(c.points, axis=0), axis=1).sum()
    assert length == pytest.approx(0.652, abs=0.001)


def test_read_by_numbers_and_entry_agree():
    ix = index_laminate(DATA / "ExampleRik2.txt")
    a = ix.read(5, 12)
    b = ix.read(ix.entry(5, 12))
    np.testing.assert_array_equal(a.points, b.points)
    # course 12 of layer 5 is not course 12 of layer 1
    assert not np.array_equal(ix.read(1, 12).points[:2], a.points[:2])
    ref = naive_parse(DATA / "ExampleRik2.txt")[(5, 12)]
    np.testing.assert_array_equal(a.points, ref[1])
    with pytest.raises(TypeError):
        ix.read(5)
    with pytest.raises(TypeError):
        ix.read(ix.entry(5, 12), 3)


def test_byte_range_covers_exactly_the_waypoints():
    path = DATA / "ExampleAndreFlat.txt"
    raw = path.read_bytes()
    ix = index_laminate(path)
    for e in ix.entries:
        text = raw[e.start : e.end]
        assert len(text.split(b"\n")) - 1 >= e.n_points
        assert b"ourse" not in text and b"ayer" not in text
        assert raw[: e.start].count(b"\n") + 1 == e.first_line
    # entries are in file order and do not overlap
    assert all(a.end <= b.start for a, b in zip(ix.entries, ix.entries[1:]))


def test_summary_text():
    s = index_laminate(DATA / "ExampleRik2.txt").summary()
    assert "2 layers, 156 courses, 6462 waypoints" in s
    assert "layer 1: 76 courses (1–76), 2984 waypoints (2–86 per course)" in s
    assert "layer 5: 80 courses (1–80), 3478 waypoints" in s


def test_entry_is_a_serialisable_struct():
    e = index_laminate(DATA / "complexPath.txt").entry(1, 3)
    assert isinstance(e, CourseEntry)
    assert msgspec.json.decode(msgspec.json.encode(e), type=CourseEntry) == e
    assert e.n_points == 6 and e.header_line == 13 and e.first_line == 15


# --------------------------------------------------------------------------------------------
# missing layers / courses
# --------------------------------------------------------------------------------------------
def test_missing_layer_lists_layers():
    ix = index_laminate(DATA / "ExampleRik2.txt")
    with pytest.raises(LaminateError) as ei:
        ix.entry(3, 1)
    msg = str(ei.value)
    assert "ExampleRik2.txt" in msg and "layer 3 not found" in msg
    assert "layers: 1 (76 courses), 5 (80 courses)" in msg
    with pytest.raises(LaminateError, match="layer 3 not found"):
        ix.courses(3)
    with pytest.raises(LaminateError, match="layer 3 not found"):
        ix.select(layer=3)
    with pytest.raises(LaminateError, match="layer 3 not found"):
        read_course(DATA / "ExampleRik2.txt", 3, 1)


def test_missing_course_lists_compact_ranges(tmp_path):
    ix = index_laminate(DATA / "ExampleRik2.txt")
    with pytest.raises(LaminateError) as ei:
        ix.read(5, 90)
    assert "course 90 not found in layer 5" in str(ei.value)
    assert "layer 5 has courses 1–80" in str(ei.value)
    body = "".join(f"Course {c}\n0 0 0\n1 1 1\n" for c in [1, 2, 3, 5, 7, 8, 20])
    p = write(tmp_path, "Layer 2\n" + body)
    with pytest.raises(LaminateError) as ei:
        index_laminate(p).entry(2, 4)
    assert str(ei.value) == (f"{p}: course 4 not found in layer 2; layer 2 has courses 1–3, 5, 7–8, 20")


def test_select():
    ix = index_laminate(DATA / "ExampleRik2.txt")
    assert ix.select() == ix.entries
    assert [e.course for e in ix.select(layer=5)] == list(range(1, 81))
    assert [(e.layer, e.course) for e in ix.select(5, [12, 3])] == [(5, 12), (5, 3)]
    assert [(e.layer, e.course) for e in ix.select(courses=[78, 2])] == [(1, 2), (5, 78), (5, 2)]
    with pytest.raises(LaminateError, match="course 90 not found in layer 5"):
        ix.select(5, [1, 90])
    with pytest.raises(LaminateError, match="course 99 not found in any layer"):
        ix.select(courses=[99])


# --------------------------------------------------------------------------------------------
# accepted variants
# --------------------------------------------------------------------------------------------
VARIANT = """\
LAYER1

course7
0.1 0.2 0.3
\t0.2\t0.3 0.4   \t

0.3 0.4 0.5
Layer 5
Course   12
-1e-3 +2.5 3
4 5 6
"""


@pytest.mark.parametrize("newline", ["\n", "\r\n"], ids=["LF", "CRLF"])
def test_variants_and_line_endings(tmp_path, newline):
    p = write(tmp_path, VARIANT, newline=newline)
    ix = index_laminate(p)
    assert ix.layers() == [1, 5]
    assert [(e.layer, e.course, e.header_line, e.first_line, e.n_points) for e in ix.entries] == [
        (1, 7, 3, 4, 3),
        (5, 12, 9, 10, 2),
    ]
    c = ix.read(1, 7)
    np.testing.assert_array_equal(c.points, [[0.1, 0.2, 0.3], [0.2, 0.3, 0.4], [0.3, 0.4, 0.5]])
    np.testing.assert_array_equal(c.lines, [4, 5, 7])
    np.testing.assert_array_equal(ix.read(5, 12).points, [[-1e-3, 2.5, 3], [4, 5, 6]])


def test_crlf_shipped_copy_reads_identically(tmp_path):
    src = DATA / "ExampleRik3.txt"
    p = tmp_path / "rik3_crlf.txt"
    p.write_bytes(src.read_bytes().replace(b"\n", b"\r\n"))
    a, b = index_laminate(src), index_laminate(p)
    assert [(e.layer, e.course, e.first_line, e.n_points) for e in a.entries] == [
        (e.layer, e.course, e.first_line, e.n_points) for e in b.entries
    ]
    for key in [(1, 1), (5, 50), (5, 107)]:
        ca, cb = a.read(*key), b.read(*key)
        np.testing.assert_array_equal(ca.points, cb.points)
        np.testing.assert_array_equal(ca.lines, cb.lines)


def test_byte_order_mark_and_no_final_newline(tmp_path):
    p = tmp_path / "bom.txt"
    p.write_bytes(b"\xef\xbb\xbfLayer 2\r\nCourse 1\r\n0 0 0\r\n1 0 0")
    ix = index_laminate(p)
    assert [(e.layer, e.course, e.header_line) for e in ix.entries] == [(2, 1, 2)]
    np.testing.assert_array_equal(ix.read(2, 1).points, [[0, 0, 0], [1, 0, 0]])
    q = tmp_path / "bom_noheader.txt"
    q.write_bytes(b"\xef\xbb\xbf0 0 0\n1 0 0\n")
    np.testing.assert_array_equal(read_course(q, 1, 1).points, [[0, 0, 0], [1, 0, 0]])


def test_no_headers_is_one_course(tmp_path):
    p = write(tmp_path, "\n\n0 0 0\n\n1 1 1\n2 2 2\n\n")
    (e,) = index_laminate(p).entries
    assert (e.layer, e.course, e.header_line, e.first_line, e.n_points) == (1, 1, 0, 3, 3)
    np.testing.assert_array_equal(read_course(p, 1, 1).lines, [3, 5, 6])


def test_repeated_layer_header_merges_courses(tmp_path):
    p = write(
        tmp_path, "Layer 1\nCourse 1\n0 0 0\n1 1 1\nLayer 2\nCourse 1\n0 0 0\n1 1 1\nLayer 1\nCourse 2\n5 5 5\n6 6 6\n"
    )
    ix = index_laminate(p)
    assert ix.layers() == [1, 2]
    assert ix.courses(1) == [1, 2]
    np.testing.assert_array_equal(ix.read(1, 2).points, [[5, 5, 5], [6, 6, 6]])


def test_repeated_and_nan_like_waypoints_kept(tmp_path):
    p = write(tmp_path, "Course 1\n0 0 0\n0 0 0\n0 0 0.0000001\n1 0 0\n")
    c = read_course(p, 1, 1)
    assert len(c) == 4  # the parser does not deduplicate


def test_long_course(tmp_path):
    rng = np.random.default_rng(3)
    pts = rng.random((250, 3))
    text = "Course 3\n" + "\n".join(" ".join(f"{v:.9f}" for v in row) for row in pts) + "\n"
    c = read_course(write(tmp_path, text), 1, 3)
    np.testing.assert_allclose(c.points, pts, atol=1e-9, rtol=0)
    np.testing.assert_array_equal(c.lines, np.arange(2, 252))


@pytest.mark.parametrize("chunk", [16, 64, 1000, 4096])
def test_small_chunks_give_the_same_index_and_values(monkeypatch, chunk):
    path = DATA / "ExampleAndreFlat.txt"
    ref = index_laminate(path)
    ref_values = [ref.read(e).points for e in ref.entries[::7]]
    monkeypatch.setattr(laminate, "CHUNK_SIZE", chunk)
    ix = index_laminate(path)
    assert ix.entries == ref.entries
    for e, pts in zip(ix.entries[::7], ref_values):
        c = ix.read(e)  # also split into blocks while parsing
        np.testing.assert_array_equal(c.points, pts)
        np.testing.assert_array_equal(c.lines, ref.read(e).lines)


def test_small_chunks_errors_keep_line_numbers(monkeypatch, tmp_path):
    monkeypatch.setattr(laminate, "CHUNK_SIZE", 8)
    lines = ["Course 1"] + [f"{i} 0 0" for i in range(40)]
    lines[33] = "1 2 x3"
    p = write(tmp_path, "\n".join(lines) + "\n")
    raises_at(p, 34, "non-numeric value 'x3'", read=(1, 1))
    p2 = write(tmp_path, "\n".join(["Course 1", "0 0 0", "1 1 1"] * 2), name="dup.txt")
    raises_at(p2, 4, "duplicate course 1 in layer 1", "line 1")


# --------------------------------------------------------------------------------------------
# normals (6 columns)
# --------------------------------------------------------------------------------------------
def test_six_columns_give_unit_normals(tmp_path):
    p = write(tmp_path, "Layer 1\nCourse 1\n0 0 0 0 0 2\n0.1 0 0.01 0 0.6 0.8\n0.2 0 0 0 0 1\nCourse 2\n0 0 0\n1 0 0\n")
    ix = index_laminate(p)
    assert [e.columns for e in ix.entries] == [6, 3]
    assert ix.entries[0].has_normals and not ix.entries[1].has_normals
    c = ix.read(1, 1)
    np.testing.assert_array_equal(c.points, [[0, 0, 0], [0.1, 0, 0.01], [0.2, 0, 0]])
    np.testing.assert_allclose(c.normals, [[0, 0, 1], [0, 0.6, 0.8], [0, 0, 1]])
    assert ix.read(1, 2).normals is None
    assert "1 with normals" in ix.summary()


def test_zero_length_normal(tmp_path):
    p = write(tmp_path, "Course 1\n0 0 0 0 0 1\n1 0 0 0 0 0\n2 0 0 0 0 1\n")
    raises_at(p, 3, "zero-length normal", read=(1, 1))


def test_mixed_columns_in_a_course(tmp_path):
    p = write(tmp_path, "Course 1\n0 0 0 0 0 1\n1 0 0\n")
    raises_at(p, 3, "found 3 columns, expected 6", "line 2", read=(1, 1))
    q = write(tmp_path, "Course 1\n0 0 0\n1 0 0\n2 0 0 0 0 1\n", name="q.txt")
    raises_at(q, 4, "found 6 columns, expected 3", read=(1, 1))


# --------------------------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------------------------
def test_non_numeric_value(tmp_path):
    p = write(tmp_path, "Layer 1\n\nCourse 1\n\n0.1 0.2 0.3\n0.1 abc 0.3\n0.2 0.2 0.3\n")
    err = raises_at(p, 6, "non-numeric value 'abc'", "column 2", read=(1, 1))
    assert err.reason.startswith("non-numeric")


def test_non_numeric_error_points_at_the_right_course_line(tmp_path):
    p = write(tmp_path, "Course 1\n0 0 0\n1 1 1\nCourse 2\n0 0 0\n1,5 1 1\n")
    ix = index_laminate(p)  # numbers are not converted while indexing
    np.testing.assert_array_equal(ix.read(1, 1).points, [[0, 0, 0], [1, 1, 1]])
    raises_at(p, 6, "non-numeric value '1,5'", read=(1, 2))


def test_wrong_column_count(tmp_path):
    p = write(tmp_path, "Course 1\n0 0 0\n1 1\n2 2 2\n")
    raises_at(p, 3, "found 2 columns, expected 3", read=(1, 1))
    q = write(tmp_path, "Course 1\n0 0 0 0\n1 1 1 1\n", name="four.txt")
    raises_at(q, 2, "found 4 columns, expected 3 (x y z) or 6")


@pytest.mark.parametrize("token", ["nan", "inf", "-Infinity", "NaN", "1e999"])
def test_non_finite_values(tmp_path, token):
    p = write(tmp_path, f"Course 1\n0 0 0\n1 {token} 0\n2 2 2\n")
    raises_at(p, 3, f"non-finite value '{token}'", read=(1, 1))


def test_non_finite_first_token(tmp_path):
    p = write(tmp_path, "Course 1\n0 0 0\nnan 0 0\n")
    raises_at(p, 3, "non-finite value 'nan'", "column 1", read=(1, 1))


def test_waypoint_before_first_course_after_layer(tmp_path):
    p = write(tmp_path, "Layer 1\n\n0 0 0\nCourse 1\n0 0 0\n1 1 1\n")
    raises_at(p, 3, "before any Course header", "Layer 1")


def test_waypoint_between_layer_and_course(tmp_path):
    p = write(tmp_path, "Layer 1\nCourse 1\n0 0 0\n1 1 1\nLayer 2\n5 5 5\nCourse 1\n0 0 0\n1 1 1\n")
    raises_at(p, 6, "waypoint after 'Layer 2' (line 5) before any Course header")


def test_waypoint_before_any_header(tmp_path):
    p = write(tmp_path, "\n0 0 0\n1 1 1\nCourse 1\n0 0 0\n1 1 1\n")
    raises_at(p, 2, "waypoint before any Course header", "first header is on line 4")


def test_duplicate_course_in_layer(tmp_path):
    p = write(
        tmp_path,
        "Layer 1\nCourse 1\n0 0 0\n1 1 1\nCourse 2\n0 0 0\n1 1 1\n"
        "Layer 5\nCourse 2\n0 0 0\n1 1 1\nCourse 2\n0 0 0\n1 1 1\n",
    )
    raises_at(p, 12, "duplicate course 2 in layer 5", "line 9")


def test_duplicate_via_repeated_layer_header(tmp_path):
    p = write(tmp_path, "Layer 1\nCourse 1\n0 0 0\n1 1 1\nLayer 1\nCourse 1\n0 0 0\n1 1 1\n")
    raises_at(p, 6, "duplicate course 1 in layer 1", "line 2")


@pytest.mark.parametrize(
    "header,expect",
    [
        ("Course abc", "bad header 'Course abc': expected 'Course <number>'"),
        ("Layer", "bad header 'Layer': expected 'Layer <number>'"),
        ("course 1.5", "bad header 'course 1.5'"),
        ("Layer 1 Course 2", "bad header 'Layer 1 Course 2'"),
        ("Course -3", "bad header 'Course -3'"),
    ],
)
def test_bad_header(tmp_path, header, expect):
    p = write(tmp_path, f"Course 1\n0 0 0\n1 1 1\n\n{header}\n0 0 0\n1 1 1\n")
    raises_at(p, 5, expect)


def test_unrecognised_line(tmp_path):
    p = write(tmp_path, "Course 1\n0 0 0\nLyer 5\n1 1 1\n")
    raises_at(p, 3, "unrecognised line 'Lyer 5'")


@pytest.mark.parametrize(
    "text,line,expect",
    [
        ("# exported by tool\nCourse 1\n0 0 0\n1 1 1\n", 1, "unrecognised line '# exported by tool'"),
        ("Course 1\n0 0 0\n# 1 2\n1 1 1\n", 3, "non-numeric value '#' in column 1"),
        ("Course 1\n0 0 0\n1 1 1\nCourse 2\n#end of course\n", 5, "unrecognised line '#end of course'"),
        ("Course 1\n0,0,0\n1,1,1\n", 2, ("unrecognised line '0,0,0'", "not commas")),
        ("Course 1\n0 0 0\n1,1,1\n", 3, ("unrecognised line '1,1,1'", "not commas")),
        ("Course 1\n0;0;0\n1;1;1\n", 2, ("unrecognised line '0;0;0'", "not semicolons")),
        ("x y z\nCourse 1\n0 0 0\n1 1 1\n", 1, ("unrecognised line 'x y z'", "a column header?")),
        ("Course 1\nX[mm] Y[mm] Z[mm]\n0 0 0\n", 2, "a column header?"),
        ("Course 1\n0 0 0\n1 1 1 # ok\n", 3, "non-numeric value '#' in column 4"),
        ("Course 1\n0,3 0,1 0\n1 1 1\n", 2, ("non-numeric value '0,3' in column 1", "decimal comma")),
        ("Course 1\n0 0 0\n1 0,5 1\n", 3, ("non-numeric value '0,5' in column 2", "decimal comma")),
    ],
)
def test_line_that_is_neither_header_nor_waypoint(tmp_path, text, line, expect):
    """A comment, or comma-separated values, is named as what it is — not as a column count."""
    raises_at(write(tmp_path, text), line, *((expect,) if isinstance(expect, str) else expect), read=(1, 1))


def test_not_plain_text_is_named(tmp_path):
    text = "Layer 1\nCourse 1\n0 0 0\n1 1 1\n"
    for name, data in (("u16.txt", text.encode("utf-16")), ("u16be.txt", b"\xfe\xff" + text.encode("utf-16-be"))):
        (tmp_path / name).write_bytes(data)
        raises_at(tmp_path / name, 1, "not plain text (UTF-16 or binary?)")
    (tmp_path / "cr.txt").write_bytes(text.replace("\n", "\r").encode())
    raises_at(tmp_path / "cr.txt", 1, "lone CR")


def test_long_line_is_quoted_cut(tmp_path):
    p = write(tmp_path, "Course 1\n0 0 0\nLyer " + "9" * 500 + "\n1 1 1\n")
    e = raises_at(p, 3, "unrecognised line 'Lyer 999")
    assert len(str(e)) < len(str(p)) + 200 and "…" in str(e)


@pytest.mark.parametrize(
    "text,line,expect",
    [
        (
            "Layer 3\nCourse 4\n0 0 0\nCourse 5\n0 0 0\n1 1 1\n",
            2,
            "layer 3 course 4 has 1 waypoint; a course needs at least 2",
        ),
        ("Layer 3\nCourse 4\n0 0 0\n1 1 1\nCourse 5\n\nLayer 4\n", 5, "layer 3 course 5 has 0 waypoints"),
        ("\n0 0 0\n", 2, "the course has 1 waypoint; a course needs at least 2"),
    ],
)
def test_course_with_fewer_than_two_waypoints(tmp_path, text, line, expect):
    raises_at(write(tmp_path, text), line, expect)


def test_empty_file(tmp_path):
    raises_at(write(tmp_path, "\n  \n"), None, "no courses")
    raises_at(write(tmp_path, "", name="zero.txt"), None, "no courses")


def test_file_changed_after_indexing(tmp_path):
    p = write(tmp_path, "Course 1\n0 0 0\n1 1 1\n")
    ix = index_laminate(p)
    p.write_text("Course 1\n0 0 0\n1 1 1\n2 2 2\n")
    os.utime(p, ns=(1, 1))
    with pytest.raises(LaminateError, match="changed since it was indexed"):
        ix.read(1, 1)


def test_load_keeps_the_courses_it_checked(tmp_path):
    """load() parses in one read what read() parses one by one; the courses it kept are
    returned (and pickled to workers) without reading the file again."""
    p = write(tmp_path, "Layer 1\nCourse 1\n0 0 0\n1 1 1\nCourse 2\n0 1 0\n1 2 0.5\n2 3 1\n")
    ix = index_laminate(p)
    loaded = ix.load()
    fresh = [index_laminate(p).read(e) for e in ix.entries]
    for a, b in zip(loaded, fresh):
        assert (a.layer, a.course, a.line) == (b.layer, b.course, b.line)
        assert np.array_equal(a.points, b.points) and np.array_equal(a.lines, b.lines)
    p.write_text("Layer 1\nCourse 1\n0 0 0\n1 1 1\nCourse 2\n0 1 0\n1 2 0.5\n9 9 9\n")
    os.utime(p, ns=(1, 1))
    assert ix.read(1, 2) is loaded[1]  # the file as it was loaded
    copy = pickle.loads(pickle.dumps(ix))
    assert np.array_equal(copy.read(1, 2).points, loaded[1].points)
    assert not copy.read(1, 2).points.flags.writeable
    with pytest.raises(LaminateError, match="changed since it was indexed"):
        ix.without_kept().read(1, 2)
    assert len(pickle.dumps(ix.without_kept())) < len(pickle.dumps(ix))


def test_load_checks_every_value(tmp_path):
    p = write(tmp_path, "Course 1\n0 0 0\n1 x 1\n")
    raises = pytest.raises(LaminateError, match="non-numeric value 'x'")
    with raises:
        index_laminate(p).load()


def test_error_is_value_error_and_pickles(tmp_path):
    p = write(tmp_path, "Course 1\n0 0 0\n1 x 1\n")
    with pytest.raises(ValueError) as ei:
        read_course(p, 1, 1)
    e2 = pickle.loads(pickle.dumps(ei.value))
    assert isinstance(e2, LaminateError)
    assert str(e2) == str(ei.value) and e2.line == 3 and e2.source == str(p)


def test_course_arrays_are_read_only_and_struct_is_frozen():
    c = read_course(DATA / "complexPath.txt", 1, 3)
    assert isinstance(c, Course)
    with pytest.raises(ValueError):
        c.points[0, 0] = 1.0
    with pytest.raises(AttributeError):
        c.layer = 2  # type: ignore[misc]
    err = c.error(2, "turning radius too small")
    assert str(err) == f"{DATA / 'complexPath.txt'}:17: turning radius too small"


def test_index_object():
    ix = index_laminate(str(DATA / "complexPath.txt"))
    assert isinstance(ix, LaminateIndex)
    assert ix.path == DATA / "complexPath.txt"
    assert len(ix) == 75 and list(ix) == ix.entries


# --------------------------------------------------------------------------------------------
# dedupe_waypoints
# --------------------------------------------------------------------------------------------
def test_dedupe_removes_consecutive_near_duplicates():
    pts = np.array([[0, 0, 0], [0, 0, 0], [1e-7, 0, 0], [1, 0, 0], [2, 0, 0], [2, 0, 5e-7], [3, 0, 0]], dtype=float)
    nrm = np.tile([0.0, 0.0, 1.0], (7, 1))
    nrm[3] = [0, 1, 0]
    p, n, kept = dedupe_waypoints(pts, nrm, tol=1e-6)
    np.testing.assert_array_equal(kept, [0, 3, 4, 6])
    np.testing.assert_array_equal(p, pts[[0, 3, 4, 6]])
    np.testing.assert_array_equal(n[1], [0, 1, 0])
    assert n.shape == (4, 3)


def test_dedupe_noop_and_no_normals():
    pts = np.arange(12, dtype=float).reshape(4, 3)
    p, n, kept = dedupe_waypoints(pts)
    assert n is None
    np.testing.assert_array_equal(kept, np.arange(4))
    np.testing.assert_array_equal(p, pts)


def test_dedupe_keeps_the_course_end_and_compares_to_kept_point():
    # a slow creep of 0.4 µm steps: each step is below tol, compared with the *kept* point
    # every third is kept; the final point replaces the one just before it.
    x = np.arange(0, 11) * 0.4e-6
    pts = np.column_stack([x, np.zeros_like(x), np.zeros_like(x)])
    _, _, kept = dedupe_waypoints(pts, tol=1e-6)
    assert kept[0] == 0 and kept[-1] == 10
    assert np.all(np.linalg.norm(np.diff(pts[kept], axis=0), axis=1) >= 1e-6 - 1e-15)
    np.testing.assert_array_equal(kept, [0, 3, 6, 10])


def test_dedupe_shipped_near_duplicates():
    # ExampleAndreFlat layer 1 course 5 has two waypoints 2.2 µm apart (lines 68 and 69)
    c = read_course(DATA / "ExampleAndreFlat.txt", 1, 5)
    assert 68 in c.lines and 69 in c.lines
    _, _, kept = dedupe_waypoints(c.points, tol=1e-6)
    assert len(kept) == len(c)
    # line 70 is 6.4 µm from line 69 but 8.6 µm from line 68, the point kept before it
    _, _, kept = dedupe_waypoints(c.points, tol=5e-6)
    assert c.lines[kept].tolist() == [ln for ln in c.lines.tolist() if ln != 69]
    _, _, kept = dedupe_waypoints(c.points, tol=1e-5)
    assert c.lines[kept].tolist() == [ln for ln in c.lines.tolist() if ln not in (69, 70)]
