"""Defects a layer shows and no course alone does: mis-paired straight courses, copies, overlaps."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from layla_planner.defects import DefectKind, find_defects, overlap_warnings, repair_course, screen_course
from layla_planner.laminate import index_laminate
from layla_planner.layer_checks import OVERLAP_TOL, layer_evidence
from layla_planner.pathsearch import PlanningError

import synthetic

LAMINATES = Path(str(resources.files("layla_planner") / "data" / "laminates"))
PAIRING = {DefectKind.COLUMNS_SORTED, DefectKind.REVERSED_PAIRING}


def _ply(theta_deg: float, w: float, h: float, spacing: float, n: int = 60) -> list[np.ndarray]:
    """Straight, evenly sampled courses at θ across a w × h ply (origin 0.3, 0.1), every
    ``spacing`` across, clipped to the ply: the courses a design tool exports for one layer."""
    a = np.radians(theta_deg)
    d = np.array([np.cos(a), np.sin(a)])
    nrm = np.array([-d[1], d[0]])
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
    offs = corners @ nrm
    out = []
    for c in np.arange(offs.min() + spacing / 2, offs.max(), spacing):
        t = np.linspace(-2.0, 2.0, 40001)
        p = c * nrm + t[:, None] * d
        inside = (p[:, 0] >= 0) & (p[:, 0] <= w) & (p[:, 1] >= 0) & (p[:, 1] <= h)
        if inside.sum() < 2:
            continue
        q = p[inside]
        if np.linalg.norm(q[-1] - q[0]) < 0.03:
            continue
        s = np.linspace(0.0, 1.0, n)[:, None]
        xy = q[0] + s * (q[-1] - q[0]) + [0.3, 0.1]
        out.append(np.column_stack((xy, np.zeros(n))))
    return out


def _sorted_columns(p: np.ndarray) -> np.ndarray:
    q = p.copy()
    q[:, 0], q[:, 1] = np.sort(p[:, 0]), np.sort(p[:, 1])
    return q


def _courses(points: list[np.ndarray], layer: int = 1):
    return [synthetic.as_course(p, layer=layer, course=k + 1) for k, p in enumerate(points)]


@pytest.mark.parametrize("theta, w, h", [(-45.0, 0.3, 0.3), (-30.0, 0.4, 0.25), (-60.0, 0.2, 0.35)])
def test_straight_minus_theta_layer_with_sorted_columns_found_by_its_layer(theta, w, h):
    design = _ply(theta, w, h, 0.02)
    given = _courses([_sorted_columns(p) for p in design])
    assert len(given) >= 10
    # the course alone cannot tell: each is a straight, evenly spaced +θ course as given
    assert not any(find_defects(c) and {d.kind for d in find_defects(c)} & PAIRING for c in given)
    ev = layer_evidence(given)
    for c, true in zip(given, design):
        e = ev.get((c.layer, c.course))
        assert e is not None and e.mirrored, f"C{c.course} not found"
        assert not e.overlaps  # re-paired, no two courses lie on each other
        ds = find_defects(c, layer=e)
        pairing = [d for d in ds if d.kind in PAIRING]
        assert len(pairing) == 1 and pairing[0].kind is DefectKind.COLUMNS_SORTED and pairing[0].blocking
        assert pairing[0].certain and pairing[0].figures["found_in_layer"]
        assert "found in its layer" in pairing[0].message
        with pytest.raises(PlanningError, match="--repair would fix it"):
            screen_course(c, layer=e)
        fixed, done = screen_course(c, repair=True, layer=e)
        assert done
        # the repaired course is the design's −θ course (either direction)
        back = fixed.points[:, :2]
        ok = np.allclose(back, true[:, :2], atol=1e-9) or np.allclose(back, true[::-1, :2], atol=1e-9)
        assert ok, f"C{c.course}: repaired course is not the design's"
        assert abs(pairing[0].figures["angle_repaired_deg"] - theta) < 0.5


@pytest.mark.parametrize("theta", [45.0, 30.0, 0.0, 90.0])
def test_straight_plus_theta_layer_with_sorted_columns_is_not_flagged(theta):
    """A +θ layer's courses have ascending columns too, and are right: re-pairing them would make
    them cross one another, so nothing is found."""
    courses = _courses(_ply(theta, 0.3, 0.25, 0.02))
    assert layer_evidence(courses) == {}
    assert not any(find_defects(c, layer=None) and {d.kind for d in find_defects(c)} & PAIRING for c in courses)


def test_a_copy_of_a_course_is_not_laid_and_names_the_original():
    design = _ply(30.0, 0.3, 0.25, 0.02)
    copy = design[3] + [0.0, 0.001, 0.0]  # the same course 1 mm across, later in the file
    courses = _courses(design + [copy])
    ev = layer_evidence(courses)
    last = courses[-1]
    e = ev[(1, last.course)]
    dup = [o for o in e.overlaps if o.duplicate]
    assert len(dup) == 1 and dup[0].other == 4 and dup[0].fraction > 0.9
    assert abs(dup[0].closest - 0.001 * np.cos(np.radians(30.0))) < 1e-4
    # the original is not the copy (it is laid), but it is told it is lain on
    orig = ev[(1, 4)]
    assert orig.overlaps and not any(o.duplicate for o in orig.overlaps)
    with pytest.raises(PlanningError, match="lies on course 4 of the same layer") as err:
        screen_course(last, repair=True, layer=e)
    assert "duplicate course" in str(err.value) and "remove one of the two" in str(err.value)
    fixed, _ = repair_course(last, layer=e)
    assert fixed is last  # no certain repair
    # every other course of the layer is untouched
    assert set(ev) == {(1, 4), (1, last.course)}


def test_exact_copy_flags_only_the_later_one():
    design = _ply(0.0, 0.3, 0.2, 0.02)
    courses = _courses(design + [design[2].copy()])
    ev = layer_evidence(courses)
    assert [o.duplicate for o in ev[(1, len(courses))].overlaps] == [True]
    assert [o.duplicate for o in ev[(1, 3)].overlaps] == [False]


def test_crossing_courses_are_reported_and_laid():
    a = np.column_stack((np.linspace(0.3, 0.6, 50), np.full(50, 0.2), np.zeros(50)))
    t = np.linspace(0.0, 1.0, 50)
    b = np.column_stack((0.4 + 0.2 * t, 0.1 + 0.2 * t * np.tan(np.radians(35.0)) / 1.0, np.zeros(50)))
    far = a + [0.0, 0.05, 0.0]
    courses = _courses([a, far, b])
    ev = layer_evidence(courses)
    assert set(ev) == {(1, 1), (1, 3)}
    for key, other in (((1, 1), 3), ((1, 3), 1)):
        (ov,) = ev[key].overlaps
        assert ov.other == other and not ov.duplicate and ov.length < 0.01 and ov.closest < OVERLAP_TOL
        c = courses[key[1] - 1]
        ds = [d for d in find_defects(c, layer=ev[key]) if d.kind is DefectKind.COURSES_OVERLAP]
        assert len(ds) == 1 and not ds[0].blocking and f"crosses course {other}" in ds[0].message
        screen_course(c, layer=ev[key])  # laid
        (w,) = overlap_warnings(c, ev[key])
        assert "courses overlap" in w and f"course {other}" in w
    # where: the crossing point of the two lines (y = 0.2)
    x = ev[(1, 1)].overlaps[0].xy
    assert abs(x[1] - 0.2) < 0.0015


def test_courses_end_to_end_and_neighbours_are_not_overlaps():
    """A course split in two along one line (a butt joint 0.5 mm wide) and neighbours 3 mm apart
    (the narrowest tows) lie side by side, not on each other."""
    a = np.column_stack((np.linspace(0.3, 0.45, 30), np.full(30, 0.2), np.zeros(30)))
    b = np.column_stack((np.linspace(0.4505, 0.6, 30), np.full(30, 0.2), np.zeros(30)))
    c = np.column_stack((np.linspace(0.3, 0.6, 60), np.full(60, 0.2032), np.zeros(60)))
    assert layer_evidence(_courses([a, b])) == {}
    assert layer_evidence(_courses([a, c])) == {}  # 3.2 mm apart
    assert layer_evidence(_courses([a, c - [0, 0.0017, 0]])) != {}  # 1.5 mm apart: on each other
    # other layers are not neighbours
    assert layer_evidence(_courses([a], layer=1) + _courses([a], layer=2)) == {}


@pytest.mark.parametrize(
    "name",
    [
        "ExampleAndreFlat",
        "ExampleRik2",
        "ExampleRik3",
        "ExampleRik4",
        "complexPath",
        "demo",
        "demoCurved",
    ],
)
def test_no_false_positive_on_shipped_laminates(name):
    ix = index_laminate(LAMINATES / f"{name}.txt")
    assert layer_evidence([ix.read(e) for e in ix.entries]) == {}


def _write(path: Path, layers: dict[int, list[np.ndarray]]) -> Path:
    lines = []
    for la, courses in layers.items():
        lines.append(f"Layer {la}")
        for k, p in enumerate(courses, start=1):
            lines += [f"Course {k}"] + [" ".join(repr(float(v)) for v in row) for row in p]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_layla_plan_refuses_a_mis_paired_straight_layer_and_repairs_it(tmp_path):
    """End to end, as a user runs it: `layla plan` with two workers (the evidence from one, the
    mold from the other). Judged by the CSVs written: the repaired layer is laid at −45°."""
    import json
    import subprocess
    import sys

    from layla_planner.cell import default_cell
    from layla_planner.coverage import polyline_closest
    from layla_planner.kinematics import fk
    from layla_planner.trajectory import read_csv

    design = _ply(-45.0, 0.2, 0.2, 0.04)
    f = _write(tmp_path / "ply.txt", {1: _ply(45.0, 0.2, 0.2, 0.04), 2: [_sorted_columns(p) for p in design]})

    def plan(*extra: str) -> tuple[int, dict]:
        out = tmp_path / ("out" + "".join(extra))
        r = subprocess.run(
            [sys.executable, "-m", "cli", "plan", str(f), "-o", str(out), "-j", "2", "-q", *extra],
            capture_output=True,
            text=True,
            timeout=600,
        )
        return r.returncode, json.loads((out / "summary.json").read_text()) | {"stdout": r.stdout}

    rc, s = plan()
    assert rc != 0
    failed = {(c["layer"], c["course"]): c for c in s["courses"] if c["status"] != "ok"}
    assert set(failed) == {(2, k) for k in range(1, len(design) + 1)}, s["stdout"][-2000:]
    assert all("found in its layer" in c["reason"] and "--repair" in c["reason"] for c in failed.values())
    rc, s = plan("--repair")
    assert rc == 0, s["stdout"][-2000:]
    out = tmp_path / "out--repair"
    cell = default_cell()
    robot = cell.robot_model()
    for k, true in enumerate(design, start=1):
        c = next(c for c in s["courses"] if (c["layer"], c["course"]) == (2, k))
        assert any("found in its layer" in r for r in c["repairs"])
        d = read_csv(out / c["file"])
        # what the robot would lay: the TCP of the deposit ticks (FK), in the laminate plane,
        # on the design's −45° course (the file gave it as its +45° mirror image)
        T = np.linalg.inv(cell.laminate_matrix()) @ fk(robot, d["q"]) @ cell.tcp_matrix()
        xy = T[np.asarray(d["phase"]) == "deposit", :2, 3]
        dev, _, _ = polyline_closest(xy, true[:, :2])
        assert dev.max() < 0.5e-3, (k, dev.max())
        chord = xy[-1] - xy[0]
        ply = (np.degrees(np.arctan2(chord[1], chord[0])) + 90.0) % 180.0 - 90.0  # fibre angle, [−90°, 90°)
        assert abs(ply + 45.0) < 1.0, (k, ply)


def test_enqueue_refuses_a_course_its_layer_shows_mis_paired(tmp_path):
    from layla_planner.cell import default_cell
    from layla_planner.messages import CourseSpec
    from layla_tools.client import ClientError, course_data

    design = _ply(-45.0, 0.2, 0.2, 0.04)
    f = _write(tmp_path / "ply.txt", {1: [_sorted_columns(p) for p in design], 2: _ply(45.0, 0.2, 0.2, 0.04)})
    cell = default_cell()
    with pytest.raises(ClientError, match=r"L1 C2: columns sorted independently .*found in its layer.*layla check"):
        course_data([CourseSpec(source=str(f), layer=1, course=2)], cell, repair=True)
    # the other layer is enqueued
    (item,) = course_data([CourseSpec(source=str(f), layer=2, course=2)], cell)
    assert item.layer == 2


def _wall(normals: bool) -> list:
    """Five horizontal courses up a vertical cylindrical wall (radius 0.3 m), 20 mm apart in
    height: seen from above all five are one arc."""
    out = []
    for k in range(5):
        a = np.linspace(-0.5, 0.5, 80)
        p = np.column_stack((0.1 + 0.3 * np.cos(a), 0.2 + 0.3 * np.sin(a), np.full(80, 0.05 + 0.02 * k)))
        if normals:
            p = np.hstack((p, np.column_stack((np.cos(a), np.sin(a), np.zeros(80)))))
        out.append(p)
    return out


def test_courses_above_one_another_on_a_wall_are_refused_with_three_columns(tmp_path):
    """Three columns cannot describe a vertical wall: the mold reconstructed from them is a height
    field, and the middle course (at the five courses' mean height, so on that fit) was planned
    with the roller pressing down on a wall. Now every course is refused, naming the course
    above or below; with six columns (the wall's normals) nothing blocks them."""
    f = _write(tmp_path / "wall.txt", {1: _wall(False)})
    ix = index_laminate(f)
    cs = [ix.read(e) for e in ix.entries]
    ev = layer_evidence(cs)
    assert set(ev) == {(1, k) for k in range(1, 6)}
    for c in cs:
        e = ev[(1, c.course)]
        assert all(o.stacked and not o.duplicate for o in e.overlaps)
        ds = [d for d in find_defects(c, layer=e) if d.kind is DefectKind.STACKED_COURSES]
        assert len(ds) == 1 and ds[0].blocking and "six columns" in ds[0].message
        assert ds[0].figures["distance"] >= 0.019
        with pytest.raises(PlanningError, match="courses above one another"):
            screen_course(c, repair=True, layer=e)
        assert overlap_warnings(c, e) == []
    f6 = _write(tmp_path / "wall6.txt", {1: _wall(True)})
    ix6 = index_laminate(f6)
    cs6 = [ix6.read(e) for e in ix6.entries]
    ev6 = layer_evidence(cs6)
    for c in cs6:
        assert not [d for d in find_defects(c, layer=ev6.get((1, c.course))) if d.blocking]
