"""`layla plan`: CSV output, directory output with summary.json, error handling and exit status.

Runs the command in-process (``cli.main.main``) and as a subprocess (``python -m cli``), on the
shipped samples and on small temporary laminates.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cli.common import resolve_laminate
from cli.main import main
from layla_planner.cell import load_cell
from layla_planner.laminate import index_laminate
from layla_planner.planner import plan_course
from layla_planner.kinematics import fk
from layla_planner.trajectory import CSV_HEADER, TrajectoryInfo
from layla_planner.trajectory import read_csv as read_trajectory_csv

from oracle import fd_usage

ROOT = Path(__file__).resolve().parents[1]
INFO_FIELDS = set(TrajectoryInfo.__struct_fields__)


def run_cli(*args: str, cwd: Path | None = None, env: dict | None = None, module: str = "cli"):
    """``python -m cli <args>`` → CompletedProcess (text)."""
    full_env = {**os.environ, "LAYLA_DEBUG": "", **(env or {})}
    full_env.pop("COLUMNS", None)
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        cwd=cwd or ROOT,
        env=full_env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


def check_trajectory_csv(path: Path, n_expected: int | None = None) -> dict[str, np.ndarray]:
    header, body = read_csv(path)
    assert tuple(header) == CSV_HEADER == ("t", "phase", "a1", "a2", "a3", "a4", "a5", "a6", "laser")
    if n_expected is not None:
        assert len(body) == n_expected
    t = np.array([float(r[0]) for r in body])
    phase = np.array([r[1] for r in body])
    q = np.array([[float(x) for x in r[2:8]] for r in body])
    laser = np.array([float(r[8]) for r in body])
    assert t[0] == 0.0
    np.testing.assert_allclose(np.diff(t), 0.004, atol=1e-9)
    assert set(phase) == {"approach", "deposit", "retract"}
    # phases in order: approach…, deposit…, retract…
    code = np.select([phase == "approach", phase == "deposit"], [0, 1], 2)
    assert np.all(np.diff(code) >= 0)
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(laser))
    assert np.all((laser >= 0.0) & (laser <= 1.0 + 1e-12))
    assert np.all(laser[phase != "deposit"] == 0.0)
    assert np.all(laser[phase == "deposit"] > 0.0)
    return {"t": t, "phase": phase, "q": q, "laser": laser}


@pytest.fixture(scope="module")
def simple_points() -> np.ndarray:
    ix = index_laminate(resolve_laminate("simplePath"))
    return np.asarray(ix.read(ix.entries[0]).points)


def write_laminate(path: Path, courses: dict[int, np.ndarray], layer: int = 1) -> Path:
    lines = [f"Layer {layer}"]
    for number, pts in courses.items():
        lines += ["", f"Course {number}"] + [" ".join(repr(float(v)) for v in p) for p in pts]
    path.write_text("\n".join(lines) + "\n")
    return path


# --------------------------------------------------------------------------------------------
def test_help_and_version(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "LayLa" in out and "fiber placement" in out
    assert "plan" in out and "4 ms joint trajectories" in out
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.startswith("layla ")
    assert main(["plan", "--help"]) == 0
    out = capsys.readouterr().out
    assert "shipped" in out and "simplePath" in out and "--jobs" in out
    assert main([]) == 2


def test_single_course_csv(tmp_path, capsys):
    out = tmp_path / "simple.csv"
    assert main(["plan", "simplePath", "--out", str(out)]) == 0
    report = capsys.readouterr().out
    assert "L1 C1" in report and "Planned 1 of 1 course" in report and "A6" in report
    # the same course planned through the API gives the same trajectory, at full precision
    ix = index_laminate(resolve_laminate("simplePath.txt"))
    traj = plan_course(ix.read(1, 1), load_cell(None)).trajectory
    data = check_trajectory_csv(out, traj.n)
    assert np.array_equal(data["q"], traj.q_array())
    assert np.array_equal(data["laser"], traj.laser_array())
    assert f"{traj.info.length * 1e3:.1f}" in report  # course length in mm


def test_single_course_subprocess_sample_by_name(tmp_path):
    (tmp_path / "sub").mkdir()  # --out never makes directories (tests/test_cli_out.py)
    out = tmp_path / "sub" / "l1c5.csv"
    r = run_cli(
        "plan", "ExampleAndreFlat", "--layer", "1", "--course", "5", "--speed", "0.15", "--out", str(out), cwd=tmp_path
    )
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    assert "L1 C5" in r.stdout and "0.150" in r.stdout and "Planned 1 of 1" in r.stdout
    check_trajectory_csv(out)


def test_layer_to_directory(tmp_path, capsys):
    out = tmp_path / "plans"
    code = main(["plan", "ExampleAndreFlat.txt", "--layer", "2", "--out", str(out)])
    report = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    courses = index_laminate(resolve_laminate("ExampleAndreFlat")).courses(2)
    rows = summary["courses"]
    assert [(c["layer"], c["course"]) for c in rows] == [(2, c) for c in courses]
    ok = [c for c in rows if c["status"] == "ok"]
    failed = [c for c in rows if c["status"] == "failed"]
    assert len(ok) + len(failed) == len(courses) == summary["totals"]["requested"]
    assert summary["totals"]["planned"] == len(ok) and summary["totals"]["failed"] == len(failed)
    assert code == (0 if not failed else 1)
    assert summary["requested_speed"] == 0.1 and summary["cell"] == "cell1"
    csvs = sorted(p.name for p in out.glob("*.csv"))
    assert csvs == sorted(f"L2_C{c['course']}.csv" for c in ok)
    for c in ok:
        assert INFO_FIELDS <= set(c) and c["file"] == f"L2_C{c['course']}.csv"
        check_trajectory_csv(out / c["file"], c["ticks"])
    for c in failed:
        assert c["reason"] and c["failure"] and "file" not in c
        assert c["failure"] in report
    assert f"Planned {len(ok)} of {len(courses)} courses" in report


def test_parallel_jobs_match_serial(tmp_path):
    serial, parallel = tmp_path / "serial", tmp_path / "parallel"
    sel = ["ExampleAndreFlat", "--layer", "1", "--course", "3-6", "-q"]
    r1 = run_cli("plan", *sel, "--out", str(serial))
    r2 = run_cli("plan", *sel, "--out", str(parallel), "--jobs", "2", module="cli.main")
    assert r1.returncode == r2.returncode == 0, r1.stderr + r2.stderr
    s1 = json.loads((serial / "summary.json").read_text())
    s2 = json.loads((parallel / "summary.json").read_text())
    assert s2["totals"]["jobs"] == 2
    assert [c["course"] for c in s1["courses"]] == [c["course"] for c in s2["courses"]] == [3, 4, 5, 6]
    for c in (3, 4, 5, 6):
        assert (serial / f"L1_C{c}.csv").read_bytes() == (parallel / f"L1_C{c}.csv").read_bytes()


def test_parallel_jobs_curved_mold_from_a_worker(tmp_path):
    """With workers the stacking and the mold are worked out in one of them (the command does
    not import SciPy): the same surface, the same trajectories as planned by the command alone;
    a mold mesh the worker cannot read is refused before any course, exit 2."""
    serial, parallel = tmp_path / "serial", tmp_path / "parallel"
    sel = ["complexPath", "--course", "2-4", "-q"]
    r1 = run_cli("plan", *sel, "--out", str(serial))
    r2 = run_cli("plan", *sel, "--out", str(parallel), "--jobs", "2", module="cli.main")
    assert r1.returncode == r2.returncode == 0, r1.stderr + r2.stderr
    s1 = json.loads((serial / "summary.json").read_text())
    s2 = json.loads((parallel / "summary.json").read_text())
    assert s1["mold"] == s2["mold"] and s2["mold"]["source"] == "reconstructed"
    assert s1["placement"] == s2["placement"]
    for c in (2, 3, 4):
        assert (serial / f"L1_C{c}.csv").read_bytes() == (parallel / f"L1_C{c}.csv").read_bytes()
    bad = tmp_path / "bad.stl"
    bad.write_text("not a mesh\n")
    r = run_cli("plan", *sel, "--mold", str(bad), "--out", str(tmp_path / "bad"), "--jobs", "2", module="cli.main")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip() == f"layla: error: {bad}: no triangles in the mold mesh"
    assert not (tmp_path / "bad" / "summary.json").exists()


def test_malformed_laminate_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("Layer 1\nCourse 1\n0.0 0.0 0.0\n0.1 abc 0.0\n0.2 0.0 0.0\n")
    r = run_cli("plan", str(bad))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and "Traceback" not in r.stdout
    line = r.stderr.strip()
    assert line.startswith("layla: error: ") and str(bad) in line and ":4:" in line and "abc" in line
    assert main(["plan", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bad.txt:4: non-numeric value 'abc'" in err
    # LAYLA_DEBUG=1 brings the traceback back
    r = run_cli("plan", str(bad), env={"LAYLA_DEBUG": "1"})
    assert r.returncode != 0 and "Traceback" in r.stderr and "LaminateError" in r.stderr


def test_missing_layer_and_course_exit_2(capsys):
    assert main(["plan", "ExampleAndreFlat", "--layer", "9"]) == 2
    err = capsys.readouterr().err
    assert "layer 9 not found" in err and "layers: 1 (34 courses), 2 (34 courses), 3" in err
    assert "Traceback" not in err
    assert main(["plan", "ExampleAndreFlat", "--layer", "1", "--course", "99"]) == 2
    err = capsys.readouterr().err
    assert "course 99 not found in layer 1" in err and "1–34" in err


def test_usage_and_input_errors_exit_2(tmp_path, capsys):
    cases = [
        (["plan", "no-such-laminate"], "no-such-laminate: no such file"),
        (["plan", "simplePath", "--cell", str(tmp_path / "missing.toml")], "missing.toml"),
        (["plan", "simplePath", "--speed", "5"], "not in (0, 2)"),
        (["plan", "simplePath", "--speed", "100"], "did you mean 100mm/s (0.1 m/s)?"),
        (["plan", "simplePath", "--speed", "fast"], "expected a speed (m/s, mm/s"),
        (["plan", "simplePath", "--max-deviation", "500"], "500 mm is not a plausible deviation"),
        (["plan", "ExampleAndreFlat", "--layer", "1", "--out", str(tmp_path / "x.csv")], "must be a directory"),
    ]
    bad_cell = tmp_path / "cell.toml"
    bad_cell.write_text('[robot]\nacc_max = "fast"\n')
    cases.append((["plan", "simplePath", "--cell", str(bad_cell)], "robot.acc_max"))
    for argv, text in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert text in err and "Traceback" not in err, (argv, err)
    assert not (tmp_path / "x.csv").exists()


def test_failing_course_exit_1(tmp_path, simple_points):
    # course 2 is simplePath moved 5 m away: out of the robot's reach whatever the planner does
    lam = write_laminate(tmp_path / "two.txt", {1: simple_points, 2: simple_points + [5.0, 0.0, 0.0]})
    out = tmp_path / "plans"
    out.mkdir()
    (out / "L1_C2.csv").write_text("stale\n")  # a CSV of an earlier run of the failing course
    r = run_cli("plan", str(lam), "--out", str(out))
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr
    summary = json.loads((out / "summary.json").read_text())
    by_course = {c["course"]: c for c in summary["courses"]}
    assert by_course[1]["status"] == "ok" and by_course[2]["status"] == "failed"
    reason = by_course[2]["reason"]
    assert reason and reason in " ".join(r.stdout.split())  # full reason printed (maybe wrapped)
    assert "FAILED" in r.stdout and "Planned 1 of 2 courses (1 failed)" in r.stdout
    assert (out / "L1_C1.csv").is_file() and not (out / "L1_C2.csv").exists()
    assert "[1/2]" in r.stderr and "[2/2]" in r.stderr  # plain progress lines, not a terminal

    # the single failing course: exit 1, reason in the report, no CSV
    single = tmp_path / "c2.csv"
    r = run_cli("plan", str(lam), "--layer", "1", "--course", "2", "--out", str(single))
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert by_course[2]["failure"] in r.stdout and "Planned 0 of 1 course" in r.stdout
    assert not single.exists()


def test_planner_bug_is_a_failed_course_not_a_crash(tmp_path, capsys, monkeypatch):
    import layla_planner.planner as planner

    real = planner.plan_course

    def flaky(course, *args, **kwargs):
        if course.course == 2:
            raise RuntimeError("boom")
        return real(course, *args, **kwargs)

    monkeypatch.setattr(planner, "plan_course", flaky)
    out = tmp_path / "plans"
    assert main(["plan", "ExampleAndreFlat", "--layer", "1", "--course", "1-3", "--out", str(out)]) == 1
    captured = capsys.readouterr()
    assert "internal error" in captured.out and "RuntimeError: boom" in captured.out
    assert "bug in LayLa" in captured.err
    summary = json.loads((out / "summary.json").read_text())
    assert [c["status"] for c in summary["courses"]] == ["ok", "failed", "ok"]
    assert "RuntimeError" in summary["courses"][1]["traceback"]


def test_numpy_scalars_in_trajectory_info(tmp_path, capsys):
    # ExampleRik2 layer 5 courses 69 and 76 once had their laydown speed cut by the 4 ms check,
    # which left a numpy.float64 in TrajectoryInfo.laydown_speed (msgspec cannot encode it
    # without a hook); on their reconstructed mold, with C³ joins, both now plan at 0.1 m/s. Both
    # plan, and what the summary says about them is what the written CSV does.
    out = tmp_path / "rik"
    code = main(["plan", "ExampleRik2", "--layer", "5", "--course", "69", "76", "--out", str(out)])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert [(c["course"], c["status"]) for c in summary["courses"]] == [(69, "ok"), (76, "ok")]
    cell = load_cell(None)
    robot = cell.robot_model()
    lims = np.stack([robot.vel_max, robot.acc_max, robot.jerk_max])
    for c in summary["courses"]:
        assert type(c["laydown_speed"]) is float and c["requested_speed"] == 0.1
        assert c["laydown_speed"] <= 0.1
        d = read_trajectory_csv(out / f"L5_C{c['course']}.csv")
        q = d["q"]
        # the speed said is the speed laid: FK chord speed of the deposit ticks
        T = np.linalg.inv(cell.laminate_matrix()) @ fk(robot, q) @ cell.tcp_matrix()
        dep = np.asarray(d["phase"]) == "deposit"
        chord = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)[dep[1:] & dep[:-1]] / 0.004
        assert np.abs(chord - c["laydown_speed"]).max() < 1e-6 * c["laydown_speed"]
        # the peaks said are the peaks of the file (oracle: rest before and after), all < 100 %,
        # and within the limits
        r = fd_usage(
            np.concatenate((q, np.repeat(q[-1:], 3, axis=0))), 0.004, *lims, history=np.repeat(q[:1], 3, axis=0)
        )
        pct = 100 * r.peak / lims
        for i, key in enumerate(("peak_vel_pct", "peak_acc_pct", "peak_jerk_pct")):
            np.testing.assert_allclose(c[key], pct[i], rtol=1e-9, atol=1e-9)
        assert r.within(0.0) and max(c["peak_jerk_pct"]) < 100.0


@pytest.mark.parametrize(
    "typed, si",
    [("0.1", 0.1), ("0.1m/s", 0.1), ("100mm/s", 0.1), ("100 mm/s", 0.1), ("6m/min", 0.1), ("0.12M/S", 0.12)],
)
def test_speeds_are_read_with_their_units(typed, si):
    from cli.common import laydown_speed

    assert laydown_speed(typed) == pytest.approx(si, rel=1e-12)


@pytest.mark.parametrize("typed, mm", [("0.3", 0.3), ("0.3mm", 0.3), ("300um", 0.3), ("0.0003m", 0.3)])
def test_deviations_are_read_with_their_units(typed, mm):
    from cli.common import positive_mm

    assert positive_mm(typed) == pytest.approx(mm, rel=1e-12)


def test_plan_at_a_speed_typed_in_mm_per_s(tmp_path, capsys):
    """`--speed 150mm/s` plans at 0.15 m/s, as `--speed 0.15` does."""
    out = tmp_path / "l1c5.csv"
    assert (
        main(["plan", "ExampleAndreFlat", "--layer", "1", "--course", "5", "--speed", "150mm/s", "--out", str(out)])
        == 0
    )
    text = capsys.readouterr().out
    assert "L1 C5" in text and "0.150" in text
    check_trajectory_csv(out)


@pytest.mark.parametrize(
    "argv, usage",
    [
        (["plan", "simplePath", "--bogus"], "usage: layla plan"),
        (["cell", "init", "--bogus"], "usage: layla cell init"),
        (["--bogus"], "usage: layla [-h]"),
    ],
)
def test_an_unknown_option_gets_the_subcommands_usage(argv, usage, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(usage) and "unrecognized arguments: --bogus" in err, err
