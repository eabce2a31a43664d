"""`layla abort` starts fast and still does what it says: the command line builds the parser of
the named command only, imports only what the verb needs, and links to the daemon alone.

Timing itself is the benchmark's business (benchmarks/abort_latency.py); these tests check what
the time depends on, and that the fast path stops a course and says whether it did.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

from cli import main as climain
from layla_daemon.auth import ensure_token, token_path
from layla_planner.cell import load_cell
from layla_tools.localcell import Cell

REPO = Path(__file__).resolve().parents[1]


def _commands(parser: argparse.ArgumentParser) -> list[str]:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return list(sub.choices)


def test_the_command_table_names_what_each_module_registers():
    assert _commands(climain.build_parser()) == list(climain.COMMANDS)  # the order of `layla --help`
    for module in climain.COMMAND_MODULES:
        mine = [c for c, m in climain.COMMANDS.items() if m == module]
        assert _commands(climain.build_parser([module])) == mine, module


def test_only_the_named_commands_module_is_built():
    cm = climain.command_modules
    assert cm(["abort", "--cell", "c.toml"]) == ["cli.client_cmd"]
    assert cm(["cell", "init", "x.toml"]) == ["cli.cell_cmd"]
    assert cm(["--version"]) is None and cm([]) is None and cm(["-h"]) is None
    assert cm(["abortt"]) is None  # argparse's "invalid choice" lists every command
    assert cm(["--", "abort"]) is None


def test_unknown_and_misspelt_commands_still_list_every_command(capsys):
    assert climain.main(["abortt"]) == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'abortt'" in err and "'plan'" in err and "'abort'" in err and "'view'" in err
    assert climain.main(["abort", "--bogus"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: layla abort") and "unrecognized arguments: --bogus" in err


def _cell_without_daemon(tmp: Path) -> Path:
    name = f"t{os.getpid()}nodaemon"
    f = tmp / "cell.toml"
    f.write_text(f'name = "{name}"\nqueue_db = "{tmp / "queue.sqlite"}"\nrecords_dir = "{tmp / "records"}"\n')
    ensure_token(token_path(load_cell(f)))
    return f


def test_abort_imports_only_what_the_verb_needs(tmp_path):
    """The whole `layla abort` (here against no daemon: it says so and fails) without another
    command's module, numpy, rich, the process helpers, logging or OpenSSL's hashlib."""
    cell = _cell_without_daemon(tmp_path)
    script = textwrap.dedent("""
        import json, sys
        from cli.main import main
        rc = main(["abort", "--cell", sys.argv[1], "--timeout", "0.3"])
        print(json.dumps({"rc": rc, "modules": sorted(sys.modules)}))
    """)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    r = subprocess.run([sys.executable, "-c", script, str(cell)], capture_output=True, text=True, env=env, cwd=REPO)
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["rc"] == 1
    assert "no daemon of cell" in r.stderr and "is the daemon running?" in r.stderr, r.stderr
    mods = set(out["modules"])
    assert {m for m in mods if m.startswith("cli.")} <= {"cli.main", "cli.common", "cli.client_cmd"}
    heavy = {"numpy", "scipy", "pinocchio", "rich", "textual", "layla_tools.processes", "concurrent.futures"}
    heavy |= {"argcomplete"}  # completion only when the shell asks for it
    assert not heavy & mods, heavy & mods
    assert not {"logging", "hashlib", "socket", "secrets"} & mods, {"logging", "hashlib", "socket", "secrets"} & mods


def _layla(cell_file: Path, *argv: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run(
        [sys.executable, "-m", "cli", *argv, "--cell", str(cell_file)],
        capture_output=True,
        text=True,
        env=env,
        cwd=REPO,
        timeout=60,
    )


def test_layla_abort_from_the_shell_stops_the_course_and_says_so(tmp_path):
    """The fast path end to end: the daemon's answer is what the CLI prints, the course is
    interrupted mid-deposit; a wrong token is refused and the CLI says it did not work."""
    with Cell(tmp_path) as c:
        c.start_all()
        c.wait_for(lambda: c.status().rsi.connected, 30, "the robot")
        (jid,) = c.enqueue([(3, 7)])
        c.resume()
        c.wait_deposit()
        r = _layla(c.cell_file, "abort")
        assert r.returncode == 0, r.stderr
        assert r.stdout.strip() == f"stopping along the course (laser off), job {jid}", r.stdout
        job = c.wait_final([jid], 30)[jid]
        assert job.state == "interrupted" and job.interrupted_at_s < 0.5
        assert c.status().paused
        r = _layla(c.cell_file, "abort")  # nothing moving: said so, still done
        assert r.returncode == 0 and r.stdout.strip() == "stopped (the robot was at rest or about to be)"
        token = token_path(c.cell)
        good = token.read_text()
        token.write_text("0" * 64 + "\n")
        try:
            r = _layla(c.cell_file, "abort")
        finally:
            token.write_text(good)
        assert r.returncode == 1 and "wrong operator token" in r.stderr, (r.stdout, r.stderr)


def _complete(line: str, tmp: Path) -> list[str]:
    """The candidates argcomplete's bash hook would get for the command line ``line``."""
    out = tmp / "candidates"
    env = dict(
        os.environ,
        PYTHONPATH=str(REPO),
        _ARGCOMPLETE="1",
        _ARGCOMPLETE_SHELL="bash",
        COMP_LINE=line,
        COMP_POINT=str(len(line)),
        _ARGCOMPLETE_STDOUT_FILENAME=str(out),
    )
    r = subprocess.run([sys.executable, "-m", "cli"], capture_output=True, text=True, env=env, cwd=tmp, timeout=60)
    assert r.returncode == 0, r.stderr
    return sorted(c.strip() for c in out.read_text().split("\x0b") if c.strip())


def test_tab_completes_commands_options_and_choices(tmp_path):
    assert _complete("layla ab", tmp_path) == ["abort"]
    assert _complete("layla c", tmp_path) == ["cancel", "cell", "check", "completion"]
    assert "--cell" in _complete("layla abort --", tmp_path) and "--timeout" in _complete("layla abort --", tmp_path)
    assert _complete("layla completion b", tmp_path) == ["bash"]
    assert {"bash", "fish", "powershell", "tcsh", "zsh"} <= set(_complete("layla completion ", tmp_path))
    assert {"init", "schema", "show"} <= set(_complete("layla cell ", tmp_path))


def test_completion_prints_the_shell_hook(capsys):
    assert climain.main(["completion", "bash"]) == 0
    code = capsys.readouterr().out
    assert "complete " in code and "layla" in code and "_ARGCOMPLETE" in code
    assert climain.main(["completion", "zsh"]) == 0
    assert capsys.readouterr().out.startswith("#compdef layla")
