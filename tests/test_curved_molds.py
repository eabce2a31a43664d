"""Courses on curved molds, judged by forward kinematics against the TRUE analytic surface.

Each mold (cylinder, sphere, saddle) is written as a three-column laminate file whose heights
climb in terraces, as real design exports do (the height of the design mesh's facet, constant
over each 6 mm cell: steps of 1–4 mm where its lines are crossed). The planner reconstructs the
mold from all waypoints of the file (or reads it from a mesh) and must lay the courses ON the
true surface: roller axis along the true normal, TCP on the surface and on the designed curve,
speed constant, as fast as the course's own geometry allows, and the approach and lift clear
of the mold.
"""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from analytic_molds import CELL, ROBOT, Mold, courses_xy, measure, write_laminate, write_stl
from layla_planner.laminate import index_laminate
from layla_planner.pathsearch import follow
from layla_planner.planner import flange_poses, plan_course
from layla_planner.surface import laminate_mold
from layla_planner.timing import max_constant_speed, path_derivatives
from layla_planner.trajectory import APPROACH, DEPOSIT, RETRACT
from layla_planner.transforms import inverse


def deposit_only_limit(res) -> float:
    """The largest constant speed the deposit's own geometry allows (same margin as the planner)."""
    path = res.path
    s = np.linspace(0.0, path.length, int(path.length / 1e-3) + 1)
    q = follow(ROBOT, flange_poses(path, s, CELL.laminate_matrix(), inverse(CELL.tcp_matrix())), s, res.joint_path)
    d1, d2, d3 = path_derivatives(s, q)
    return max_constant_speed(s, d1, d2, d3, ROBOT.vel_max, ROBOT.acc_max, ROBOT.jerk_max).speed


def assert_on_mold(
    res, mold: Mold, xy, label: str, edge: float = 0.0, edge_tilt: float = 1.0, true_clearance: bool = True
):
    """The issue's bar. ``edge`` (m): at that distance from the deposit ends (the border of the
    area the waypoints cover, where a reconstructed surface is least certain) the tilt may reach
    ``edge_tilt`` degrees. ``true_clearance``: the lifts are checked against the true surface
    (a mesh is known beyond the courses; a reconstruction only continues the covered area)."""
    m = measure(res, mold, xy)
    s = res.tick_s[m["dep"]]
    inner = (s >= edge) & (s <= res.path.length - edge)
    assert m["tilt"][inner].max() <= 1.0, f"{label}: roller tilted {m['tilt'][inner].max():.2f}° off the true normal"
    assert m["tilt"].max() <= edge_tilt, f"{label}: roller tilted {m['tilt'].max():.2f}° off the true normal at an end"
    dep = m["dep"]
    assert np.abs(m["height"][dep]).max() <= 0.5e-3, (
        f"{label}: TCP {np.abs(m['height'][dep]).max() * 1e3:.2f} mm off the true surface"
    )
    assert m["off_curve"].max() <= 0.5e-3, f"{label}: TCP {m['off_curve'].max() * 1e3:.2f} mm off the true curve"
    assert m["start"] <= 0.5e-3 and m["end"] <= 0.5e-3, (
        f"{label}: deposit ends {m['start'] * 1e3:.2f} / {m['end'] * 1e3:.2f} mm from the first/last waypoint"
    )
    assert m["speed_err"] <= 0.005, f"{label}: speed varies by {m['speed_err'] * 100:.2f} %"
    v_req = CELL.process.laydown_speed
    limit = min(v_req, deposit_only_limit(res))
    assert m["speed"] >= 0.9 * limit, (
        f"{label}: planned {m['speed']:.4f} m/s, the deposit alone allows {limit:.4f} m/s "
        f"({res.trajectory.info.speed_limited_by}; {res.trajectory.info.warnings})"
    )
    assert res.trajectory.info.lift_clearance >= CELL.process.lift_height
    if true_clearance:  # approach and lift clear the true surface: never into it, ≥ lift_height at their ends
        h = m["height"]
        ph = m["phase"]
        assert h[(ph == APPROACH) | (ph == RETRACT)].min() >= -0.05e-3, f"{label}: the lift dips into the mold"
        assert min(h[0], h[-1]) >= CELL.process.lift_height, (
            f"{label}: only {min(h[0], h[-1]) * 1e3:.1f} mm above the mold at the end of the lift"
        )
    return m


MOLDS = ["cylinder", "sphere", "saddle"]


@pytest.mark.parametrize("name", MOLDS)
@pytest.mark.parametrize("angle", [0.0, 35.0, 90.0])
def test_terraced_three_column_courses_are_laid_on_the_true_surface(tmp_path, name, angle):
    mold = Mold(name)
    xys = courses_xy(angle)
    f = write_laminate(tmp_path / f"{name}.txt", mold, xys)
    idx = index_laminate(f)
    # the file really is terraced: heights off the true surface by up to several mm
    pts = np.concatenate([idx.read(e).points for e in idx.entries])
    assert np.abs(pts[:, 2] - mold.f(pts[:, 0], pts[:, 1])).max() > 1e-3
    m = laminate_mold(idx, CELL)
    assert m.source == "reconstructed"
    for k in (3, 4, 5):
        res = plan_course(idx.read(1, k + 1), CELL, ROBOT, mold=m)
        assert res.trajectory.info.normals_source == "reconstructed"
        assert res.trajectory.info.height_correction > 0.0  # terraces removed, not refused
        m_ = assert_on_mold(
            res, mold, xys[k], f"{name} {angle}° course {k + 1}", edge=0.02, edge_tilt=3.5, true_clearance=False
        )
        # within 20 mm of an end at the edge of the waypoints the surface is fitted from one side
        # (measured up to 3.3°, cylinder at 90°): where that is more than 1° the plan says so
        # (edge_tilt, counted in the report's Normals: line), and never less than it is
        info = res.trajectory.info
        if m_["tilt"].max() > 1.0:
            assert np.degrees(info.edge_tilt) >= m_["tilt"].max(), f"{name} {angle}° course {k + 1}: {info.warnings}"


def test_without_the_mold_the_roller_would_tilt(tmp_path):
    """The comparison that makes the test above meaningful: the laminate +z is off the normal."""
    mold = Mold("cylinder")
    xys = courses_xy(0.0)
    idx = index_laminate(write_laminate(tmp_path / "c.txt", mold, xys, terraces=False))
    res = plan_course(idx.read(1, 2), CELL, ROBOT)
    assert measure(res, mold, xys[1])["tilt"].max() > 5.0


@pytest.mark.parametrize("name", MOLDS)
def test_mesh_given_mold(tmp_path, name):
    mold = Mold(name)
    xys = courses_xy(35.0)
    idx = index_laminate(write_laminate(tmp_path / f"{name}.txt", mold, xys))
    stl = write_stl(tmp_path / f"{name}.stl", mold)
    m = laminate_mold(idx, CELL, mesh=stl)
    assert m.source == "mesh" and m.offsets[1] == 0.0
    for k in (0, 3):
        res = plan_course(idx.read(1, k + 1), CELL, ROBOT, mold=m)
        assert res.trajectory.info.normals_source == "mesh"
        assert_on_mold(res, mold, xys[k], f"{name} mesh course {k + 1}")


def test_six_column_courses_keep_their_normals(tmp_path):
    mold = Mold("cylinder")
    xys = courses_xy(35.0, n=3)
    idx = index_laminate(write_laminate(tmp_path / "n.txt", mold, xys, normals=True, terraces=False))
    m = laminate_mold(idx, CELL)
    res = plan_course(idx.read(1, 2), CELL, ROBOT, mold=m)
    assert res.trajectory.info.normals_source == "file"
    assert_on_mold(res, mold, xys[1], "six-column cylinder")


def test_stacked_layer_lies_one_ply_above_the_mold(tmp_path):
    mold = Mold("cylinder")
    xys = courses_xy(0.0)
    f = tmp_path / "two.txt"
    write_laminate(f, mold, xys, plies=(0.0, 0.0))
    idx = index_laminate(f)
    m = laminate_mold(idx, CELL, stacking="ply")
    t = CELL.process.ply_thickness
    assert m.offsets[1] == pytest.approx(0.0, abs=0.1e-3) and m.offsets[2] == pytest.approx(m.offsets[1] + t)
    res = plan_course(idx.read(2, 3), CELL, ROBOT, mold=m)
    h = measure(res, mold, xys[2])["height"]
    dep = res.trajectory.phase_array() == DEPOSIT
    assert np.abs(h[dep] - t).max() <= 0.3e-3


def test_with_repair_the_mold_is_fitted_to_the_courses_as_repaired(tmp_path):
    """`--repair` lays the repaired courses, so the mold reconstructed from the file is fitted to
    them too: the same surface as from the file `layla check --repair --out` writes — not the
    one the mis-paired waypoints (demoCurved's −45° ply, columns sorted on their own) shape."""
    from cli.common import resolve_laminate
    from cli.main import main
    from layla_planner.placement import resolve_stacking

    src = resolve_laminate("demoCurved")
    fixed = tmp_path / "fixed.txt"
    assert main(["check", str(src), "--repair", "--out", str(fixed)]) in (0, 1)
    idx, idx_fixed = index_laminate(src), index_laminate(fixed)
    mode = resolve_stacking(idx, CELL, "auto").mode
    as_repaired = laminate_mold(idx, CELL, mode, repair=True)
    from_fixed = laminate_mold(idx_fixed, CELL, mode)
    as_given = laminate_mold(idx, CELL, mode)
    pts = np.concatenate([idx.read(e).points[:, :2] for e in idx.entries])
    xy = pts[::7]
    h = {
        name: m.surface_of(2).height(xy)
        for name, m in (("repaired", as_repaired), ("fixed", from_fixed), ("given", as_given))
    }
    assert np.abs(h["repaired"] - h["fixed"]).max() < 1e-9
    assert np.abs(h["repaired"] - h["given"]).max() > 0.05e-3  # the repair really moves the mold


def test_the_lifts_beyond_the_waypoints_are_said_and_a_mesh_that_reaches_further_covers_them(tmp_path):
    """A reconstructed surface knows the mold only where the file's waypoints are: the approach
    and lift of a course that ends at the part's edge run beyond them (there the clearance is the
    fit's linear continuation's), and the plan says how far. A mesh reaching past the part
    covers them. The area travels with the course to a planner (MoldData) and to workers."""
    import pickle

    from layla_planner.messages import MoldData

    mold = Mold("saddle")
    xys = courses_xy(0.0)
    idx = index_laminate(write_laminate(tmp_path / "s.txt", mold, xys))
    m = laminate_mold(idx, CELL)
    surf = m.surface
    assert surf.covered(xys[4]).all()  # every waypoint is in the area
    assert not surf.covered(np.array([[0.3 + 0.14 + 0.06, 0.2], [-0.2, -0.2]])).any()  # 60 mm past a course end
    res = plan_course(idx.read(1, 5), CELL, ROBOT, mold=m)
    assert res.trajectory.info.lift_beyond_data > 0.05
    sent = MoldData.of(m, 1).to_mold(1)
    assert sent is not None and np.array_equal(sent.surface.cover, surf.cover)
    assert sent.surface.cover_lo == surf.cover_lo and MoldData.of(m, 1).problem() == ""
    assert np.array_equal(pickle.loads(pickle.dumps(surf)).cover, surf.cover)
    assert plan_course(idx.read(1, 5), CELL, ROBOT, mold=sent).trajectory.info.lift_beyond_data == pytest.approx(
        res.trajectory.info.lift_beyond_data
    )
    meshed = laminate_mold(idx, CELL, mesh=write_stl(tmp_path / "s.stl", mold))
    assert plan_course(idx.read(1, 5), CELL, ROBOT, mold=meshed).trajectory.info.lift_beyond_data == 0.0


def _true_lifts(res, mold: Mold):
    """FK heights (m) above the TRUE surface of a course's lifts beyond its extensions (where the
    tool rises), at their ends, and of its extensions (the roller on the mold past the waypoints)."""
    m = measure(res, mold, np.zeros((2, 2)))
    s, L, ext = res.tick_s, res.path.length, CELL.process.extension_length
    h = m["height"]
    lift = (s < -ext) | (s > L + ext)
    extension = ((s < 0) & (s >= -ext)) | ((s > L) & (s <= L + ext))
    return h[lift], min(h[0], h[-1]), h[extension]


@pytest.mark.parametrize("name,angle", [("wavy", 0.0), ("bowl", 35.0), ("ridge", 0.0)])
@pytest.mark.parametrize("six", [False, True], ids=["terraced", "six-column"])
def test_lifts_beyond_the_data_rise_clear_of_the_true_mold(tmp_path, name, angle, six):
    """No mesh: the outer courses' approaches and lifts run beyond the waypoints, where the surface
    is only the fit's continuation (a six-column course's, the curve's own). There the tool rises
    by an allowance for a mold that bends up as sharply as the course does anywhere, and ends at
    least ``process.lift_height`` above the TRUE surface — before, these lifts ended 3.8–6.7 mm
    (wavy), 4.9–5.1 mm (bowl) inside it, a six-column wavy one 4.0 mm. The deposit is untouched:
    its ends stay on their waypoints, at the speed its geometry allows."""
    mold = Mold(name)
    xys = courses_xy(angle)
    idx = index_laminate(write_laminate(tmp_path / f"{name}.txt", mold, xys, normals=six, terraces=not six))
    m = laminate_mold(idx, CELL)
    for k in (0, 8):
        res = plan_course(idx.read(1, k + 1), CELL, ROBOT, mold=m)
        info = res.trajectory.info
        assert info.lift_beyond_data > 0.03 and info.lift_allowance > 5e-3, f"{name} course {k + 1}: {info}"
        lift, at_end, extension = _true_lifts(res, mold)
        label = f"{name} {'six-column' if six else 'terraced'} course {k + 1}"
        assert at_end >= CELL.process.lift_height, f"{label}: the lift ends {at_end * 1e3:.1f} mm above the true mold"
        # the roller's extension stays on the fit's surface within the waypoints' reach: where a
        # reconstruction from terraced heights is wrong at the data's edge (a bowl's by 2.4 mm),
        # so is it; the lift only rises from there
        assert extension.min() >= (-2.7e-3 if not six else -1.0e-3), (
            f"{label}: the roller {-extension.min() * 1e3:.1f} mm in the true mold on its extension"
        )
        assert lift.min() >= min(extension.min(), 0.0) - 0.3e-3, (
            f"{label}: the lift is {-lift.min() * 1e3:.1f} mm in the true mold"
        )
        meas = measure(res, mold, xys[k])
        assert meas["start"] <= 0.5e-3 and meas["end"] <= 0.5e-3
        assert meas["speed"] >= 0.9 * min(CELL.process.laydown_speed, deposit_only_limit(res)), label


@pytest.mark.parametrize("name,angle", [("ridge", 90.0), ("ridge", 35.0), ("wavy", 90.0), ("bowl", 0.0)])
def test_six_column_normals_are_followed_within_a_degree(tmp_path, name, angle):
    """Six-column files carry the mold's normals: the roller follows them within 1° on the whole
    deposit — across a ridge's 80 mm crest, where the fit rounds the curve's heights by up to
    0.15 mm (the roller was made ⊥ the curve's tangent: 1.86°), and at a wavy course's ends
    (the normals' own fit was smoothed to its stiffest by a guard meant for curves: 1.5°)."""
    mold = Mold(name)
    xys = courses_xy(angle, n=3)
    idx = index_laminate(write_laminate(tmp_path / "n.txt", mold, xys, normals=True, terraces=False))
    m = laminate_mold(idx, CELL)
    res = plan_course(idx.read(1, 2), CELL, ROBOT, mold=m)
    assert res.trajectory.info.normals_source == "file"
    assert_on_mold(res, mold, xys[1], f"six-column {name} {angle}°", true_clearance=False)


def test_a_mold_concave_along_the_course_tighter_than_the_roller_is_refused_naming_where(tmp_path):
    """A trough of radius 27 mm across the course (given as a mesh), tighter than the 30 mm
    roller: refused as 'mold too concave for the roller', naming the waypoint and its line near
    the trough's bottom and the arc length — not 'at sample 0' (the place is an arc length, no
    4 ms sample), and with a radius near the trough's."""
    import trimesh

    from layla_planner.pathsearch import Failure, PlanningError

    R, x0 = 0.027, 0.4
    xs = np.linspace(0.2, 0.6, 401)
    half = 0.8 * R

    def f(x):
        u = np.clip(np.abs(x - x0), 0.0, half)
        z = R - np.sqrt(R * R - u * u)
        return np.where(np.abs(x - x0) <= half, z, z + (np.abs(x - x0) - half) * half / np.sqrt(R * R - half * half))

    ys = np.linspace(0.0, 0.3, 31)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    V = np.column_stack((X.ravel(), Y.ravel(), f(X.ravel())))
    n = len(ys)
    F = []
    for i in range(len(xs) - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1
            F += [(a, b, c), (a, c, d)]
    trimesh.Trimesh(V, np.array(F), process=False).export(tmp_path / "trough.stl")
    x = np.linspace(0.3, 0.5, 101)
    pts = np.column_stack((x, np.full_like(x, 0.15), f(x)))
    lam = tmp_path / "trough.txt"
    lam.write_text("Layer 1\nCourse 1\n" + "\n".join(" ".join(repr(float(v)) for v in p) for p in pts) + "\n")
    ix = index_laminate(lam)
    mold = laminate_mold(ix, CELL, mesh=str(tmp_path / "trough.stl"))
    with pytest.raises(PlanningError) as err:
        plan_course(ix.read(1, 1), CELL, ROBOT, mold=mold)
    e = err.value
    assert e.kind is Failure.MOLD and e.reason == "mold too concave for the roller" and e.index is None
    assert "at sample" not in str(e)
    k = int(np.argmin(np.abs(x - x0)))
    got = int(str(e).split("near waypoint ")[1].split(" ")[0])
    assert abs(got - k) <= 5, str(e)
    assert f"(line {got + 3} of {lam})" in str(e) and "at arc length" in str(e)
    radius = float(str(e).split("at a radius of ")[1].split(" mm")[0])
    assert 15.0 <= radius < 30.0  # the fitted surface rounds the kinks where the trough meets its flanks


def test_six_column_courses_on_a_mesh_are_laid_on_it_and_their_normals_compared(tmp_path):
    """With a mold mesh, a six-column course is laid on the mesh as a three-column one is: the
    mesh knows the mold past the course, where the lifts go (the file's curve continued on its
    own ran a wavy mold's lifts 4.0–6.4 mm into the true surface, unchecked, with 10.5 mm said).
    The file's normals are compared with the mesh's: a file whose normals are 3° off says so."""
    mold = Mold("wavy")
    xys = courses_xy(0.0, n=3)
    f = write_laminate(tmp_path / "w.txt", mold, xys, normals=True, terraces=False)
    idx = index_laminate(f)
    m = laminate_mold(idx, CELL, mesh=write_stl(tmp_path / "w.stl", mold))
    res = plan_course(idx.read(1, 2), CELL, ROBOT, mold=m)
    info = res.trajectory.info
    assert info.normals_source == "mesh" and not any("normals differ" in w for w in info.warnings)
    assert_on_mold(res, mold, xys[1], "six-column wavy on its mesh")  # lifts against the true surface
    # the same course with its normals tipped 3° about the course's direction
    c = idx.read(1, 2)
    a = np.radians(3.0)
    rot = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])
    tipped = msgspec.structs.replace(c, normals=c.normals @ rot.T)
    warn = [w for w in plan_course(tipped, CELL, ROBOT, mold=m).trajectory.info.warnings if "normals differ" in w]
    assert len(warn) == 1 and "3.0°" in warn[0] and "line" in warn[0], warn


def test_layla_plan_says_the_lift_allowance_and_the_uncertain_normals(tmp_path, capsys):
    """The plan report and summary.json say how much higher the lifts run beyond the data and where
    the roller's normal is uncertain at an end at the data's edge (a bowl's outer course)."""
    import json

    from cli.main import main

    mold = Mold("bowl")
    f = write_laminate(tmp_path / "bowl.txt", mold, courses_xy(0.0))
    out = tmp_path / "out"
    assert main(["plan", str(f), "--layer", "1", "--course", "1,5", "--out", str(out), "-j", "1"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "Lifts: on 2 planned courses" in text and "by an allowance for a mold that bends up" in text
    assert "Normals: on 2 planned courses the roller may tilt more than 1°" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["totals"]["lift_allowance_max"] > 5e-3 and summary["totals"]["edge_tilt_over_1deg"] == 2
    c1 = next(c for c in summary["courses"] if c["course"] == 1)
    assert c1["lift_allowance"] > 5e-3 and c1["edge_tilt"] > np.radians(1.0)
    # a figure and the report's line, not a warning on (nearly) every course
    assert not any(w.startswith("normals uncertain:") for w in c1["warnings"])


def test_a_mold_mesh_not_under_the_courses_is_refused_naming_the_course_and_line(tmp_path):
    """A mesh in another frame or of another part: moved 2 m aside, half off the courses, 0.3 m
    above them or 50 mm below — the courses had been laid on the fit's continuation, or at their
    waypoints with the mesh ignored ("waypoint heights corrected by up to 0.00 mm"), and the
    collision check measured against a surface the mold is not. Each is refused, naming the
    mesh, the course and its file line or the lowest layer, and the distance; the plate in its
    place is taken (the demo's courses, flat at z = 0 in the laminate frame)."""
    import subprocess
    import sys
    from pathlib import Path

    import trimesh

    from layla_planner.surface import SurfaceError

    demo = Path(__file__).resolve().parents[1] / "layla_planner" / "data" / "laminates" / "demo.txt"
    idx = index_laminate(demo)

    def plate(name: str, dx: float = 0.0, dz: float = 0.0) -> Path:
        m = trimesh.creation.box(extents=(0.6, 0.6, 0.05))
        m.apply_translation((0.12 + dx, 0.28, -0.025 + dz))
        m.export(tmp_path / name)
        return tmp_path / name

    mold = laminate_mold(idx, CELL, "ply", mesh=plate("ok.stl"))
    assert mold.source == "mesh" and abs(mold.offset(1)) < 1e-6
    first = idx.entries[0]
    for name, dx, dz, words in (
        ("aside.stl", 2.0, 0.0, ["L1 C6", f"demo.txt:{first.first_line})", "100% of its waypoints", "laminate frame"]),
        ("half.stl", 0.3, 0.0, ["L1 C6", "runs outside the area the mesh covers"]),
        ("up.stl", 0.0, 0.3, ["layer 1, the lowest, lie 300 mm below the mesh's surface"]),
        ("down.stl", 0.0, -0.05, ["layer 1, the lowest, lie 50 mm above the mesh's surface"]),
    ):
        with pytest.raises(SurfaceError) as e:
            laminate_mold(idx, CELL, "ply", mesh=plate(name, dx, dz))
        assert f"mold mesh {name}" in str(e.value) and all(w in str(e.value) for w in words), str(e.value)
    # as the user meets it: `layla plan` stops with that message, nothing planned
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "cli",
            "plan",
            str(demo),
            "--mold",
            str(tmp_path / "up.stl"),
            "-o",
            str(tmp_path / "out"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode != 0 and "lie 300 mm below the mesh's surface" in r.stderr, r.stderr
    assert not list((tmp_path / "out").glob("*.csv"))


def test_six_column_normals_tilted_off_a_flat_mold_are_said_and_the_roller_stays_normal_to_it(tmp_path):
    """Every waypoint of the file at z = 0 (a flat mold, its normal certain) but the sixth
    columns tilted 30°: the roller had been laid 30° off the plate, silently. Now the course is
    laid on the mold — the tool's z along the plate's normal at every 4 ms deposit sample, by FK —
    and the plan says the file's normals differ, with the waypoint's line; normals on the plate
    (0 0 1) are taken as given, without a word."""
    from pathlib import Path

    from layla_planner.kinematics import fk_tcp
    from layla_planner.placement import course_as_laid

    demo = (Path(__file__).resolve().parents[1] / "layla_planner" / "data" / "laminates" / "demo.txt").read_text()

    def six(normal: str) -> Path:
        rows = [
            ln + " " + normal if len(ln.split()) == 3 and ln[:1] in "-0123456789." else ln for ln in demo.splitlines()
        ]
        f = tmp_path / f"six_{normal.replace(' ', '_')}.txt"
        f.write_text("\n".join(rows) + "\n")
        return f

    lam = np.linalg.inv(CELL.laminate_matrix())
    for normal, said in (("0.5 0 0.866025", True), ("0 0 1", False)):
        idx = index_laminate(six(normal))
        mold = laminate_mold(idx, CELL, "ply")
        assert mold.source == "flat"
        course = course_as_laid(idx, 1, 6, CELL)
        tr = plan_course(course, CELL, ROBOT, mold=mold).trajectory
        warned = [w for w in tr.info.warnings if "differ from the flat mold's by up to 30.0°" in w]
        assert bool(warned) == said, tr.info.warnings
        if said:
            assert f"line {course.lines[0]} of" in warned[0] and "laid on the mold" in warned[0]
        q = tr.q_array()[np.asarray(tr.phase_array()) == DEPOSIT]
        z = np.array([(lam @ fk_tcp(ROBOT, qk, CELL.tcp_matrix()))[:3, 2] for qk in q[::10]])
        tilt = np.degrees(np.arccos(np.clip(-z[:, 2], -1.0, 1.0)))
        assert tilt.max() < 0.05, tilt.max()
