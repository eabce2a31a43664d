"""`layla cell init|show|schema` and the one cell-file lookup every command uses.

Lookup order: --cell, $LAYLA_CELL, ./cell.toml, /etc/layla/cell.toml, built-in. The commands are
run in-process (``cli.main.main``); the planner process as a real subprocess to see its log.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import pytest

from cli.cell_cmd import init_text
from cli.main import main
from layla_planner import cell as cellmod
from layla_planner.cell import (
    CellConfig,
    ConfigError,
    default_cell,
    field_docs,
    find_cell_file,
    load_cell,
    shipped_cell_path,
)

ROOT = Path(__file__).resolve().parents[1]


def _structs(cls=CellConfig):
    """Every Struct type reachable from ``cls`` (the tables of the cell file)."""
    out = [cls]
    for f in msgspec.structs.fields(cls):
        t = f.type
        if isinstance(t, type) and issubclass(t, msgspec.Struct):
            out += [s for s in _structs(t) if s not in out]
    return out


def _keys(d: dict, prefix=""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _keys(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


@pytest.fixture
def no_cell_env(monkeypatch, tmp_path):
    """No $LAYLA_CELL, a current directory without cell.toml, and no system file."""
    monkeypatch.delenv("LAYLA_CELL", raising=False)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(cellmod, "SYSTEM_CELL_FILE", tmp_path / "etc-layla" / "cell.toml")
    return tmp_path


# --------------------------------------------------------------------------------------------
# cell init
# --------------------------------------------------------------------------------------------
def test_every_key_documented():
    """Each key of the file has a docstring (they become the comments of `cell init`); a table
    (Struct-valued key) has its class docstring instead."""
    missing = [
        f"{s.__name__}.{f}"
        for s in _structs()
        for f in s.__struct_fields__
        if f not in field_docs(s) and not isinstance(getattr(s(), f), msgspec.Struct)
    ]
    assert not missing, f"undocumented cell keys: {missing}"
    assert all(s.__doc__ for s in _structs())
    assert field_docs(cellmod.ProcessConfig)["laydown_speed"].startswith("Requested constant TCP speed")


def test_init_writes_every_key_with_its_default_and_comment(no_cell_env, capsys):
    path = no_cell_env / "cell.toml"
    assert main(["cell", "init"]) == 0
    assert "wrote cell.toml" in capsys.readouterr().err
    text = path.read_text()
    assert load_cell(path) == default_cell()  # what it says is exactly the default
    lines = text.splitlines()
    defaults = msgspec.to_builtins(default_cell())
    # every key with a value is there; every None-default key is there commented out
    set_keys = {k for k, v in _keys(defaults) if v is not None}
    for s in _structs():
        for f in s.__struct_fields__:
            v = getattr(s(), f)
            if isinstance(v, msgspec.Struct):
                continue
            pat = rf"^{re.escape(f)} = " if v is not None else rf"^# {re.escape(f)} =\s+\(not set\)"
            assert any(re.match(pat, ln) for ln in lines), f"{s.__name__}.{f} not in the file"
    assert len(set_keys) == sum(1 for ln in lines if re.match(r"^\w+ = ", ln))
    # the comment right above a key is (the last line of) its docstring, in each table
    where, table = {}, ""
    for i, ln in enumerate(lines):
        if m := re.match(r"^\[(\w+)\]$", ln):
            table = m.group(1)
        elif m := re.match(r"^#? ?(\w+) =", ln):
            where[(table, m.group(1))] = i
    tables = [("", default_cell())] + [
        (f, getattr(default_cell(), f))
        for f in CellConfig.__struct_fields__
        if isinstance(getattr(default_cell(), f), msgspec.Struct)
    ]
    for table, obj in tables:
        for f, doc in field_docs(type(obj)).items():
            if not isinstance(getattr(obj, f), msgspec.Struct):
                assert lines[where[(table, f)] - 1] == "# " + doc.splitlines()[-1].rstrip(), (table, f)
    # tables carry their class docstring
    assert "[rsi]\n# RSI link to the robot controller." in text


def test_init_refuses_to_overwrite_and_names(no_cell_env, capsys):
    path = no_cell_env / "my.toml"
    path.write_text("name = 'mine'\n")
    assert main(["cell", "init", str(path)]) == 2
    assert "exists; not overwritten (--force" in capsys.readouterr().err
    assert path.read_text() == "name = 'mine'\n"
    assert main(["cell", "init", str(path), "--force", "--name", "press-2"]) == 0
    assert load_cell(path) == msgspec.structs.replace(default_cell(), name="press-2")
    assert main(["cell", "init", "-"]) == 0
    assert capsys.readouterr().out == init_text()
    assert main(["cell", "init", "-", "--name", "bad/name"]) == 2
    assert "--name 'bad/name'" in capsys.readouterr().err
    assert main(["cell", "init", str(no_cell_env / "nodir" / "c.toml")]) == 2
    assert "no such directory" in capsys.readouterr().err


def test_shipped_reference_cell_is_what_init_writes():
    """The package ships ``data/cells/reference.toml`` (pyproject package-data): the same text."""
    assert shipped_cell_path().read_text() == init_text(), (
        "regenerate it: layla cell init --force layla_planner/data/cells/reference.toml"
    )
    assert '"data/cells/*.toml"' in (ROOT / "pyproject.toml").read_text()


# --------------------------------------------------------------------------------------------
# lookup order
# --------------------------------------------------------------------------------------------
def test_lookup_order(no_cell_env, monkeypatch):
    tmp = no_cell_env
    system = tmp / "etc-layla" / "cell.toml"
    explicit, envf = tmp / "explicit.toml", tmp / "env.toml"
    for p, name in ((explicit, "explicit"), (envf, "env"), (tmp / "cell.toml", "local"), (system, "system")):
        p.parent.mkdir(exist_ok=True)
        p.write_text(f'name = "{name}"\n')
    env = {"LAYLA_CELL": str(envf)}

    def name(src):
        return load_cell(src.path).name

    src = find_cell_file(explicit, env=env, cwd=tmp, system=system)
    assert (name(src), src.origin) == ("explicit", "--cell")
    src = find_cell_file(None, env=env, cwd=tmp, system=system)
    assert (name(src), src.origin) == ("env", "$LAYLA_CELL")
    src = find_cell_file(None, env={}, cwd=tmp, system=system)
    assert (name(src), src.origin) == ("local", "./cell.toml")
    (tmp / "cell.toml").unlink()
    src = find_cell_file(None, env={}, cwd=tmp, system=system)
    assert (name(src), src.origin) == ("system", str(system))
    system.unlink()
    src = find_cell_file(None, env={}, cwd=tmp, system=system)
    assert src.path is None and src.origin == "built-in" and "built-in" in src.describe()
    # a file the user named is not skipped because it is missing: loading says so
    src = find_cell_file(None, env={"LAYLA_CELL": str(tmp / "gone.toml")}, cwd=tmp, system=system)
    with pytest.raises(ConfigError, match="gone.toml: cell configuration file not found"):
        load_cell(src.path)


@pytest.mark.parametrize(
    "argv",
    [
        ["plan", "simplePath", "--out", "x.csv"],
        ["check", "simplePath"],
        ["status", "--once"],
        ["queue"],
        ["pause"],
        ["resume"],
        ["abort"],
        ["cancel", "1"],
        ["reset", "estop"],
        ["enqueue", "simplePath"],
        ["krl", "export", "--out", "krl"],
        ["krl", "check", "krl"],
        ["rsi", "listen", "--duration", "0.1"],
        ["view", "simplePath"],
        ["daemon"],
        ["planner"],
        ["cell", "show"],
    ],
)
def test_every_command_uses_the_lookup(argv, no_cell_env, monkeypatch, capsys):
    """$LAYLA_CELL naming a bad file: each command refuses with that file's error (so it used it)."""
    bad = no_cell_env / "bad-cell.toml"
    bad.write_text("[process]\nlaydown_speed = 7.0\n")
    monkeypatch.setenv("LAYLA_CELL", str(bad))
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"{bad}: `process.laydown_speed` = 7.0 m/s" in err, err


def test_client_commands_say_which_cell(no_cell_env, capsys):
    """Not told --cell, a command says on stderr which cell it uses; told, it does not repeat it."""
    (no_cell_env / "cell.toml").write_text('name = "local"\n')
    assert main(["plan", "simplePath", "--out", "a.csv"]) == 0
    err = capsys.readouterr().err
    assert f"layla: cell 'local': {no_cell_env / 'cell.toml'} (from ./cell.toml)" in err
    assert main(["plan", "simplePath", "--out", "b.csv", "--cell", "cell.toml"]) == 0
    assert "layla: cell" not in capsys.readouterr().err
    (no_cell_env / "cell.toml").unlink()  # the built-in cell: the plain default, not repeated
    assert main(["plan", "simplePath", "--out", "c.csv"]) == 0
    assert "layla: cell" not in capsys.readouterr().err


def test_planner_process_logs_its_cell(tmp_path):
    """The long-running processes log which cell file they use, even when told with --cell."""
    (tmp_path / "cell.toml").write_text(f'name = "logtest{os.getpid()}"\n')
    env = {**os.environ, "PYTHONPATH": str(ROOT), "LAYLA_DEBUG": ""}
    env.pop("LAYLA_CELL", None)
    p = subprocess.Popen(
        [sys.executable, "-m", "cli", "planner"],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        line, t_end = "", time.monotonic() + 60
        while time.monotonic() < t_end:
            line = p.stdout.readline()
            if not line or "layla.cell" in line:
                break
    finally:
        p.terminate()
        p.wait(10)
    assert f"cell 'logtest{os.getpid()}': {tmp_path / 'cell.toml'} (from ./cell.toml)" in line, line


# --------------------------------------------------------------------------------------------
# cell show, cell schema
# --------------------------------------------------------------------------------------------
def test_show_marks_changes_and_round_trips(no_cell_env, capsys, monkeypatch):
    f = no_cell_env / "c.toml"
    f.write_text(
        'name = "press-2"\n[rsi]\nlisten_port = 50000\naxiscorr_deg = 5.0\n[zenoh]\nconnect = ["tcp/10.0.0.5:7447"]\n'
    )
    monkeypatch.setenv("LAYLA_CELL", str(f))
    assert main(["cell", "show"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"# cell 'press-2': {f} (from $LAYLA_CELL)\n")
    assert 'name = "press-2" # default: "cell1"' in out
    assert "listen_port = 50000 # default: 49152" in out
    assert "axiscorr_deg = 5.0 # default: not set" in out
    assert 'connect = ["tcp/10.0.0.5:7447"] # default: []' in out
    assert "laydown_speed = 0.1\n" in out  # unchanged: no mark
    assert len(re.findall("# default:", out)) == 4
    (no_cell_env / "shown.toml").write_text(out)
    assert load_cell(no_cell_env / "shown.toml") == load_cell(f)


def test_show_built_in(no_cell_env, capsys):
    assert main(["cell", "show"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("# cell 'cell1': built-in reference cell")
    assert "# default:" not in out


def test_schema(capsys):
    assert main(["cell", "schema"]) == 0
    schema = json.loads(capsys.readouterr().out)
    defs = schema["$defs"]
    assert schema["$ref"] == "#/$defs/CellConfig"
    for s in _structs():
        d = defs[s.__name__]
        assert d["additionalProperties"] is False
        assert set(d["properties"]) == set(s.__struct_fields__)
    assert defs["ProcessConfig"]["properties"]["laydown_speed"]["default"] == 0.1
    assert "m/s" in defs["ProcessConfig"]["properties"]["laydown_speed"]["description"]
    assert defs["RsiConfig"]["properties"]["listen_port"]["type"] == "integer"
