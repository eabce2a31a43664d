"""`layla demo`: its fixed cell name, the cell file it writes, and refusing to share a name.

The full emulated demo runs in test_report.py (its output checked there: the attach commands)."""

from __future__ import annotations

import os
import socket

import msgspec

from cli.demo_cmd import DEMO_CELL
from layla_tools.processes import cell_running, write_cell
from cli.main import build_parser, main
from layla_planner import bus
from layla_planner.cell import default_cell, load_cell


def test_fixed_name_by_default():
    args = build_parser().parse_args(["demo"])
    assert args.name == DEMO_CELL == "layla-demo"
    assert build_parser().parse_args(["demo", "--name", "other"]).name == "other"


def test_cell_file_is_the_reference_cell_on_loopback(tmp_path):
    f = tmp_path / "cell.toml"
    write_cell(f, "layla-demo", 49999, tmp_path / 'rec "x"', tmp_path / "q.sqlite")
    cell = load_cell(f)
    d = default_cell()
    assert cell == msgspec.structs.replace(
        d,
        name="layla-demo",
        records_dir=str(tmp_path / 'rec "x"'),
        queue_db=str(tmp_path / "q.sqlite"),
        rsi=msgspec.structs.replace(d.rsi, listen_host="127.0.0.1", listen_port=49999),
    )
    text = f.read_text()
    assert f"layla cell show --cell {f}" in text
    # only what differs from the defaults: a test or a user may append a table
    assert [ln for ln in text.splitlines() if ln.startswith("[")] == ["[rsi]"]
    f.write_text(text + '\n[commands]\nafter_failed_job = "pause"\n')
    assert load_cell(f).commands.after_failed_job == "pause"


def test_refuses_a_name_already_running(tmp_path, capsys):
    """A daemon of that name on this machine (its rendezvous port listening): no second demo,
    whose commands would go to the running one's daemon."""
    # a name whose rendezvous port nothing on this machine listens on (the port follows from the
    # name: another cell, a benchmark beside the suite, can hold the first one tried)
    name = next(n for k in range(50) if not cell_running(n := f"demo-test-{os.getpid()}-{k}"))
    host, port = bus.rendezvous_endpoints(name)["daemon"].removeprefix("tcp/").rsplit(":", 1)
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, int(port)))
        s.listen()
        assert cell_running(name)
        assert main(["demo", "--name", name, "--dir", str(tmp_path / "d")]) == 2
    assert f"a cell named {name!r} is already running on this machine" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()  # nothing started, nothing written
    assert not cell_running(name)


def test_the_curved_courses_are_laid_on_the_mold_and_one_is_repaired():
    """What the demo enqueues after the flat laminate: a course on the curved mold reconstructed
    from its file, and a −45° course whose columns the export sorted on their own, repaired as
    `layla enqueue --repair` asks (without it the planner refuses it, naming the defect)."""
    from layla_tools.client import course_data
    from cli.demo_cmd import CURVED, curved_items
    from layla_planner.messages import PlanReply, PlanRequest
    from layla_planner.service import PlannerService
    from layla_planner.trajectory import decode

    cell = default_cell()
    svc = PlannerService(cell)

    def plan(item):
        req = PlanRequest(
            job_id=1,
            source=item.source,
            layer=item.layer,
            course=item.course,
            points=item.points,
            normals=item.normals,
            lines=item.lines,
            mold=item.mold,
            repair=item.repair,
        )
        return bus.unpack(svc.handle(bus.pack(req)), PlanReply)

    items = course_data(curved_items(), cell, repair=True)
    assert [(i.layer, i.course) for i in items] == list(CURVED[1])
    infos = []
    for item in items:
        reply = plan(item)
        assert reply.ok, reply.error
        infos.append(decode(reply.trajectory).info)
    assert [i.normals_source for i in infos] == ["reconstructed", "reconstructed"]
    assert infos[0].height_correction > 0.5e-3  # the file's terraced heights came from the mold
    assert infos[0].repairs == [] and "columns sorted independently" in infos[1].repairs[0]
    assert "runs at -45°" in infos[1].repairs[0]
    refused = plan(course_data(curved_items(), cell)[1])
    assert not refused.ok and "--repair would fix it" in refused.error
