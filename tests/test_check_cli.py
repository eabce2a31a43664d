"""`layla plan --repair` on the thesis laminate, and `layla check`: exit codes, JSON, repaired file."""

from __future__ import annotations

import json

import pytest

from cli.common import resolve_laminate
from cli.main import main
from layla_planner.laminate import index_laminate


def test_plan_andre_flat_with_and_without_repair(tmp_path, capsys):
    out = tmp_path / "plain"
    code = main(["plan", "ExampleAndreFlat", "--quiet", "--jobs", "2", "--out", str(out)])
    text = capsys.readouterr().out
    rows = json.loads((out / "summary.json").read_text())["courses"]
    failed = [r for r in rows if r["status"] != "ok"]
    assert code == 1
    assert {(r["layer"]) for r in failed} == {2, 4} and len(failed) == 63
    assert all(r["failure"] == "export defect: columns sorted independently" for r in failed)
    assert all(r["kind"] == "export defect" for r in failed)
    assert all("--repair would fix it" in r["reason"] and "max-deviation" not in r["reason"] for r in failed)
    assert "Planned 63 of 126" in text

    out = tmp_path / "repaired"
    png = tmp_path / "plan-gaps.png"
    code = main(
        ["plan", "ExampleAndreFlat", "--repair", "--quiet", "--jobs", "2", "--out", str(out), "--plot", str(png)]
    )
    text = capsys.readouterr().out
    doc = json.loads((out / "summary.json").read_text())
    assert doc["options"]["repair"] is True
    assert doc["totals"]["planned"] == 126 and code == 0, [
        r.get("reason") for r in doc["courses"] if r["status"] != "ok"
    ]
    for r in doc["courses"]:
        sorted_fix = [x for x in r["repairs"] if x.startswith("columns sorted independently")]
        assert bool(sorted_fix) == (r["layer"] in (2, 4)), (r["layer"], r["course"], r["repairs"])
    assert "Planned 126 of 126" in text and "Repaired (" in text
    assert len(list(out.glob("L*_C*.csv"))) == 126
    # gaps of the planned courses against the design, per layer (measured: ≤ 0.33 mm, rms 0.08 mm)
    gaps = {g["layer"]: g for g in doc["gaps"]}
    assert set(gaps) == {1, 2, 3, 4} and "Neighbouring courses" in text
    for g in gaps.values():
        assert g["pairs"] >= 28 and 0.0 < abs(g["change_max"]) < 0.5e-3 and 0.0 < g["change_rms"] < 0.15e-3
        assert g["where"]["courses"][1] == g["where"]["courses"][0] + 1
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert not any("_centerlines" in r for r in doc["courses"])


def _check(capsys, *argv) -> tuple[int, str]:
    code = main(["check", *argv])
    return code, capsys.readouterr().out


def test_check_clean_file_exit_0(capsys):
    code, out = _check(capsys, "simplePath")
    assert code == 0 and "No defects in 1 courses" in out


def test_check_json_names_defects_with_lines(capsys):
    code, out = _check(capsys, "ExampleAndreFlat", "--json", "--no-reach")
    assert code == 1
    doc = json.loads(out)
    ix = index_laminate(resolve_laminate("ExampleAndreFlat"))
    assert doc["totals"]["courses"] == 126 and doc["totals"]["blocking"] == 63 and doc["totals"]["repairable"] >= 63
    by = {(c["layer"], c["course"]): c for c in doc["courses"]}
    for e in ix.entries:
        c = by[(e.layer, e.course)]
        sorted_ = [d for d in c["defects"] if d["kind"] == "columns_sorted"]
        assert bool(sorted_) == (e.layer in (2, 4))
        if sorted_:
            assert sorted_[0]["line"] == e.first_line and sorted_[0]["certain"] and sorted_[0]["blocking"]
        assert c["steering_radius"] is None or c["steering_radius"] >= 0.19
        assert c["reach"] == "not checked"
    layers = {s["layer"]: s for s in doc["layers"]}
    assert set(layers) == {1, 2, 3, 4}
    for s in layers.values():  # measured: spacing 20.8/22.1 mm, change ≤ 0.33 mm, rms 0.08 mm
        assert 0.015 < s["spacing_median"] < 0.03
        assert abs(s["change_max"]) < 0.5e-3 and s["change_rms"] < 0.15e-3 and s["stations"] > 1000


def test_check_repair_out_round_trip(tmp_path, capsys):
    fixed = tmp_path / "andre_fixed.txt"
    png = tmp_path / "gaps.png"
    code, out = _check(capsys, "ExampleAndreFlat", "--no-reach", "--repair", "--out", str(fixed), "--plot", str(png))
    assert code == 0, out  # nothing left in the written file
    assert "0 defect(s) left" in out and png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    src = index_laminate(resolve_laminate("ExampleAndreFlat"))
    ix = index_laminate(fixed)
    assert [(e.layer, e.course) for e in ix.entries] == [(e.layer, e.course) for e in src.entries]
    # layer 1 untouched except near-duplicates; floats at full precision (bit for bit)
    import numpy as np

    a, b = src.read(1, 2).points, ix.read(1, 2).points
    assert np.array_equal(a, b)
    # the repaired layer-2 course is the (x[n-1-i], y[i]) pairing, exactly
    p = src.read(2, 10).points
    q = ix.read(2, 10).points
    assert np.array_equal(q[:, 0], p[::-1, 0]) and np.array_equal(q[:, 1], p[:, 1])
    code, out = _check(capsys, str(fixed), "--no-reach")
    assert code == 0 and "No defects in 126 courses" in out


def test_check_usage_errors(tmp_path, capsys):
    assert main(["check", "ExampleAndreFlat", "--repair"]) == 2
    assert "--out" in capsys.readouterr().err
    assert main(["check", str(tmp_path / "missing.txt")]) == 2
    capsys.readouterr()


def test_check_reach_and_short_course(tmp_path, capsys):
    """A course far outside the robot's reach, and a 0.77 mm stub, named as such."""
    f = tmp_path / "part.txt"
    f.write_text(
        "Layer 1\nCourse 1\n0.1 0.1 0\n0.2 0.12 0\n0.3 0.14 0\n0.4 0.16 0\n"
        "Course 2\n3.1 0.1 0\n3.2 0.12 0\n3.3 0.14 0\n3.4 0.16 0\n"
        "Course 3\n0.1 0.3 0\n0.10077 0.3 0\n"
    )
    code, out = _check(capsys, str(f), "--json")
    doc = json.loads(out)
    assert code == 1
    c1, c2, c3 = doc["courses"]
    assert c1["reach"] == "ok" and not c1["defects"]
    assert c2["reach"].startswith("unreachable") and "out of reach" in c2["reach"]
    assert c3["defects"][0]["kind"] == "short_course" and c3["defects"][0]["line"] == 13
    assert c3["reach"] == "not checked" and doc["totals"]["unreachable"] == 1


def test_write_laminate_round_trip_bit_for_bit(tmp_path):
    """Six-column courses, odd layer numbers, a headerless single course: read back exactly
    (normals to round-off: the reader normalises them)."""
    import numpy as np

    from layla_planner.laminate import write_laminate
    from synthetic import as_course
    import msgspec

    rng = np.random.default_rng(5)
    pts = rng.uniform(0, 0.5, (7, 3))
    nrm = rng.normal(size=(7, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    a = msgspec.structs.replace(as_course(pts, layer=5, course=12), normals=nrm)
    b = as_course(rng.uniform(0, 0.5, (3, 3)), layer=7, course=1)
    f = tmp_path / "six.txt"
    write_laminate(f, [a, b])
    ix = index_laminate(f)
    assert [(e.layer, e.course, e.columns) for e in ix.entries] == [(5, 12, 6), (7, 1, 3)]
    assert np.array_equal(ix.read(5, 12).points, pts)
    np.testing.assert_allclose(ix.read(5, 12).normals, nrm, rtol=0, atol=1e-15)  # re-normalised on reading
    assert np.array_equal(ix.read(7, 1).points, b.points)
    g = tmp_path / "one.txt"
    write_laminate(g, [b], headers=False)
    ix = index_laminate(g)
    assert ix.entries[0].header_line == 0 and np.array_equal(ix.read(1, 1).points, b.points)
    with pytest.raises(ValueError):
        write_laminate(g, [a, b], headers=False)


def test_check_counts_the_layers_of_blocked_courses(tmp_path, capsys):
    """The headline counts the file's layers, also when no layer has two courses laid (no gap
    table): two short courses in layer 3 are '2 courses in 1 layer(s)'."""
    f = tmp_path / "stubs.txt"
    f.write_text("Layer 3\nCourse 1\n0.1 0.1 0\n0.105 0.1 0\nCourse 2\n0.1 0.2 0\n0.105 0.2 0\n")
    code, out = _check(capsys, str(f), "--no-reach")
    assert code == 1
    assert "2 courses in 1 layer(s)" in out, out
