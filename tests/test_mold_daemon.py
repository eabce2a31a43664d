"""The daemon path lays a course on the mold `layla plan` would use.

`layla enqueue` (the client) reads the whole laminate and sends, with each course, the mold of
its layer as `layla plan` builds it (:func:`layla_planner.surface.laminate_mold`): the
reconstructed height field itself, or — when the cell file names a mold mesh — only the mesh's
digest, the planner process reading its own cell's mesh. Checked here: the planner process
plans exactly what `layla plan` plans, refuses a mesh it does not have, repairs on request; and
end to end (planner, daemon, emulator over UDP) the robot received a curved three-column course
with the roller along the TRUE surface normal and the TCP on the true surface (FK of the
commands in the emulator's tick log).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import msgspec
import numpy as np
import pytest

from analytic_molds import CELL, ROBOT, Mold, courses_xy, tool_on_mold, write_laminate, write_stl
from layla_tools.client import course_data
from layla_tools.localcell import Cell
from layla_planner import bus
from layla_planner.cell import MoldConfig
from layla_planner.laminate import index_laminate
from layla_planner.messages import CourseSpec, PlanReply, PlanRequest
from layla_planner.placement import course_as_laid, resolve_stacking
from layla_planner.planner import PlanOptions, plan_course
from layla_planner.service import PlannerService
from layla_planner.surface import laminate_mold
from layla_planner.trajectory import decode
from robot_view import robot_log

ANDRE = Path(str(resources.files("layla_planner") / "data" / "laminates" / "ExampleAndreFlat.txt"))


def _request(item, job_id: int = 1) -> PlanRequest:
    """The PlanRequest the daemon makes of a queued CourseData."""
    return PlanRequest(
        job_id=job_id,
        source=item.source,
        layer=item.layer,
        course=item.course,
        reversed=item.reversed,
        points=item.points,
        normals=item.normals,
        lines=item.lines,
        mold=item.mold,
        repair=item.repair,
    )


def _plan_via_service(svc: PlannerService, item) -> PlanReply:
    return bus.unpack(svc.handle(bus.pack(_request(item))), PlanReply)


def _as_layla_plan(path, layer: int, course: int, cell, mesh=None, repair: bool = False):
    """What `layla plan FILE --layer L --course C` plans (stacking auto, the file's mold)."""
    idx = index_laminate(path)
    stacking = resolve_stacking(idx, cell, "auto")
    mold = laminate_mold(idx, cell, stacking.mode, mesh=mesh, repair=repair)
    return plan_course(
        course_as_laid(idx, layer, course, cell, stacking=stacking), cell, ROBOT, PlanOptions(repair=repair), mold=mold
    ).trajectory


def test_planner_process_plans_on_the_reconstructed_mold_of_the_whole_file(tmp_path):
    mold = Mold("cylinder")
    f = write_laminate(tmp_path / "cyl.txt", mold, courses_xy(35.0))
    (item,) = course_data([CourseSpec(source=str(f), layer=1, course=5)], CELL)
    assert item.mold.source == "reconstructed" and item.mold.coef and not item.mold.mesh
    reply = _plan_via_service(PlannerService(CELL), item)
    assert reply.ok, reply.error
    traj = decode(reply.trajectory)
    assert traj.info.normals_source == "reconstructed" and traj.info.height_correction > 0.0
    # one code path: exactly what `layla plan` plans for that course
    assert np.array_equal(traj.q_array(), _as_layla_plan(f, 1, 5, CELL).q_array())
    # on the true surface (the end-to-end test below judges what the robot received)
    _, tilt, height = tool_on_mold(traj.q_array()[traj.phase_array() == 1], mold)
    assert np.median(tilt) < 0.5 and np.abs(height).max() < 0.5e-3


def test_planner_process_uses_its_own_cells_mesh_and_refuses_another(tmp_path):
    mold = Mold("cylinder")
    f = write_laminate(tmp_path / "cyl.txt", mold, courses_xy(35.0))
    stl = write_stl(tmp_path / "cyl.stl", mold)
    cell = msgspec.structs.replace(CELL, mold=MoldConfig(mesh=str(stl)))
    (item,) = course_data([CourseSpec(source=str(f), layer=1, course=1)], cell)
    assert item.mold.source == "mesh" and not item.mold.coef and len(item.mold.mesh) == 32
    svc = PlannerService(cell)
    reply = _plan_via_service(svc, item)
    assert reply.ok, reply.error
    traj = decode(reply.trajectory)
    assert traj.info.normals_source == "mesh"
    assert np.array_equal(traj.q_array(), _as_layla_plan(f, 1, 1, cell, mesh=stl).q_array())
    # a course fitted to another mesh, or to no mesh, is not laid on this one
    other = msgspec.structs.replace(item, mold=msgspec.structs.replace(item.mold, mesh="0" * 32))
    reply = _plan_via_service(svc, other)
    assert not reply.ok and "another mold mesh than this cell's cyl.stl" in reply.error
    (plain,) = course_data([CourseSpec(source=str(f), layer=1, course=1)], CELL)
    reply = _plan_via_service(svc, plain)
    assert not reply.ok and "the cell's mold is the mesh cyl.stl" in reply.error
    # and a planner without a mesh refuses a mesh course
    reply = _plan_via_service(PlannerService(CELL), item)
    assert not reply.ok and "names none" in reply.error


def test_repair_on_request_only(tmp_path):
    """`layla enqueue --repair`: the planner re-pairs a −θ course whose columns were sorted
    independently, as `layla plan --repair` does; without it the course is refused by name."""
    svc = PlannerService(CELL)
    (item,) = course_data([CourseSpec(source=str(ANDRE), layer=2, course=3)], CELL)
    reply = _plan_via_service(svc, item)
    assert not reply.ok and "columns sorted independently" in reply.error and "--repair would fix it" in reply.error
    (item,) = course_data([CourseSpec(source=str(ANDRE), layer=2, course=3)], CELL, repair=True)
    reply = _plan_via_service(svc, item)
    assert reply.ok, reply.error
    traj = decode(reply.trajectory)
    assert traj.info.repairs and "columns sorted independently" in traj.info.repairs[0]
    assert np.array_equal(traj.q_array(), _as_layla_plan(ANDRE, 2, 3, CELL, repair=True).q_array())


@pytest.mark.parametrize(
    "bad, why",
    [
        (dict(source="cloud"), "is not reconstructed, mesh or flat"),
        (dict(offset=float("nan")), "finite distance"),
        (dict(coef=b"\0" * 16), "coefficients"),
        (dict(tx=b"\0" * 7), "not float64"),
        (dict(tx=np.arange(20.0)[::-1].astype("<f8").tobytes()), "knot vector"),
    ],
)
def test_a_broken_mold_is_refused_before_it_is_queued(tmp_path, bad, why):
    f = write_laminate(tmp_path / "cyl.txt", Mold("cylinder"), courses_xy(0.0))
    (item,) = course_data([CourseSpec(source=str(f), layer=1, course=5)], CELL)
    assert item.mold.problem() == ""
    assert why in msgspec.structs.replace(item.mold, **bad).problem()


def _deposit_commands(robot, csv) -> np.ndarray:
    """The commands the robot applied while the record says the deposit ran (the reply to packet
    N is applied at the robot's next tick: one tick at each end left out)."""
    dep = csv["ipoc"][csv["phase"] == "deposit"]
    rows = (robot.ipoc > dep[0] + 4) & (robot.ipoc < dep[-1]) & ~robot.late
    return robot.cmd[rows]


def _assert_laid_on_the_true_surface(q: np.ndarray, mold: Mold, xy: np.ndarray):
    """FK of the commands the robot applied on the deposit against the TRUE surface: the roller
    along the normal within 1°, the TCP on the surface and, in plan, on the straight design
    line within 0.5 mm."""
    assert len(q) > 0.2 / CELL.process.laydown_speed / 0.004  # the 0.28 m course, at most 0.1 m/s
    p, tilt, height = tool_on_mold(q, mold)
    assert tilt.max() <= 1.0, f"roller {tilt.max():.2f}° off the true normal"
    assert np.abs(height).max() <= 0.5e-3, f"TCP {np.abs(height).max() * 1e3:.2f} mm off the true surface"
    a, b = xy[0], xy[-1]
    d = b - a
    lateral = np.abs((p[:, 0] - a[0]) * d[1] - (p[:, 1] - a[1]) * d[0]) / np.linalg.norm(d)
    assert lateral.max() <= 0.5e-3, f"TCP {lateral.max() * 1e3:.2f} mm beside the designed course"


def test_curved_course_enqueued_through_the_daemon_is_laid_on_the_true_surface(tmp_path):
    """No mesh: the client sends the mold it reconstructed from the whole file; a repaired −θ
    course (`--repair`) is laid in the same run."""
    mold = Mold("cylinder")
    xys = courses_xy(35.0)
    f = write_laminate(tmp_path / "cyl.txt", mold, xys)
    with Cell(tmp_path / "cell") as c:
        c.start_planner()
        c.start_daemon()
        emu = c.start_emulator_process(log=True)
        curved = c.enqueue([(1, 5)], source=f)
        repaired = c.enqueue([(2, 3)], source=ANDRE, repair=True)
        c.wait_for(lambda: c.status().rsi.connected, 20, "the robot to connect")
        c.resume()
        jobs = c.wait_final(curved + repaired, timeout=120)
        c.stop_emulator()
        robot = robot_log(emu)
        for i in curved + repaired:
            assert jobs[i].state in ("done", "deviated"), jobs[i].reason
        rec = c.record(jobs[curved[0]])
        assert rec["normals_source"] == "reconstructed" and rec["repairs"] == []
        q = _deposit_commands(robot, c.record_csv(jobs[curved[0]]))
        _assert_laid_on_the_true_surface(q, mold, xys[4])  # the middle course of a covered ply
        rec = c.record(jobs[repaired[0]])
        assert rec["normals_source"] == "flat" and "columns sorted independently" in rec["repairs"][0]


def test_the_planner_lays_on_the_mesh_its_cell_file_names(tmp_path):
    """`[mold] mesh` in the cell file: the client sends only the mesh's digest, the planner
    process reads the mesh itself; the roller is along the true normal within 1° everywhere."""
    mold = Mold("cylinder")
    xys = courses_xy(35.0)
    f = write_laminate(tmp_path / "cyl.txt", mold, xys)
    stl = write_stl(tmp_path / "cyl.stl", mold)
    with Cell(tmp_path / "cell") as c:
        with open(c.cell_file, "a") as fh:
            fh.write(f'\n[mold]\nmesh = "{stl}"\n')
        from layla_planner.cell import load_cell

        c.cell = load_cell(c.cell_file)
        assert c.cell.mold.mesh == str(stl)
        c.start_planner()
        c.start_daemon()
        emu = c.start_emulator_process(log=True)
        (item,) = c.course_items([(1, 5)], source=f)
        assert item.mold.source == "mesh" and not item.mold.coef  # the surface does not travel
        ids = c.enqueue_data([item])
        c.wait_for(lambda: c.status().rsi.connected, 20, "the robot to connect")
        c.resume()
        job = c.wait_final(ids, timeout=120)[ids[0]]
        c.stop_emulator()
        assert job.state in ("done", "deviated"), job.reason
        assert c.record(job)["normals_source"] == "mesh"
        assert "mold surface: mesh cyl.stl" in (c.work / "planner.log").read_text()
        _assert_laid_on_the_true_surface(_deposit_commands(robot_log(emu), c.record_csv(job)), mold, xys[4])


def test_a_trajectory_into_the_curved_mold_is_refused_by_the_daemon_against_the_molds_surface(tmp_path):
    """The daemon checks a course against the curved mold's SURFACE, the one the client enqueued
    with it (demoCurved's reconstruction), not only its bounding box, and not whatever the
    planner used. A planner with a stale cell file — its tool 60° off (the TCP where the
    daemon's is, the tool's axis turned) and a thin head — plans a course that follows the
    waypoints within every limit, but with the daemon's real tool the 0.1 m head housing swings
    into the mold beside the roller. The bounding-box check (what the daemon had before) lets it
    pass; the daemon refuses it naming the head and the mold surface, and the robot never left
    home (the emulator's tick log)."""
    import sys
    import time

    from layla_planner.cell import Frame, load_cell
    from layla_planner.collision import cell_collision_model, check_samples, contact_mask
    from layla_planner.placement import MoldBox, Placement
    from layla_planner.surface import mold_body
    from layla_tools.processes import spawn

    curved = Path(str(resources.files("layla_planner") / "data" / "laminates" / "demoCurved.txt"))
    idx = index_laminate(curved)
    with Cell(tmp_path) as c:
        stale = tmp_path / "planner-cell.toml"
        stale.write_text(
            c.cell_file.read_text()
            + f"\n[tcp]\nxyz = [{', '.join(repr(x) for x in CELL.tcp.xyz)}]\nrpy_deg = [0.0, 60.0, 0.0]\n"
            + "\n[collision]\nhead_radius = 0.01\n"
        )
        pcell, dcell = load_cell(stale), load_cell(c.cell_file)
        assert pcell.tcp == Frame(CELL.tcp.xyz, (0.0, 60.0, 0.0)) and dcell.tcp == CELL.tcp
        # known geometry: what the stale planner plans enters the surface in the daemon's cell
        mold = laminate_mold(idx, dcell)
        course = course_as_laid(idx, 1, 1, pcell, stacking=resolve_stacking(idx, pcell))
        traj = plan_course(course, pcell, pcell.robot_model(), mold=mold).trajectory
        q = traj.q_array()
        contact = contact_mask(traj.phase_array(), traj.s_array(), CELL.process.extension_length)
        box = MoldBox.from_index(idx, dcell, Placement())
        rep = check_samples(cell_collision_model(dcell, box, ROBOT, surface=mold_body(mold)), q, contact)
        assert not rep.ok and rep.pair == ("head", "mold surface")
        assert check_samples(cell_collision_model(dcell, box, ROBOT), q, contact).ok  # the box alone: passes
        spawn(c.procs, c.work, "planner", [sys.executable, "-m", "cli", "planner", "--cell", str(stale)])
        c.start_daemon()
        emu = c.start_emulator_process(log=True)
        ids = c.enqueue([(1, 1)], source=curved)
        c.resume()
        job = c.wait_final(ids, timeout=120)[ids[0]]
        assert job.state == "failed", job.reason
        assert job.reason.startswith("not streamed: the course collides: head collides with mold surface"), job.reason
        assert emu.status == "running", emu.stop_reason
        time.sleep(1.0)  # a second more of the robot's log: anything streamed after the refusal shows
        c.stop_emulator()
        rows = emu.rows()
        home = np.degrees(CELL.home())
        moved = max(abs(float(r[f"cmd_A{j + 1}"]) - home[j]) for r in rows for j in range(6))
        assert len(rows) > 100 and moved < 1e-3  # the robot never left home: nothing was streamed
