"""Export defects: found by name with file and line, repaired only when certain, gate of the planner."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from layla_planner.cell import default_cell
from layla_planner.defects import DefectKind, find_defects, lateral_roughness, repair_course, screen_course
from layla_planner.laminate import index_laminate
from layla_planner.messages import PlanRequest
from layla_planner.pathsearch import PlanningError
from layla_planner.planner import MAX_ADVISED_DEVIATION, PlanOptions, _jagged_advice, plan_course
from layla_planner.verify import verify

import synthetic

LAMINATES = Path(str(resources.files("layla_planner") / "data" / "laminates"))
ANDRE = LAMINATES / "ExampleAndreFlat.txt"
CELL = default_cell()
PAIRING = {DefectKind.COLUMNS_SORTED, DefectKind.REVERSED_PAIRING}


def kinds(defects) -> set:
    return {d.kind for d in defects}


# --------------------------------------------------------------------------------------------
# the shipped thesis laminate
# --------------------------------------------------------------------------------------------
def test_andre_flat_minus_theta_layers_flagged_and_repaired():
    ix = index_laminate(ANDRE)
    for e in ix.entries:
        c = ix.read(e)
        ds = find_defects(c)
        pairing = [d for d in ds if d.kind in PAIRING]
        if e.layer in (1, 3):
            assert not pairing, f"L{e.layer} C{e.course} is clean but flagged: {pairing[0].message}"
            continue
        assert len(pairing) == 1 and pairing[0].kind is DefectKind.COLUMNS_SORTED, f"L{e.layer} C{e.course}"
        d = pairing[0]
        assert d.certain and d.blocking
        assert d.line == e.first_line and d.index == 0
        fixed, done = repair_course(c, ds)
        assert DefectKind.COLUMNS_SORTED in kinds(done)
        # re-paired: the −θ course of the balanced laminate, smooth like its +θ twin
        assert d.figures["angle_given_deg"] > 0 > d.figures["angle_repaired_deg"]
        assert lateral_roughness(fixed.points) < 0.3e-3
        assert lateral_roughness(c.points) > 2.5 * lateral_roughness(fixed.points)
        # every repaired waypoint is a pair of values of the file: x from row n-1-i, y from row i
        assert set(np.round(fixed.points[:, 0], 9)) <= set(np.round(c.points[:, 0], 9))
        assert not kinds(find_defects(fixed)) & PAIRING


def test_andre_flat_repaired_course_twin_of_its_plus_theta_course():
    """Layer 2 course k re-paired is the mirror image of layer 1 course k (balanced ±θ)."""
    ix = index_laminate(ANDRE)
    for k in (5, 16, 30):
        plus = ix.read(1, k).points
        minus, _ = repair_course(ix.read(2, k))
        a_plus = np.degrees(np.arctan2(*(plus[-1, :2] - plus[0, :2])[::-1]))
        d = minus.points[-1, :2] - minus.points[0, :2]
        a_minus = np.degrees(np.arctan2(d[1], -d[0]))  # mirrored about x = const
        assert abs(a_plus - a_minus) < 5.0, (k, a_plus, a_minus)


def test_repaired_course_plans_and_verifies():
    ix = index_laminate(ANDRE)
    c = ix.read(2, 16)
    with pytest.raises(PlanningError) as err:
        plan_course(c, CELL)
    text = str(err.value)
    assert err.value.reason == "export defect: columns sorted independently"
    assert "--repair would fix it" in text and f"line {c.lines[0]} of" in text
    assert "max-deviation" not in text
    res = plan_course(c, CELL, options=PlanOptions(repair=True))
    assert res.trajectory.info.repairs and "columns sorted" in res.trajectory.info.repairs[0]
    m = verify(res.trajectory, res.course, CELL)
    assert m.path_max_dev <= 0.5e-3
    assert m.speed_within_05pct >= 0.995
    assert max(m.limit_usage) <= 1.0 + 1e-9
    # and the course laid is the −θ one: travel direction opposite in x to the file's as given
    assert np.sign(res.course.points[-1, 0] - res.course.points[0, 0]) != np.sign(c.points[-1, 0] - c.points[0, 0])


@pytest.mark.parametrize("layer, course", [(2, 1), (2, 33), (4, 15), (4, 29)])
def test_repaired_stubs_and_long_courses_verify(layer, course):
    """The 4-waypoint 30 mm stubs at the plate corners and the longest course, re-paired:
    planned and within 0.5 mm of the re-paired waypoints by FK, speed constant."""
    c = index_laminate(ANDRE).read(layer, course)
    res = plan_course(c, CELL, options=PlanOptions(repair=True))
    m = verify(res.trajectory, res.course, CELL)
    assert m.path_max_dev <= 0.5e-3 and m.speed_within_05pct >= 0.995 and max(m.limit_usage) <= 1.0 + 1e-9


def test_no_false_positive_on_shipped_laminates():
    """Clean courses of every shipped laminate: no pairing defect, nothing that stops planning
    except genuinely short courses."""
    flagged = {
        ("ExampleAndreFlat", 2),
        ("ExampleAndreFlat", 4),
        ("weirdPath", 1),  # the known defects
        ("demoCurved", 2),
    }  # (the demo's −45° ply, exported with its columns sorted on purpose)
    checked = 0
    for path in sorted(LAMINATES.glob("*.txt")):
        ix = index_laminate(path)
        for e in ix.entries:
            c = ix.read(e)
            ds = find_defects(c, CELL.process.min_course_length)
            if (path.stem, e.layer) in flagged:
                assert kinds(ds) & PAIRING, f"{path.stem} L{e.layer} C{e.course} not flagged"
                continue
            checked += 1
            assert not kinds(ds) & PAIRING, f"{path.stem} L{e.layer} C{e.course}: {ds[0].message}"
            for d in ds:
                if d.blocking:
                    assert d.kind is DefectKind.SHORT_COURSE, f"{path.stem} L{e.layer} C{e.course}: {d.message}"
                    L = np.linalg.norm(np.diff(c.points, axis=0), axis=1).sum()
                    assert L < CELL.process.min_course_length
    assert checked > 500


# --------------------------------------------------------------------------------------------
# synthetic defects, written to a file so that the lines are known
# --------------------------------------------------------------------------------------------
def _write(tmp_path, courses: list[np.ndarray]) -> tuple[Path, list[int]]:
    """A one-layer laminate file; returns its path and the first waypoint line of each course."""
    lines, first = ["Layer 1"], []
    for k, pts in enumerate(courses, start=1):
        lines += ["", f"Course {k}", ""]
        first.append(len(lines) + 1)
        lines += [" ".join(repr(float(v)) for v in row) for row in pts]
    path = tmp_path / "defects.txt"
    path.write_text("\n".join(lines) + "\n")
    return path, first


def _minus_theta(theta_deg: float = 30.0, y0: float = 0.35, seed: int = 0) -> np.ndarray:
    """A gently curved −θ course as grid crossings (x decreasing as y grows)."""
    t = np.linspace(0.0, 1.0, 3000)
    x = 0.505 - 0.35 * t
    y = y0 - 0.0 + 0.35 * t * np.tan(np.radians(theta_deg)) + 0.01 * np.sin(2 * t)
    return synthetic.grid_crossings(np.stack([x, y, np.zeros_like(x)], axis=1))


def _terraced(points: np.ndarray, at: tuple[int, ...], step: float) -> tuple[np.ndarray, list[int]]:
    """Heights climbing in terraces as in the curved samples: after waypoint k a waypoint 0.5 mm
    further on is ``step`` higher, and so is everything after it. Returns the points and the
    rows of the risers' upper waypoints."""
    rows, out, lift = [], [], 0.0
    for i, p in enumerate(points):
        out.append(p + [0.0, 0.0, lift])
        if i in at:
            d = points[i + 1] - p
            lift += step
            out.append(p + 0.5e-3 * d / np.linalg.norm(d[:2]) * [1, 1, 0] + [0.0, 0.0, lift])
            rows.append(len(out) - 1)
    return np.array(out), rows


def test_synthetic_defects_found_with_lines(tmp_path):
    clean = _minus_theta()
    sorted_cols = np.sort(clean, axis=0)  # each column sorted on its own
    curved = synthetic.grid_crossings(synthetic.s_course_with_inflection())
    mirrored = curved.copy()
    mirrored[:, 0] = curved[::-1, 0]  # x reversed relative to y, columns not sorted
    dup = clean.copy()
    dup = np.insert(dup, 7, dup[6], axis=0)  # exact duplicate: row 7 (0-based)
    near = clean.copy()
    near = np.insert(near, 12, near[11] + [3e-5, 0.0, 0.0], axis=0)
    short = np.array([[0.1, 0.1, 0.0], [0.1 + 0.77e-3, 0.1, 0.0]])
    ter, risers = _terraced(synthetic.grid_crossings(synthetic.dome_3d()), (8, 15, 22), 1.5e-3)
    path, first = _write(tmp_path, [clean, sorted_cols, mirrored, dup, near, short, ter])
    ix = index_laminate(path)
    found = {e.course: find_defects(ix.read(e)) for e in ix.entries}

    assert not kinds(found[1]) & (PAIRING | {DefectKind.DUPLICATE, DefectKind.SHORT_COURSE})
    (d,) = [d for d in found[2] if d.kind in PAIRING]
    assert d.kind is DefectKind.COLUMNS_SORTED and d.certain and d.line == first[1]
    fixed, _ = repair_course(ix.read(1, 2))
    np.testing.assert_allclose(
        fixed.points[::-1] if fixed.points[0, 0] < fixed.points[-1, 0] else fixed.points, clean, atol=1e-12
    )
    (d,) = [d for d in found[3] if d.kind in PAIRING]
    assert d.kind is DefectKind.REVERSED_PAIRING and d.certain
    np.testing.assert_allclose(d.repaired, curved, atol=1e-12)  # the re-pairing alone
    fixed, _ = repair_course(ix.read(1, 3))  # … then near-duplicates (mesh nodes) dropped
    assert len(fixed.points) < len(curved)
    assert lateral_roughness(fixed.points) <= 1.1 * lateral_roughness(curved)
    (d,) = [d for d in found[4] if d.kind is DefectKind.DUPLICATE]
    assert d.line == first[3] + 7 and d.index == 7 and not d.blocking
    (d,) = [d for d in found[5] if d.kind is DefectKind.NEAR_DUPLICATE]
    assert d.line == first[4] + 12 and d.certain
    fixed, _ = repair_course(ix.read(1, 5))
    assert len(fixed.points) == len(near) - 1 and first[4] + 12 not in fixed.lines
    (d,) = found[6]
    assert d.kind is DefectKind.SHORT_COURSE and d.blocking and not d.certain and d.line == first[5]
    assert "0.77 mm" in d.message
    (d,) = [d for d in found[7] if d.kind is DefectKind.HEIGHT_TERRACE]
    assert d.line == first[6] + risers[0] and d.figures["steps"] == len(risers)
    assert abs(d.figures["max_step"] - 1.5e-3) < 0.3e-3
    # the smooth dome itself has no terraces
    smooth = synthetic.grid_crossings(synthetic.dome_3d())
    assert DefectKind.HEIGHT_TERRACE not in kinds(find_defects(synthetic.as_course(smooth)))


def test_a_ramp_of_the_mold_is_not_a_terrace_but_one_step_treads_are():
    """A course over a 45° ramp joined to the flat by a fillet (exact heights, 1.25 mm apart):
    every step of the ramp is steep against the course's median slope (the flat), so it read as
    186 'risers'; it is as steep as its neighbours, so none is. The terraces of the shipped
    demoCurved (treads one 5 mm step long) are still found."""
    x = np.linspace(0.25, 0.5, 200)
    r, x0 = 0.015, 0.4
    xe = x0 + r * np.sin(np.pi / 4)
    z = np.where(x <= x0, 0.0, r - np.sqrt(np.maximum(r * r - (x - x0) ** 2, 0.0)))
    z = np.where(x > xe, r - r * np.cos(np.pi / 4) + (x - xe), z)
    ramp = np.column_stack((x, np.full_like(x, 0.1), np.minimum(z, 0.04)))
    assert DefectKind.HEIGHT_TERRACE not in kinds(find_defects(synthetic.as_course(ramp)))
    ix = index_laminate(LAMINATES / "demoCurved.txt")
    terraced = [e for e in ix.entries if DefectKind.HEIGHT_TERRACE in kinds(find_defects(ix.read(e)))]
    assert {e.layer for e in terraced} == {1} and len(terraced) == 5


def test_shuffled_column_of_random_courses_always_found():
    """Not tuned to one file: −θ courses at many angles and offsets, sorted column-wise."""
    for k, (theta, y0) in enumerate([(10, 0.1), (20, 0.05), (35, 0.0), (45, 0.02), (60, 0.0), (75, 0.0)]):
        clean = _minus_theta(theta, y0, seed=k)
        assert not kinds(find_defects(synthetic.as_course(clean))) & PAIRING, theta
        ds = find_defects(synthetic.as_course(np.sort(clean, axis=0)))
        assert DefectKind.COLUMNS_SORTED in kinds(ds), theta


def test_short_course_not_laid_even_with_repair():
    c = synthetic.as_course(np.array([[0.1, 0.1, 0.0], [0.1 + 0.77e-3, 0.1, 0.0]]))
    for repair in (False, True):
        with pytest.raises(PlanningError) as err:
            plan_course(c, CELL, options=PlanOptions(repair=repair))
        assert err.value.reason == "course too short" and "--repair" not in str(err.value)


def test_uncertain_repair_is_refused_not_applied():
    """A mis-paired 3D course whose heights fit either column: no certain repair."""
    clean = _minus_theta()
    clean[:, 2] = 0.01  # planar but raised: still certain
    c = synthetic.as_course(np.sort(clean, axis=0))
    fixed, done = screen_course(c, repair=True)
    assert done and fixed is not c
    sym = np.sort(clean, axis=0)
    sym[:, 2] = 0.02 * np.sin(np.linspace(0, np.pi, len(sym)))  # symmetric: fits both pairings
    c = synthetic.as_course(sym)
    with pytest.raises(PlanningError, match="no certain repair"):
        screen_course(c, repair=True)


def test_jagged_advice_never_above_a_millimetre():
    assert "--max-deviation 0.8" in _jagged_advice(0.74e-3)
    for dev in (1.2e-3, 3e-3, 8e-3):
        text = _jagged_advice(dev)
        assert "--max-deviation" not in text and "layla check" in text
    assert MAX_ADVISED_DEVIATION <= 1e-3


def test_planner_service_refuses_defective_course_with_the_same_message():
    from layla_planner.service import PlannerService

    c = index_laminate(ANDRE).read(4, 3)
    svc = PlannerService(CELL)
    try:
        from layla_planner import bus
        from layla_planner.messages import PlanReply

        reply = bus.unpack(svc._plan(PlanRequest.for_course(c, job_id=7)), PlanReply)
    finally:
        svc._pool.shutdown()
    assert not reply.ok
    assert "export defect: columns sorted independently" in reply.error
    assert "--repair would fix it" in reply.error and f"line {c.lines[0]}" in reply.error


def test_rows_out_of_order_found_not_repaired(tmp_path):
    clean = _minus_theta()
    shuffled = clean.copy()
    shuffled[:, 0] = np.random.default_rng(4).permutation(clean[:, 0])  # one column shuffled
    swapped = clean.copy()
    swapped[[9, 10]] = swapped[[10, 9]]  # two rows exchanged
    path, first = _write(tmp_path, [shuffled, swapped])
    ix = index_laminate(path)
    for k, row in ((1, None), (2, 9)):  # the step leaving row 9 (it holds waypoint 10) turns back
        ds = find_defects(ix.read(1, k))
        (d,) = [d for d in ds if d.kind is DefectKind.OUT_OF_ORDER]
        assert d.blocking and not d.certain, k
        if row is not None:
            assert d.line == first[1] + row
        with pytest.raises(PlanningError, match="no certain repair"):
            screen_course(ix.read(1, k), repair=True)


def test_no_false_positive_on_noisy_straight_courses():
    """Straight courses, evenly or unevenly spaced, with the waypoint noise of real exports
    (σ up to 0.07 mm) and six-decimal rounding: never taken for mis-paired (seeded: 3000 cases,
    3 to 11 waypoints; evenly spaced ones are the hard case, their mirror image is straight too)."""
    rng = np.random.default_rng(0)
    for _ in range(3000):
        n = int(rng.integers(3, 12))
        th, L, sig = rng.uniform(-80, 80), rng.uniform(0.02, 0.6), rng.choice([1e-6, 5e-6, 2e-5, 7e-5])
        s = np.linspace(0, L, n) if rng.random() < 0.5 else np.sort(np.concatenate(([0, L], rng.uniform(0, L, n - 2))))
        p = np.stack([0.1 + s * np.cos(np.radians(th)), 0.1 + s * np.sin(np.radians(th)), np.zeros(n)], axis=1)
        p[:, :2] += rng.normal(0.0, sig, (n, 2))
        ds = find_defects(synthetic.as_course(np.round(p, 6)))
        assert not kinds(ds) & PAIRING, (n, th, L, sig, ds[0].message)


def test_noise_is_not_taken_for_rows_out_of_order():
    """Uneven and grid-crossing samples with noise up to 0.3 mm (4× real exports): no reversal
    found (seeded, 400 courses); two exchanged rows of a clean course are found (≥ 95 %)."""
    for seed in range(100):
        for sig in (40e-6, 300e-6):
            for pts in (
                synthetic.noisy(synthetic.uneven_sample(synthetic.s_course_with_inflection(), 60), sig, seed),
                synthetic.noisy(synthetic.grid_crossings(synthetic.variable_stiffness()), sig, seed),
            ):
                assert DefectKind.OUT_OF_ORDER not in kinds(find_defects(synthetic.as_course(pts))), (seed, sig)
    found = 0
    for seed in range(100):
        rng = np.random.default_rng(seed)
        c = synthetic.grid_crossings(synthetic.variable_stiffness(T1=rng.uniform(0, 40), y0=rng.uniform(0.05, 0.3)))
        i = int(rng.integers(2, len(c) - 3))
        c[[i, i + 1]] = c[[i + 1, i]]
        found += DefectKind.OUT_OF_ORDER in kinds(find_defects(synthetic.as_course(c)))
    assert found >= 95


def test_exactly_smooth_repairing_is_found_however_small_the_zigzag():
    """A straight −θ course of a noise-free export (grid crossings, six decimals) stored with its
    columns sorted: its zig-zag is small (3-point residual below PAIRING_MIN_EXCESS, where noise
    could explain it) but re-paired it is straight to the µm — mis-paired, and named so instead
    of 'too jagged' with advice to loosen --max-deviation (which would lay it at +θ)."""
    from layla_planner.defects import PAIRING_MIN_EXCESS

    found = 0
    for k, (th, off) in enumerate([(-45.0, 0.02), (-45.0, 0.0), (-30.0, 0.013), (-60.0, 0.007)]):
        a = np.radians(th)
        t = np.linspace(-0.125, 0.125, 2000)
        c = np.array([0.3037, 0.2071]) + off * np.array([np.sin(-a), np.cos(a)])
        dense = np.column_stack((c[0] + t * np.cos(a), c[1] + t * np.sin(a), np.zeros_like(t)))
        p = synthetic.grid_crossings(dense)
        p = p[np.concatenate(([True], np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-6))]
        given = p.copy()
        given[:, 0], given[:, 1] = np.sort(p[:, 0]), np.sort(p[:, 1])
        ds = find_defects(synthetic.as_course(given, course=k + 1))
        pairing = [d for d in ds if d.kind in PAIRING]
        assert pairing and pairing[0].certain, (th, off, [d.message for d in ds])
        assert abs(pairing[0].figures["angle_repaired_deg"] - th) < 1.0
        found += pairing[0].figures["roughness_given"] < PAIRING_MIN_EXCESS
    assert found >= 1  # at least one case the residual rule alone misses
    # clean exact courses re-paired are not smooth: never flagged
    for clean in (
        synthetic.grid_crossings(synthetic.s_course_with_inflection()),
        synthetic.grid_crossings(synthetic.curvature_jump()),
        synthetic.circle_arc(),
        synthetic.grid_crossings(
            np.column_stack((np.linspace(0.1, 0.5, 900), np.linspace(0.31, 0.05, 900), np.zeros(900)))
        ),
    ):
        assert not kinds(find_defects(synthetic.as_course(clean))) & PAIRING


def test_file_in_millimetres_is_named_not_planned(tmp_path):
    """A laminate written in millimetres (coordinates of hundreds): each course is refused as
    'coordinates not in metres' with its line, at once — the planner ran out of memory on it
    (MemoryError after a minute; a curved one in the mold reconstruction) — and no mold is
    reconstructed from it."""
    from layla_planner.surface import laminate_mold

    t = np.linspace(0.0, 300.0, 31)
    c1 = np.column_stack((100 + t * np.cos(0.35), 100 + t * np.sin(0.35), np.linspace(0, 5, 31)))
    path, first = _write(tmp_path, [c1, c1 + [0, 50, 0]])
    ix = index_laminate(path)
    c = ix.read(1, 2)
    ds = find_defects(c)
    assert [d.kind for d in ds] == [DefectKind.NOT_METRES]
    assert ds[0].blocking and not ds[0].certain and ds[0].line == first[1] + 30 and "millimetres" in ds[0].message
    with pytest.raises(PlanningError) as err:
        plan_course(c, CELL, options=PlanOptions(repair=True))
    assert err.value.reason == "export defect: coordinates not in metres"
    assert f"line {first[1] + 30} of {path}" in str(err.value)
    m = laminate_mold(ix, CELL)
    assert m.source == "flat"


@pytest.mark.parametrize("unit, scale", [("centimetres", 100.0), ("inches", 1 / 0.0254)])
def test_file_in_centimetres_or_inches_is_refused_at_once_as_out_of_reach(tmp_path, unit, scale):
    """Coordinates in centimetres or inches stay under 50 m (not 'not metres'): the course lies
    20–50 m from the robot. It is refused before any fit (the fit and search took 10 s to find it
    unreachable at the approach's first sample), naming the farthest waypoint, its line, the
    bound and the unit that would put it in reach. A course in reach is not touched by it."""
    from layla_planner.kinematics import fk, reach_bound

    t = np.linspace(0.0, 0.2, 31)
    metres = np.column_stack((0.2 + t * np.cos(0.35), 0.1 + t * np.sin(0.35), np.zeros(31)))
    path, first = _write(tmp_path, [metres * scale])  # coordinates up to 40 m
    c = index_laminate(path).read(1, 1)
    with pytest.raises(PlanningError) as err:
        plan_course(c, CELL)
    e = err.value
    assert e.kind.value == "unreachable" and e.reason == "out of reach"
    assert f"waypoint 30 (line {first[0] + 30} of {path})" in e.detail and unit in e.detail
    # the bound is certain: no sampled configuration's TCP is beyond it
    robot = CELL.robot_model()
    q = np.random.default_rng(0).uniform(robot.lower, robot.upper, (20000, 6))
    reach = np.linalg.norm((fk(robot, q) @ CELL.tcp_matrix())[:, :3, 3], axis=1)
    assert reach.max() <= reach_bound(robot, CELL.tcp_matrix())
    plan_course(synthetic.as_course(metres), CELL)  # in metres: planned


def test_normals_pointing_into_the_mold_found_and_flipped(tmp_path):
    """Six-column normals exported with the sign flipped (z < 0, into the mold): named with the
    line — the planner said 'unreachable: A5 would be 163°' — and flipped by --repair when each
    is clearly downward; a near-horizontal one makes the flip uncertain."""
    t = np.linspace(0.0, 0.25, 26)
    p = np.column_stack((0.15 + t * np.cos(0.3), 0.1 + t * np.sin(0.3), 0.02 * t))
    n = np.tile([-0.02, 0.0, 1.0], (26, 1)) / np.linalg.norm([-0.02, 0.0, 1.0])
    part = n.copy()
    part[10:] *= -1.0
    edge = n.copy()
    edge[5] = [1.0, 0.0, -0.01]
    path, first = _write(tmp_path, [np.hstack((p, -n)), np.hstack((p, part)), np.hstack((p, edge))])
    ix = index_laminate(path)
    c1, c2, c3 = (ix.read(1, k) for k in (1, 2, 3))
    for c, line, certain in ((c1, first[0], True), (c2, first[1] + 10, True), (c3, first[2] + 5, False)):
        d = [d for d in find_defects(c) if d.kind is DefectKind.NORMALS_INTO_MOLD]
        assert len(d) == 1 and d[0].blocking and d[0].certain is certain and d[0].line == line, d
    fixed, done = repair_course(c2)
    assert [d.kind for d in done] == [DefectKind.NORMALS_INTO_MOLD]
    assert np.allclose(fixed.normals, n) and np.array_equal(fixed.points, c2.points)
    with pytest.raises(PlanningError) as err:
        plan_course(c1, CELL)
    assert err.value.reason == "export defect: normals point into the mold" and "--repair would fix it" in str(
        err.value
    )
    res = plan_course(c1, CELL, options=PlanOptions(repair=True))
    assert res.trajectory.info.normals_source == "file" and np.allclose(res.course.normals, n)
    with pytest.raises(PlanningError):
        plan_course(c3, CELL, options=PlanOptions(repair=True))


@pytest.mark.parametrize("mold_name", ["cylinder", "sphere", "saddle"])
def test_normals_that_lie_along_the_course_are_named(tmp_path, mold_name):
    """Six columns whose last three are not the mold normal but the course's tangent (another
    column exported in their place): named, with the line, not laid — they made the head collide
    with the table ('penetration 101.8 mm'). The true normals of a terraced six-column file on
    each analytic mold are never taken for it."""
    import analytic_molds as am

    mold = am.Mold(mold_name)
    f = am.write_laminate(tmp_path / "true.txt", mold, am.courses_xy(30.0), normals=True)
    ix = index_laminate(f)
    for e in ix.entries:
        assert DefectKind.NORMALS_ALONG_COURSE not in kinds(find_defects(ix.read(e))), (e.layer, e.course)
    # the same file with the tangent in columns 4–6
    rows, out = f.read_text().splitlines(), []
    block: list[list[float]] = []

    def flush():
        if block:
            p = np.array(block)[:, :3]
            t = np.gradient(p, axis=0)
            t /= np.linalg.norm(t, axis=1, keepdims=True)
            out.extend(" ".join(repr(float(v)) for v in np.concatenate((a, b))) for a, b in zip(p, t))
            block.clear()

    for r in rows:
        if r[:1].isalpha():
            flush()
            out.append(r)
        else:
            block.append([float(v) for v in r.split()])
    flush()
    bad = tmp_path / "tangent.txt"
    bad.write_text("\n".join(out) + "\n")
    ix = index_laminate(bad)
    c = ix.read(ix.entries[0])
    (d,) = [d for d in find_defects(c) if d.kind is DefectKind.NORMALS_ALONG_COURSE]
    assert d.blocking and not d.certain and d.line == ix.entries[0].first_line
    assert d.figures["median_angle_deg"] < 5.0
    with pytest.raises(PlanningError, match="normals along the course"):
        plan_course(c, CELL, options=PlanOptions(repair=True))
