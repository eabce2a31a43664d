"""Imports point one way (docs/architecture.md): a test that fails when one runs backwards.

Every ``import`` in the library packages — at module level or inside a function, absolute or
relative — is read from the source (AST) and its top-level package compared with the rule.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

#: What each package may import of LayLa's own packages (besides itself).
ALLOWED: dict[str, set[str]] = {
    "layla_kuka": {"layla_planner"},  # the robot model: its axis names
    "layla_planner": set(),
    "layla_daemon": {"layla_planner", "layla_kuka"},
    "rsi_emulator": {"layla_planner", "layla_kuka"},
    "layla_tools": {"layla_planner", "layla_kuka", "layla_daemon", "rsi_emulator"},
    "cli": {"layla_planner", "layla_kuka", "layla_daemon", "layla_tools", "rsi_emulator"},
}
OURS = set(ALLOWED)


def imports_of(path: Path, package: str) -> list[tuple[int, str]]:
    """(line, imported top-level package) for every import of one of ours in ``path``."""
    rel = path.relative_to(REPO / package).with_suffix("")
    here = [package, *rel.parts[:-1]]  # the package the module sits in
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - (node.level - 1)]
                names = [".".join(base + ([node.module] if node.module else []))]
            else:
                names = [node.module or ""]
        else:
            continue
        out += [(node.lineno, n.split(".")[0]) for n in names if n.split(".")[0] in OURS]
    return out


def violations(package: str) -> list[str]:
    bad = []
    for path in sorted((REPO / package).rglob("*.py")):
        for line, target in imports_of(path, package):
            if target != package and target not in ALLOWED[package]:
                bad.append(f"{path.relative_to(REPO)}:{line} imports {target}")
    return bad


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_imports_point_one_way(package):
    assert violations(package) == []


def test_the_rule_sees_a_backward_import(tmp_path, monkeypatch):
    """The checker itself: a planner module importing the daemon is reported, with its line."""
    pkg = tmp_path / "layla_planner"
    pkg.mkdir()
    (pkg / "bad.py").write_text("import numpy\n\ndef f():\n    from layla_daemon.loop import RsiEndpoint\n")
    (pkg / "sub").mkdir()
    (pkg / "sub" / "rel.py").write_text("from ..cell import CellConfig\n")
    monkeypatch.setattr(__import__(__name__), "REPO", tmp_path)
    assert violations("layla_planner") == ["layla_planner/bad.py:4 imports layla_daemon"]


def _modules_importing(top: str) -> list[str]:
    """Library modules (not tests) that import the third-party package ``top``."""
    found = []
    for package in sorted(OURS):
        for path in sorted((REPO / package).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                names = (
                    [a.name for a in node.names]
                    if isinstance(node, ast.Import)
                    else [node.module or ""]
                    if isinstance(node, ast.ImportFrom) and not node.level
                    else []
                )
                if any(n.split(".")[0] == top for n in names):
                    found.append(str(path.relative_to(REPO)))
                    break
    return found


def test_ruckig_is_used_through_one_module():
    """Every ruckig call goes through ``layla_planner.jerk_profile`` (one error mapping, one sampler)."""
    assert _modules_importing("ruckig") == ["layla_planner/jerk_profile.py"]
