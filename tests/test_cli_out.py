"""Every output option of `layla` names what is missing instead of making directories nobody
asked for: a file goes into a directory that exists; an output directory is made, but only
itself. Said before any work (planning, laying, exporting) starts."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from cli.main import main


def _cases(missing):
    return [
        ["plan", "simplePath", "--out", str(missing / "x.csv")],
        ["plan", "ExampleAndreFlat", "--layer", "1", "--out", str(missing / "plans") + os.sep],
        ["plan", "ExampleAndreFlat", "--layer", "1", "--out", str(missing / "plans")],
        ["plan", "simplePath", "--sequence", "--out", str(missing / "seq.json")],
        ["check", "ExampleAndreFlat", "--repair", "--out", str(missing / "fixed.txt")],
        ["report", str(missing.parent), "--out", str(missing / "report")],
        ["krl", "export", "--out", str(missing / "krl")],
        ["demo", "--name", f"t{os.getpid()}outcheck", "--dir", str(missing / "demo")],
    ]


@pytest.mark.parametrize("k", range(len(_cases(Path("x")))))
def test_an_output_in_a_missing_directory_is_refused_and_nothing_is_made(k, tmp_path, capsys):
    missing = tmp_path / "nonexistent" / "dir"
    argv = _cases(missing)[k]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"the directory {missing} does not exist" in err, err
    assert "create it first" in err
    assert list(tmp_path.iterdir()) == []  # not even tmp_path/nonexistent


def test_a_file_in_the_way_of_the_directory_is_named(tmp_path, capsys):
    (tmp_path / "plans").write_text("not a directory\n")
    assert main(["krl", "export", "--out", str(tmp_path / "plans")]) == 2
    assert f"--out {tmp_path / 'plans'}: exists and is not a directory" in capsys.readouterr().err
    assert main(["plan", "simplePath", "--out", str(tmp_path / "plans" / "x.csv")]) == 2
    assert f"the directory {tmp_path / 'plans'} is not a directory" in capsys.readouterr().err


def test_an_output_directory_is_made_but_only_itself(tmp_path, capsys):
    assert main(["krl", "export", "--emulator", "--out", str(tmp_path / "krl")]) == 0
    assert (tmp_path / "krl").is_dir() and any((tmp_path / "krl").iterdir())
    assert main(["plan", "simplePath", "--quiet", "--out", str(tmp_path / "one.csv")]) == 0
    assert (tmp_path / "one.csv").stat().st_size > 0 and sorted(p.name for p in tmp_path.iterdir()) == [
        "krl",
        "one.csv",
    ]
