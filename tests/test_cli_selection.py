"""One course-selection grammar for every command that selects courses.

``--layer`` and ``--course`` take ``5``, ``1-4`` or ``1,3,7-9``, may be repeated, and add up in
the order given (duplicates dropped); ``--course`` also takes several specs after one flag.
Commands: plan, enqueue, view, report (and demo's --layer)."""

from __future__ import annotations

import json

import pytest

from cli.client_cmd import expand
from cli.main import build_parser, main
from layla_planner.laminate import LaminateError

#: command → arguments it needs besides the selection.
COMMANDS = {
    "plan": ["demo"],
    "enqueue": ["demo"],
    "view": ["demo"],
    "report": ["somewhere"],
}


def parse(cmd: str, *sel: str):
    return build_parser().parse_args([cmd, *COMMANDS[cmd], *sel])


@pytest.mark.parametrize("cmd", sorted(COMMANDS))
def test_same_grammar_everywhere(cmd):
    a = parse(cmd, "--layer", "1,3", "--course", "1-3,7")
    assert (a.layer, a.course) == ([1, 3], [1, 2, 3, 7])
    a = parse(cmd, "--layer", "3", "--layer", "1", "--course", "6", "7", "8", "--course", "2-3,6")
    assert (a.layer, a.course) == ([3, 1], [6, 7, 8, 2, 3])  # order kept, duplicates dropped
    a = parse(cmd)
    assert (a.layer, a.course) == (None, None)
    # a file after --layer is not taken for a layer
    a = build_parser().parse_args([cmd, "--layer", "1-3", *COMMANDS[cmd]])
    assert a.layer == [1, 2, 3]
    assert {"plan": lambda: a.file, "view": lambda: a.file, "enqueue": lambda: a.files, "report": lambda: a.runs}[
        cmd
    ]() in ("demo", ["demo"], ["somewhere"])


def test_demo_layers():
    assert build_parser().parse_args(["demo", "--layer", "1,3"]).layer == [1, 3]
    assert build_parser().parse_args(["demo", "--layer", "3", "--layer", "1-2"]).layer == [3, 1, 2]


@pytest.mark.parametrize("cmd", sorted(COMMANDS))
@pytest.mark.parametrize(
    "bad, says",
    [
        ("3:5", "(a LAYER:COURSE pair? say --layer 3 --course 5)"),
        ("5-2", "bad course range '5-2'"),
        ("x", "expected numbers like 5, 1-4 or 1,3,7-9; got 'x'"),
    ],
)
def test_bad_selection_is_a_usage_error_saying_why(cmd, bad, says, capsys):
    assert main([cmd, *COMMANDS[cmd], "--course", bad]) == 2
    err = capsys.readouterr().err
    assert f"usage: layla {cmd}" in err and says in err, err
    assert main([cmd, *COMMANDS[cmd], "--layer", bad]) == 2
    assert says in capsys.readouterr().err


def test_plan_selects_layers_and_courses(tmp_path):
    out = tmp_path / "p"
    assert main(["plan", "demo", "--layer", "3", "--course", "5,7", "--out", str(out), "-q"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert [(c["layer"], c["course"]) for c in summary["courses"]] == [(3, 5), (3, 7)]


def test_enqueue_selection_is_the_laminate_selection():
    """What `layla enqueue` would send (the specs it builds before talking to the daemon)."""

    def keys(layers, courses):
        return [(s.layer, s.course) for s in expand(["demo"], layers, courses, False)]

    assert keys([3, 1], [7, 6]) == [(3, 7), (3, 6), (1, 7), (1, 6)]  # in the order given
    assert keys(None, [8, 5]) == [(1, 8), (3, 5)]  # of any layer that has them
    with pytest.raises(LaminateError, match="course 9 not found in any layer"):
        keys(None, [9])
    with pytest.raises(LaminateError):
        keys([1, 3], [8])  # course 8 is in layer 1 only
