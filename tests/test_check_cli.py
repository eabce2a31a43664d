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
    assert all("--repair would fix it" in r["reason"] and "max-deviation" not in r["reason"] for r in failed)
    assert "Planned 63 of 126" in text

    out = tmp_path / "repaired"
    code = main(["plan", "ExampleAndreFlat", "--repair", "--quiet", "--jobs", "2", "--out", str(out)])
    text = capsys.readouterr().out
    doc = json.loads((out / "summary.json").read_text())
    assert doc["options"]["repair"] is True
    assert doc["totals"]["planned"] == 126 and code == 0, [r.get("reason") for r in doc["courses"] if r["status"] != "ok"]
    for r in doc["courses"]:
        sorted_fix = [x for x in r["repairs"] if x.startswith("columns sorted independently")]
        assert bool(sorted_fix) == (r["layer"] in (2, 4)), (r["layer"], r["course"], r["repairs"])
    assert "Planned 126 of 126" in text and "Repaired (" in text
    assert len(list(out.glob("L*_C*.csv"))) == 126
