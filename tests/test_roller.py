"""The compaction roller (#16): a collision body against the obstacles and the arm, and on a
curved mold it touches the mold only on its contact patch — known geometry, exact figures."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from analytic_molds import CELL, ROBOT, Mold, courses_xy, write_laminate
from layla_planner.cell import Obstacle
from layla_planner.collision import ROLLER, cell_collision_model, check_samples
from layla_planner.kinematics import fk_tcp
from layla_planner.laminate import index_laminate
from layla_planner.planner import plan_course
from layla_planner.roller import ACROSS, roller_points, roller_sink
from layla_planner.surface import fit_height_field, laminate_mold


def _wide(cell, width: float):
    return msgspec.structs.replace(cell, process=msgspec.structs.replace(cell.process, roller_width=width))


def _field(f, spacing: float = 0.01, half: float = 0.2):
    """A height field fitted to z = f(x, y) on 2·half × 2·half (m) around the origin, 2.5 mm samples."""
    n = int(round(2 * half / 0.0025)) + 1
    x, y = np.meshgrid(np.linspace(-half, half, n), np.linspace(-half, half, n))
    pts = np.column_stack((x.ravel(), y.ravel(), f(x.ravel(), y.ravel())))
    return fit_height_field(pts, spacing, penalty=1e-8)


def _poses_along_x(n: int = 5) -> np.ndarray:
    """TCP frames on the line y = 0, z = 0 heading +x (x = −heading, z = −normal, y = z × x)."""
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 0] = [-1.0, 0.0, 0.0]
    T[:, :3, 2] = [0.0, 0.0, -1.0]
    T[:, :3, 1] = np.cross(T[0, :3, 2], T[0, :3, 0])
    T[:, 0, 3] = np.linspace(-0.1, 0.1, n)
    return T


def test_roller_points_lie_on_the_roller():
    T = _poses_along_x(3)
    r, w = 0.03, 0.04
    P = roller_points(T, r, w)
    centre = T[:, None, :3, 3] + np.array([0.0, 0.0, r])  # the axis r above the TCP (z into the mold)
    rel = P - centre
    assert np.allclose(np.hypot(rel[..., 0], rel[..., 2]), r)  # on the cylinder
    assert np.isclose(rel[..., 1].min(), -w / 2) and np.isclose(rel[..., 1].max(), w / 2)
    assert rel[..., 2].max() <= 1e-12  # the lower half only
    assert np.allclose(np.abs(P[:, :, 2]).min(axis=1), 0.0)  # its bottom line through the TCP


@pytest.mark.parametrize("R", [0.3, 0.6])
def test_concave_across_the_course_the_edges_sink_by_the_sagitta(R):
    """A trough z = y²/2R, the course along its bottom: the roller's edges are (w/2)²/2R inside
    the mold; on the ridge z = −y²/2R and on a plane nothing but the contact line touches."""
    w, r = 0.06, 0.03
    T = _poses_along_x()
    trough = _field(lambda x, y: y * y / (2 * R))
    sink = roller_sink(trough, 0.0, T, r, w)
    expected = (w / 2) ** 2 / (2 * R)  # vertical gap; the normal there tilts by w/2R: cos ≈ 1 − 1e-3
    assert sink.depth == pytest.approx(expected, rel=0.02)
    assert abs(sink.across) == pytest.approx(w / 2) and sink.angle == 0.0
    assert "mm left of the course" in sink.where() or "mm right of the course" in sink.where()
    for f in (lambda x, y: -y * y / (2 * R), lambda x, y: 0.0 * x):
        clear = roller_sink(_field(f), 0.0, T, r, w)
        assert clear.depth <= 1e-6
    # one ply higher (the offset surface): the same trough, the same sink
    assert roller_sink(trough, 0.5e-3, T + _lift(0.5e-3), r, w).depth == pytest.approx(expected, rel=0.03)


def _lift(dz: float) -> np.ndarray:
    d = np.zeros((4, 4))
    d[2, 3] = dz
    return d


def test_a_wall_ahead_of_the_roller_is_found_in_front_of_it():
    """A step 15 mm high, 18 mm ahead of the TCP (the course runs on the low side towards it):
    the 30 mm roller's front is in it, not its edges or its back."""
    T = _poses_along_x(1)
    T[0, 0, 3] = 0.0
    # fitted on 0.16 m × 0.16 m: the roller's footprint (30 mm wide, radius 30 mm) lies well inside,
    # the same sink to 1e-9 m as on 0.4 m × 0.4 m in a twelfth of the time
    step = _field(lambda x, y: 0.015 / (1.0 + np.exp(-(x - 0.018) / 0.002)), spacing=0.004, half=0.08)
    sink = roller_sink(step, 0.0, T, 0.03, 0.03)
    assert sink.depth > 1e-3 and sink.angle > 0  # ahead of the bottom line
    assert "ahead of its bottom line" in sink.where()


def test_a_wide_roller_on_a_mold_concave_across_the_course_is_measured_and_said(tmp_path):
    """The saddle z = (x² − y²)/1.2: a course along y has the concave x across it. A 100 mm roller
    would sink (50 mm)²/1.2 = 2.1 mm at its edges: the figure and a warning that names the roller,
    where and how deep. The default 30 mm roller sinks 0.19 mm (within its 0.5 mm compliance):
    no warning; along x (convex across) the wide roller is clear."""
    mold = Mold("saddle")
    idx = index_laminate(write_laminate(tmp_path / "saddle.txt", mold, courses_xy(90.0)))
    m = laminate_mold(idx, CELL)
    info = plan_course(idx.read(1, 5), _wide(CELL, 0.10), ROBOT, mold=m).trajectory.info
    assert 1.6e-3 <= info.roller_sink <= 2.6e-3  # the sagitta, within the reconstruction's error
    (note,) = [w for w in info.warnings if "roller" in w]
    assert (
        "of the course" in note and "process.roller_compliance" in note and f"{info.roller_sink * 1e3:.2f} mm" in note
    )
    narrow = plan_course(idx.read(1, 5), CELL, ROBOT, mold=m).trajectory.info
    assert 0.1e-3 <= narrow.roller_sink <= 0.3e-3 and not any("roller" in w for w in narrow.warnings)
    idx_x = index_laminate(write_laminate(tmp_path / "saddle_x.txt", mold, courses_xy(0.0)))
    along_x = plan_course(idx_x.read(1, 5), _wide(CELL, 0.10), ROBOT, mold=laminate_mold(idx_x, CELL)).trajectory.info
    assert along_x.roller_sink <= 0.1e-3 and not any("roller" in w for w in along_x.warnings)


def test_the_roller_is_a_collision_body_against_obstacles():
    """A 20 mm cube where the roller is (its axis 30 mm above the TCP), 20 mm below the head's end:
    the pair found is the roller's; moved 100 mm aside, nothing is hit."""
    q = np.radians([0.0, -90.0, 90.0, 0.0, 60.0, 0.0])[None]
    T = fk_tcp(ROBOT, q[0], CELL.tcp_matrix())
    centre = T[:3, 3] - CELL.process.roller_radius * T[:3, 2]
    for shift, hit in ((0.0, True), (0.1, False)):
        c = centre + shift * T[:3, 0]
        cell = msgspec.structs.replace(
            CELL, obstacle=[Obstacle("block", [float(v) for v in (*(c - 0.01), *(c + 0.01))])]
        )
        cm = cell_collision_model(cell, None, ROBOT)
        assert ROLLER in [cap.name for cap in cm.capsules]
        rep = check_samples(cm, q)
        assert rep.ok is not hit
        if hit:
            assert rep.pair == (ROLLER, "obstacle 'block'") and rep.distance < 0
    assert ACROSS >= 3


def test_the_roller_in_the_mold_is_said_in_the_plan_summary_and_by_layla_check(tmp_path, capsys):
    """The saddle with a 100 mm roller (cell file): `layla plan` names the course in its report
    line and counts it in summary.json's totals; `layla check` measures the same depth on the
    same course (the planner's own check on the course's tool path) and names it; the default
    30 mm roller is within its compliance: nothing said, by either."""
    import json

    from cli.main import main

    path = write_laminate(tmp_path / "saddle.txt", Mold("saddle"), courses_xy(90.0))
    wide = tmp_path / "wide.toml"
    wide.write_text("[process]\nroller_width = 0.1\n")
    out = tmp_path / "plan"
    out.mkdir()
    assert main(["plan", str(path), "--layer", "1", "--course", "4-6", "--cell", str(wide), "--out", str(out)]) == 0
    report = capsys.readouterr().out
    doc = json.loads((out / "summary.json").read_text())
    sinks = {c["course"]: c["roller_sink"] for c in doc["courses"]}
    assert doc["totals"]["roller_sink_over_compliance"] == 3 and all(1.6e-3 <= v <= 2.6e-3 for v in sinks.values())
    assert "Roller: on 3 planned courses" in " ".join(report.split()) and "L1 C" in report
    assert main(["check", str(path), "--no-reach", "--json", "--cell", str(wide)]) in (0, 1)
    chk = json.loads(capsys.readouterr().out)
    by = {(c["layer"], c["course"]): c for c in chk["courses"]}
    for k, v in sinks.items():  # the same check on the same course: the same figure
        assert by[(1, k)]["roller_sink"] == pytest.approx(v, abs=0.1e-3)
        assert "roller would be" in by[(1, k)]["roller"] and "process.roller_compliance" in by[(1, k)]["roller"]
    assert chk["totals"]["roller_sink_over_compliance"] >= 3
    assert main(["check", str(path), "--no-reach", "--json"]) in (0, 1)
    narrow = json.loads(capsys.readouterr().out)
    assert narrow["totals"]["roller_sink_over_compliance"] == 0
    assert all(c["roller"] == "" and c["roller_sink"] < CELL.process.roller_compliance for c in narrow["courses"])


def test_a_trough_before_the_first_waypoint_is_said_to_be_in_the_approach():
    """A mold flat under the course and a 50 mm trough across it just before the course's start:
    the roller sinks (w/2)²/2R ≈ 2.2 mm at most there, in the approach's tangential extension, and
    the warning says so; the course reversed (the trough after its last waypoint): in the retract."""
    from layla_planner.laminate import Course
    from layla_planner.planner import PlanOptions
    from layla_planner.surface import Mold as MoldSurface

    def f(x, y):
        return (x - 0.3) ** 2 / (2 * 0.05) / (1.0 + np.exp((y - 0.09) / 0.004))

    x, y = np.meshgrid(np.linspace(0.1, 0.5, 161), np.linspace(0.0, 0.4, 161))
    surf = fit_height_field(np.column_stack((x.ravel(), y.ravel(), f(x.ravel(), y.ravel()))), 0.005, penalty=1e-8)
    mold = MoldSurface(surf, "reconstructed", "a trough before the course")
    yy = np.arange(0.12, 0.32, 0.005)
    pts = np.column_stack((np.full_like(yy, 0.3), yy, f(0.3, yy)))
    course = Course("trough.txt", 1, 1, 3, pts, None, np.arange(len(pts)) + 3)
    for reverse, where in (
        (False, "(in the approach, before the first waypoint)"),
        (True, "(in the retract, after the last waypoint)"),
    ):
        info = plan_course(course, CELL, ROBOT, PlanOptions(reverse=reverse), mold=mold).trajectory.info
        (note,) = [w for w in info.warnings if "roller" in w]
        assert 0.5e-3 < info.roller_sink <= 2.4e-3 and where in note, note
