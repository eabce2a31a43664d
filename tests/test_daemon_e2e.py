"""The cell daemon end to end: real processes, real UDP (RSI emulator), real Zenoh on loopback."""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from layla_tools.localcell import DEMO, Cell, spawn
from robot_view import find_block, robot_log
from layla_planner.cell import default_cell
from layla_planner.kinematics import fk
from layla_planner.laminate import index_laminate
from layla_planner.placement import course_as_laid, resolve_stacking
from layla_planner.planner import plan_course

CELL = default_cell()
ROBOT = CELL.robot_model()


def as_laid(layer: int, course: int):
    """A demo course as the daemon lays it: stacked on the plies below (layer 3 is the second)."""
    idx = index_laminate(DEMO)
    assert resolve_stacking(idx, CELL, "auto").mode == "ply"
    return course_as_laid(idx, layer, course, CELL)


def tcp(q):
    return (fk(ROBOT, q) @ CELL.tcp_matrix())[:, :3, 3]


def assert_verdict_matches_the_robot(job, rec: dict, csv: dict, robot) -> None:
    """A course is ``done`` when the robot took every command of it on time; when it held
    cycles (late replies, lost packets) the verdict may say ``deviated``, naming what."""
    span = (robot.ipoc >= csv["ipoc"][0]) & (robot.ipoc <= csv["ipoc"][-1] + 4)
    held = int(robot.late[span].sum())
    assert rec["robot_late"] <= held + 1
    if held == 0:
        assert job.state == "done", job.reason
        assert rec["outcome"] == "done" and rec["deviations"] == []
    else:
        assert job.state in ("done", "deviated"), job.reason
        if job.state == "deviated":
            assert rec["outcome"] == "deviated" and rec["deviations"]
            assert job.reason.startswith("done with deviations: ") and "late cycle" in job.reason


def test_two_layers_are_laid_at_the_planned_speed(tmp_path):
    with Cell(tmp_path) as c:
        emu = c.start_all(log=True)
        ids = c.enqueue([(1, 6), (3, 5), (1, 7)])
        c.wait_for(lambda: c.status().rsi.connected, 20, "the robot to connect")
        time.sleep(1.0)
        assert c.status().state == "idle"  # connected, queued, and holding: nobody said go
        c.resume()
        jobs = c.wait_final(ids, timeout=120)
        assert all(jobs[i].state in ("done", "deviated") for i in ids), [jobs[i].reason for i in ids]
        assert emu.status == "running", emu.stop_reason  # no limit, watchdog or timeout stop
        st = c.wait_for(lambda: (s := c.status()).state == "idle" and s, 30, "the robot back home")
        assert st.rsi.connected and st.rsi.packets > 1000
        assert np.abs(np.array(st.q_cmd) - CELL.home()).max() < 1e-9
        c.stop_emulator()  # flushes its tick log
        robot = robot_log(emu)
        # the robot's view: no command it applied broke a limit (held cycles excluded)
        use = robot.usage(ROBOT)
        assert use.within(), str(use)
        taken = robot.taken
        for i in ids:
            j = jobs[i]
            rec = c.record(j)
            assert_verdict_matches_the_robot(j, rec, c.record_csv(j), robot)
            if j.state == "done":  # the Kalman-filtered TCP speed on the deposit holds the planned speed
                assert rec["measured_speed_mean"] == pytest.approx(rec["planned_speed"], rel=0.005)
            # what the robot took is what was planned, sample for sample (unless it stood still
            # and the plan was rejoined with a ramp: then the samples up to the hold and after it)
            plan = plan_course(as_laid(j.layer, j.course), CELL, ROBOT).trajectory
            if f"rejoined job {j.id}:" in (tmp_path / "daemon.log").read_text():
                continue
            o = find_block(taken, plan.q_array())
            # the record has a row for every robot tick of the course, no more, no less
            csv = c.record_csv(j)
            assert set(csv["phase"]) >= {"approach", "deposit", "retract"}
            span = robot.ipoc[(robot.ipoc >= csv["ipoc"][0]) & (robot.ipoc <= csv["ipoc"][-1]) & robot.sent]
            assert np.array_equal(csv["ipoc"].astype(np.int64), span)
            # (the reply to packet N is applied at the robot's next tick; held cycles delay it)
            start_row = int(np.flatnonzero(~robot.late)[o])
            rec_row = int(np.flatnonzero(robot.ipoc == csv["ipoc"][0])[0])
            assert 1 <= start_row - rec_row <= 1 + int(robot.late[rec_row : start_row + 1].sum())
            # layer 3 lies one ply (0.25 mm) above layer 1: the deposit TCP height says so
            sent = taken[o : o + plan.n]
            z = (np.linalg.inv(CELL.laminate_matrix()) @ fk(ROBOT, sent) @ CELL.tcp_matrix())[:, 2, 3]
            z_dep = np.median(z[plan.phase_array() == 1])
            assert z_dep == pytest.approx(CELL.process.ply_thickness if j.layer == 3 else 0.0, abs=2e-5)
            # the robot followed: actual TCP within a few mm of the command (servo lag ~20 ms)
            assert rec["tcp_tracking_error_max"] < 5e-3
        # lateness as the robot counted it is the figure the daemon reports
        cycles, late = emu.summary()
        assert cycles > 1000 and late == int(robot.late.sum())
        assert st.rsi.robot_late <= late


def test_abort_stops_along_the_course_within_the_limits_the_robot_saw(tmp_path):
    with Cell(tmp_path) as c:
        emu = c.start_all(log=True)
        (jid,) = c.enqueue([(3, 7)])
        c.resume()
        c.wait_deposit()
        reply = c.call("abort")
        assert "along the course" in reply.message
        job = c.wait_final([jid], 30)[jid]
        assert job.state == "interrupted"
        assert 0.05 < job.interrupted_at_s < 0.30
        rec = c.record(job)
        assert rec["outcome"] == "interrupted"
        csv = c.record_csv(job)
        stop = csv["phase"] == "stop"
        assert stop.sum() > 10
        st = c.status()
        assert st.paused  # an abort holds the queue until resume
        c.stop_emulator()
        robot = robot_log(emu)
        # every command the robot applied, across the abort splice, within the cell's limits
        use = robot.usage(ROBOT)
        assert use.within(), str(use)
        # the stop as the robot received it: course samples, then the stop, no tick skipped
        plan = plan_course(as_laid(3, 7), CELL, ROBOT).trajectory
        taken = robot.taken
        first_stop = int(np.flatnonzero(robot.ipoc == csv["ipoc"][np.flatnonzero(stop)[0]])[0])
        k = int(np.sum(~robot.late[:first_stop]))  # index in `taken` of the first stop sample
        o = find_block(taken[:k], plan.q_array()[:10])
        kept = k - o  # course samples before the stop
        if f"rejoined job {jid}:" not in (tmp_path / "daemon.log").read_text():  # (else a ramp after a hold)
            assert np.abs(taken[o:k] - plan.q_array()[:kept]).max() < 1e-7
        from layla_planner.verify import polyline_distance

        rest = taken[k : k + int(stop.sum())]
        d = polyline_distance(tcp(rest), tcp(plan.q_array()))
        assert d.max() < 5e-5  # along the course
        v = np.linalg.norm(np.diff(tcp(taken[k - 6 : k + int(stop.sum())]), axis=0), axis=1) / 0.004
        assert v[-1] < 1e-3 and v[:5].max() > 0.05  # from laydown speed to rest
        # straight on from laydown speed, unless the robot held at the join (a loaded host: it
        # then resumes from the held command, as it must)
        if not robot.late[max(first_stop - 3, 0) : first_stop + 3].any():
            assert v[5] > 0.05, v[:8]
        # the stop was checked against the collision model in the worker (along the course: clear)
        daemon_log = (tmp_path / "daemon.log").read_text()
        assert "abort stop" not in daemon_log and "could not be checked" not in daemon_log
        c.start_emulator_process()
        c.wait_for(lambda: c.status().rsi.connected, 20, "the robot to reconnect")


def test_daemon_killed_mid_queue_restarts_with_the_queue_intact(tmp_path):
    with Cell(tmp_path) as c:
        c.start_planner()
        c.start_daemon()
        emu0 = c.start_emulator_process(log=True)
        ids = c.enqueue([(1, 6), (1, 7), (3, 5)])
        c.resume()
        c.wait_for(
            lambda: (
                (s := c.status()).current is not None
                and s.current.job_id == ids[0]
                and s.current.phase == "deposit"
                and s.current.s > 0.08
            ),
            60,
            "the first deposit",
        )
        time.sleep(0.6)
        c.stop("daemon", kill=True)  # SIGKILL: no chance to clean up
        c.stop_emulator()  # the robot's RSI times out without its external system
        c.start_daemon()
        jobs = c.jobs()
        first = jobs[ids[0]]
        assert first.state == "interrupted"
        assert "restart" in first.reason and "last known position" in first.reason
        # the position kept is where the robot stopped (its last applied command, from its own
        # log, on the planned course), within what the record flushed before the kill (0.1 s)
        plan = plan_course(as_laid(1, 6), CELL, ROBOT).trajectory
        last = robot_log(emu0).cmd[-1]
        s_robot = plan.s_array()[int(np.argmin(np.abs(plan.q_array() - last).max(axis=1)))]
        assert first.interrupted_at_s is not None
        assert s_robot - 0.016 <= first.interrupted_at_s <= s_robot + 1e-4, (first.interrupted_at_s, s_robot)
        # the record the killed daemon left: every row up to then, at full precision
        csv = c.record_csv(first)
        assert len(csv["ipoc"]) > 100 and csv["s"][-1] > 0.05
        assert all(jobs[i].state in ("queued", "planning", "ready") for i in ids[1:])
        # RSI restarted on the controller, the robot where it stopped: the daemon finds it there
        # on the interrupted course (its first AIPos against the stored plan), exactly
        act = robot_log(emu0).act[-1]  # where the robot stood (it trails the last command by the servo lag)
        s_act = plan.s_array()[int(np.argmin(np.abs(plan.q_array() - act).max(axis=1)))]
        here = np.degrees(act)
        emu = c.start_emulator_process(["--start", *(f"{x:.6f}" for x in here)], log=True)
        c.wait_for(lambda: c.status().rsi.connected, 20, "the robot to connect")
        located = c.wait_for(
            lambda: (j := c.jobs()[ids[0]]).reason.count("the robot is at") and j, 20, "the interrupted course located"
        )
        assert located.interrupted_at_s == pytest.approx(s_act, abs=0.5e-3), (located.interrupted_at_s, s_act)
        assert located.state == "interrupted" and "when RSI came back" in located.reason
        time.sleep(1.0)
        # restarted daemon: the robot holds until the operator says go
        assert all(c.jobs()[i].state in ("queued", "planning", "ready") for i in ids[1:])
        assert c.status().state == "idle" and c.status().paused
        c.resume()
        jobs = c.wait_final(ids[1:], timeout=90)
        c.stop_emulator()
        robot = robot_log(emu)
        for i in ids[1:]:
            assert_verdict_matches_the_robot(jobs[i], c.record(jobs[i]), c.record_csv(jobs[i]), robot)
        assert c.jobs()[ids[0]].state == "interrupted"  # never silently re-run


def test_jobs_wait_for_the_planner_and_continue_when_it_returns(tmp_path):
    with Cell(tmp_path) as c:
        c.start_daemon()
        emu = c.start_emulator_process(log=True)
        ids = c.enqueue([(3, 5), (3, 6)])
        c.resume()
        st = c.wait_for(
            lambda: (s := c.status()).planner.startswith("unreachable") and s,
            20,
            "the daemon to report the planner unreachable",
        )
        jobs = c.jobs()
        assert all(jobs[i].state in ("queued", "planning") for i in ids)  # waiting, not failed
        assert "waiting for the planner" in jobs[ids[0]].reason
        assert "is the planner running?" in st.planner
        c.start_planner()
        jobs = c.wait_final(ids, timeout=90)
        assert c.status().planner.startswith("ok")
        c.stop_emulator()
        robot = robot_log(emu)
        for i in ids:
            assert_verdict_matches_the_robot(jobs[i], c.record(jobs[i]), c.record_csv(jobs[i]), robot)


IMPOSTOR = textwrap.dedent("""
    import sys, time, numpy as np
    from layla_planner import bus
    from layla_planner.cell import load_cell
    from layla_planner.messages import PlanReply, PlanRequest
    from layla_planner.planner import plan_course
    from layla_planner.trajectory import Trajectory, encode
    cell = load_cell(sys.argv[1])
    mode = iter(sys.argv[2].split(","))
    def handle(payload):
        req = bus.unpack(payload, PlanRequest)
        kind = next(mode)
        if kind == "garbage":
            return bus.pack(PlanReply(job_id=req.job_id, ok=True, trajectory=b"\\x92not a trajectory"))
        t = plan_course(req.to_course(), cell).trajectory
        q = t.q_array().copy()
        if kind == "step":      # a 3 degree step in A1 halfway
            q[len(q) // 2:, 0] += np.radians(3.0)
        elif kind == "nan":
            q[10, 2] = np.nan
        elif kind == "limit":   # A2 beyond its upper limit
            q[:, 1] = np.radians(-2.0)
        bad = Trajectory.from_arrays(q, t.phase_array(), t.s_array(), t.laser_array(), layer=t.layer,
                                     course=t.course, robot=t.robot, info=t.info)
        return bus.pack(PlanReply(job_id=req.job_id, ok=True, trajectory=encode(bad)))
    with bus.session(cell.zenoh, cell=cell.name, role="planner") as s:
        bus.serve(s, bus.Keys(cell.name).plan, handle)
        print("serving", flush=True)
        time.sleep(120)
""")


def test_malformed_and_out_of_limit_trajectories_are_rejected(tmp_path):
    with Cell(tmp_path) as c:
        c.start_daemon()
        emu = c.start_emulator_process(log=True)  # every commanded position, to show none moved
        script = tmp_path / "impostor.py"
        script.write_text(IMPOSTOR)
        kinds = ["garbage", "step", "nan", "limit"]
        log = open(tmp_path / "impostor.log", "w")
        c.procs["impostor"] = subprocess.Popen(
            [sys.executable, str(script), str(c.cell_file), ",".join(kinds)], stdout=log, stderr=subprocess.STDOUT
        )
        ids = c.enqueue([(3, 5), (3, 6), (3, 7), (1, 6)])
        c.resume()
        jobs = c.wait_final(ids, timeout=60)
        reasons = [jobs[i].reason for i in ids]
        assert [jobs[i].state for i in ids] == ["failed"] * 4, reasons
        assert "undecodable" in reasons[0] or "invalid" in reasons[0]
        assert "A1" in reasons[1]  # the step names the joint
        assert "finite" in reasons[2].lower() or "nan" in reasons[2].lower()
        assert "A2" in reasons[3] and "limit" in reasons[3]
        # nothing of it reached the robot: it never left its start position
        assert emu.status == "running", emu.stop_reason
        c.stop_emulator()  # flushes its per-tick log
        rows = emu.rows()
        home = (90.0, -59.6, 59.6, 0.0, 90.0, 0.0)
        moved = max(abs(float(r[f"cmd_A{k + 1}"]) - home[k]) for r in rows for k in range(6))
        assert len(rows) > 100 and moved < 1e-3


def test_packet_loss_and_jitter_are_survived(tmp_path):
    with Cell(tmp_path) as c:
        c.start_planner()
        c.start_daemon()
        # 0.3 % of the robot's packets and of our replies lost, 0.5 ms jitter on ours: each loss
        # makes the robot hold a cycle, which the resend keeps to one cycle
        emu = c.start_emulator_process(
            ["--seed", "3", "--drop-in", "0.003", "--drop-out", "0.003", "--in-jitter", "0.5"], log=True
        )
        ids = c.enqueue([(3, 5)])
        c.resume()
        jobs = c.wait_final(ids, timeout=60)
        assert emu.status == "running", emu.stop_reason
        job = jobs[ids[0]]
        rec = c.record(job)
        assert rec["ipoc_gaps"] > 0  # the loss really happened
        if job.state == "done":
            assert rec["measured_speed_mean"] == pytest.approx(rec["planned_speed"], rel=0.01)
        c.stop_emulator()
        robot = robot_log(emu)
        assert_verdict_matches_the_robot(job, rec, c.record_csv(job), robot)
        use = robot.usage(ROBOT)  # each loss held a cycle; what the robot took stayed in the limits
        assert use.within(), str(use)


def test_robot_that_stops_mid_course_leaves_a_record_of_where(tmp_path):
    with Cell(tmp_path) as c:
        emu = c.start_all()
        ids = c.enqueue([(1, 8)])
        c.resume()
        commanded = c.wait_deposit(0.03).current  # its s is the arc length of the last command sent
        emu.proc.kill()  # the robot goes silent mid-deposit (cable, controller gone)
        job = c.wait_final(ids, timeout=60)[ids[0]]
        assert job.state == "interrupted"
        assert "stopped sending" in job.reason and "during deposit" in job.reason, job.reason
        # the record says where the robot *was* (its last AIPos), which trails the command by the
        # servo lag (20 ms time constant + 2 cycles in the emulator): allow twice that, at laydown speed
        lag = 2 * (0.02 + 0.008) * commanded.planned_speed
        assert job.interrupted_at_s is not None
        assert commanded.s - lag < job.interrupted_at_s < commanded.length, (commanded, job.interrupted_at_s)
        rec = c.record(job)
        assert rec["outcome"] == "interrupted" and rec["interrupted_at_s"] == job.interrupted_at_s
        st = c.status()
        assert st.state == "disconnected" and st.fault


def test_a_12_ms_cell_plans_and_lays_at_its_own_cycle(tmp_path):
    """The cycle is the cell's, not a default: with ``rsi.cycle_ms = 12`` (as ``layla krl export``
    allows) the planner samples the course every 12 ms, the daemon accepts it and the robot —
    the emulator at ``--cycle 12`` — takes it sample for sample, within its limits."""
    with Cell(tmp_path, cycle_ms=12) as c:
        assert c.cell.rsi.cycle_ms == 12
        emu = c.start_all(log=True)
        ids = c.enqueue([(3, 7)])
        c.resume()
        job = c.wait_final(ids, timeout=90)[ids[0]]
        assert job.state in ("done", "deviated"), job.reason
        assert emu.status == "running", emu.stop_reason
        rec = c.record(job)
        csv = c.record_csv(job)
        c.stop_emulator()
        robot = robot_log(emu)
        assert robot.dt == 0.012 and set(np.diff(csv["ipoc"])) <= {12, 24, 36}
        # the planned course at 12 ms reached the robot sample for sample
        course = course_as_laid(index_laminate(DEMO), 3, 7, c.cell)
        planned = plan_course(course, c.cell).trajectory
        assert planned.dt == 0.012
        if f"rejoined job {job.id}:" not in (tmp_path / "daemon.log").read_text():
            find_block(robot.taken, planned.q_array())
        use = robot.usage(c.cell.robot_model())
        assert use.within(), str(use)
        if job.state == "done":
            assert rec["measured_speed_mean"] == pytest.approx(rec["planned_speed"], rel=0.01)
        # the record says what was laid: direction, cell, cycle, and which plan (the queue keeps it)
        import hashlib

        from layla_daemon.queue import CourseQueue
        from layla_planner.trajectory import decode

        with CourseQueue(c.queue) as q:
            streamed = decode(q.load_trajectory(job.id))
        assert (rec["reversed"], rec["cell"], rec["cycle_ms"]) == (False, c.name, 12)
        assert rec["trajectory_digest"] == hashlib.sha256(streamed.q).hexdigest()


def test_a_trajectory_that_collides_in_the_daemons_cell_is_refused_before_streaming(tmp_path):
    """A planner whose cell lacks an obstacle the daemon's cell has (a crate on the table since)
    sends a trajectory that is within every limit and runs along the waypoints, but the head would go
    through the crate mid-deposit. The daemon's worker checks it against its own collision model
    before streaming and refuses it naming the pair; the robot never received a command of it."""
    from layla_planner.cell import Obstacle, load_cell
    from layla_planner.collision import cell_collision_model, check_samples, contact_mask
    from layla_planner.placement import MoldBox, Placement

    course = as_laid(3, 5)
    traj = plan_course(course, CELL, ROBOT).trajectory
    q = traj.q_array()
    k = int(np.flatnonzero(traj.phase_array() == 1).mean())  # mid-deposit
    T = fk(ROBOT, q[k]) @ CELL.tcp_matrix()
    head = T[:3, 3] + 0.3 * T[:3, 2]  # on the head's axis, 0.3 m above the TCP
    head = T[:3, 3] - 0.3 * T[:3, 2] if head[2] < T[2, 3] else head
    crate = Obstacle("crate", [float(x) for x in (*(head - 0.05), *(head + 0.05))])
    with Cell(tmp_path) as c:
        honest = tmp_path / "planner-cell.toml"  # the planner's cell: the same, without the crate
        honest.write_text(c.cell_file.read_text())
        with open(c.cell_file, "a") as f:
            f.write(f'\n[[obstacle]]\nname = "crate"\nbox = [{", ".join(repr(x) for x in crate.box)}]\n')
        daemon_cell = load_cell(c.cell_file)
        assert daemon_cell.obstacle == [crate]
        # known geometry: in the daemon's cell the course collides mid-deposit, its start is clear
        cm = cell_collision_model(daemon_cell, MoldBox.from_index(index_laminate(DEMO), CELL, Placement()), ROBOT)
        rep = check_samples(cm, q, contact_mask(traj.phase_array(), traj.s_array(), CELL.process.extension_length))
        assert not rep.ok and rep.pair == ("head", "obstacle 'crate'") and 0 < rep.index <= k
        # the real planner process, on the bus, with its own (stale) cell file; then the daemon
        spawn(c.procs, c.work, "planner", [sys.executable, "-m", "cli", "planner", "--cell", str(honest)])
        c.start_daemon()
        emu = c.start_emulator_process(log=True)
        ids = c.enqueue([(3, 5)])
        c.resume()
        job = c.wait_final(ids, timeout=90)[ids[0]]
        assert job.state == "failed", job.reason
        assert job.reason.startswith("not streamed: the course collides: head collides with obstacle 'crate'")
        assert "penetration" in job.reason
        assert emu.status == "running", emu.stop_reason
        time.sleep(1.0)  # a second more of the robot's log: anything streamed after the refusal shows
        c.stop_emulator()  # flushes its per-tick log
        rows = emu.rows()
        home = np.degrees(CELL.home())
        moved = max(abs(float(r[f"cmd_A{j + 1}"]) - home[j]) for r in rows for j in range(6))
        assert len(rows) > 100 and moved < 1e-3  # the robot never left home: nothing was streamed


def test_time_left_in_the_layer_is_the_plans_ahead_or_an_estimate_and_the_robot_agrees(tmp_path):
    """``Status.layer_left`` (#17): with no planner every course of the layer is estimated from
    its waypoints (laydown speed, typical approach/retract and transfer) and says so; once
    planned it is their planned durations; while course 2 is laid (course 3 prepared behind it)
    it is exactly the time the robot then took to the end of the layer's last course, and while
    course 1 is laid it is off by no more than the typical transfer's error on course 3."""
    from layla_daemon.layer_time import DEFAULT_ENDS_S, DEFAULT_TRANSFER_S

    courses = [6, 7, 8]
    v = CELL.process.laydown_speed
    with Cell(tmp_path) as c:
        c.start_daemon()
        emu = c.start_emulator_process(log=True)
        ids = c.enqueue([(1, k) for k in courses])
        st = c.wait_for(lambda: (s := c.status()).layer_left is not None and s, 30, "the layer's figure")
        left = st.layer_left
        assert (left.layer, left.courses, left.estimated) == (1, 3, 3)
        lengths = [float(np.linalg.norm(np.diff(as_laid(1, k).points, axis=0), axis=1).sum()) for k in courses]
        assert left.time_left == pytest.approx(sum(DEFAULT_TRANSFER_S + DEFAULT_ENDS_S + L / v for L in lengths))
        c.start_planner()
        plans = [plan_course(as_laid(1, k), CELL, ROBOT).trajectory for k in courses]
        st = c.wait_for(
            lambda: (s := c.status()).layer_left is not None and s.layer_left.estimated == 0 and s, 90, "every plan"
        )
        assert st.layer_left.courses == 3
        assert st.layer_left.time_left == pytest.approx(sum(DEFAULT_TRANSFER_S + p.info.duration for p in plans))
        c.resume()

        def laying(job: int, behind: int):  # a status on the deposit of one, the next prepared behind it
            return c.wait_for(
                lambda: (
                    (s := c.status()).current is not None
                    and s.current.job_id == job
                    and s.current.phase == "deposit"
                    and any(e.kind == "course-queued" and e.job_id == behind for e in s.events)
                    and s
                ),
                60,
                f"job {job}'s deposit with job {behind} prepared",
            )

        st1 = laying(ids[0], ids[1])  # course 3's transfer: the mean of the two prepared
        st2 = laying(ids[1], ids[2])  # every part of the figure from the stream: exact
        jobs = c.wait_final(ids, timeout=120)
        assert all(jobs[i].state in ("done", "deviated") for i in ids), [jobs[i].reason for i in ids]
        c.stop_emulator()
        robot = robot_log(emu)
        daemon_log = (tmp_path / "daemon.log").read_text()
    csv = [c.record_csv(jobs[i]) for i in ids]
    # where the robot held several cycles the daemon rejoined the plan with a ramp from rest: the
    # robot then took the ramp's samples instead of the plan's (the figure cannot know that)
    rejoins = re.findall(
        r"at sample (\d+) of the \w+; rejoined the plan at sample (\d+) with a (\d+) ms ramp", daemon_log
    )
    extra = sum(int(m) / (robot.dt * 1e3) - (int(j) - int(a)) for a, j, m in rejoins)

    def tick_of(cs, s):  # the robot tick of the record row the status's arc length came from
        row = int(np.argmin(np.abs(cs["s"] - s)))
        assert abs(cs["s"][row] - s) < 1e-9
        return int(np.flatnonzero(robot.ipoc == cs["ipoc"][row])[0])

    end = int(np.flatnonzero(robot.ipoc == csv[2]["ipoc"][-1])[0])
    first = [int(np.flatnonzero(robot.ipoc == cs["ipoc"][0])[0]) for cs in csv]
    last = [int(np.flatnonzero(robot.ipoc == cs["ipoc"][-1])[0]) for cs in csv]
    moved = int(np.flatnonzero(np.abs(robot.cmd - robot.cmd[0]).max(axis=1) > 1e-9)[0])
    transfers = [(first[0] - moved) * robot.dt, *((first[k] - last[k - 1]) * robot.dt for k in (1, 2))]
    for st, courses_left, slack in ((st2, 2, 0.0), (st1, 3, abs(np.mean(transfers[:2]) - transfers[2]))):
        left = st.layer_left
        assert (left.layer, left.courses, left.estimated) == (1, courses_left, 0)
        k = tick_of(csv[ids.index(st.current.job_id)], st.current.s)
        truth = (end - k) * robot.dt
        held = int(robot.late[k : end + 1].sum())
        # ticks the robot was sent the command it already had: after a run of held cycles the
        # daemon repeats the held sample until its rejoin ramp is ready (and a plan has a few)
        span = np.arange(k + 1, end + 1)
        repeated = int(np.sum(~robot.late[span] & np.all(robot.cmd[span] == robot.cmd[span - 1], axis=1)))
        print(
            f"layer time left at job {st.current.job_id}: {left.time_left:.3f} s, robot {truth:.3f} s, "
            f"{held} held, {repeated} repeated, {len(rejoins)} rejoins ({extra:+.0f} ticks)"
        )
        # the robot's time is the plan's plus the cycles it held or was sent the same command
        # again, and the rejoins' extra samples
        late = (held + repeated + max(extra, 0) + 4) * robot.dt
        assert truth - late - slack <= left.time_left <= truth + 4 * robot.dt + slack


def _fence(points: np.ndarray, offset: float, at: np.ndarray, size: float = 0.05, top: float = 0.35) -> list:
    """Posts (``[[obstacle]]`` boxes in the laminate frame, ``size`` square, from the table up
    to ``top``) beside a course: one corner of each ``offset`` to the left of its waypoints'
    polyline at the arc lengths ``at`` (m), the post away from the course."""
    from layla_planner.cell import Obstacle

    p = np.asarray(points, float)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    cum = np.r_[0.0, np.cumsum(seg)]
    posts = []
    for i, t in enumerate(at):
        j = int(np.clip(np.searchsorted(cum, t) - 1, 0, len(seg) - 1))
        tangent = (p[j + 1] - p[j]) / seg[j]
        left = np.array([-tangent[1], tangent[0], 0.0]) / np.hypot(tangent[0], tangent[1])
        c = p[j] + tangent * (t - cum[j]) + left * offset
        assert left[0] < 0 < left[1]  # (the courses of demo layer 1 run up and to the right)
        box = [c[0] - size, c[1], 0.001, c[0], c[1] + size, top]
        posts.append(Obstacle(f"post {i + 1}", [float(x) for x in box], frame="laminate"))
    return posts


def test_an_abort_stop_closer_than_the_minimum_clearance_is_streamed_and_then_said(tmp_path):
    """#16, the abort stop's collision check end to end. A stop along the course lies on the
    course's own path, so it comes no closer to anything than the course does; but a course is
    held to the collision margin (the head rides low over the mold by design) while an abort
    stop, like a transfer, must keep ``safety.min_clearance`` (20 mm). A fence of posts along the
    mold's edge that course L1 C6 passes at about 17 mm from s = 30 mm to its end: the course
    is accepted (planner and daemon), its transfer keeps 20 mm, and an abort on the deposit
    brings a stop within 20 mm of a post. The daemon splices the stop at once and streams it
    (the robot takes it right after the last course sample, within its limits across the splice,
    and comes to rest; its RSI never stops), then says so: a ``stop-collision`` event and a log line naming the
    head and the post with the distance, and the course record's reason. The distance said is
    the stop's closest approach computed here from the commands the robot took."""

    from layla_planner.cell import load_cell
    from layla_planner.collision import CLOSEST_TOL, cell_collision_model, contact_mask, sample_distances
    from layla_planner.placement import MoldBox

    course = as_laid(1, 6)
    posts = _fence(course.points, 0.115, np.arange(0.06, 0.2401, 0.02))
    with Cell(tmp_path) as c:
        with open(c.cell_file, "a") as f:
            for ob in posts:
                f.write(
                    f'\n[[obstacle]]\nname = "{ob.name}"\nframe = "laminate"\nbox = [{", ".join(map(repr, ob.box))}]\n'
                )
        cell = load_cell(c.cell_file)
        assert cell.obstacle == posts and cell.safety.min_clearance == pytest.approx(0.02)
        cm = cell_collision_model(cell, MoldBox.from_index(index_laminate(DEMO), cell), ROBOT)
        # known geometry: the planned course passes the fence beyond the margin, within 20 mm
        plan = plan_course(course, cell, ROBOT).trajectory
        q, s, ph = plan.q_array(), plan.s_array(), plan.phase_array()
        d, j = sample_distances(cm, q, contact_mask(ph, s, cell.process.extension_length))
        along = (ph == 1) & (s > 0.04)
        assert cm.margin < d.min() and d[along].max() < cell.safety.min_clearance
        assert {cm.pair_of(int(k)) for k in j[along]} <= {("head", f"obstacle '{p.name}'") for p in posts}
        emu = c.start_all(log=True)
        (jid,) = c.enqueue([(1, 6)])
        c.resume()
        c.wait_deposit(beyond=0.07)
        reply = c.call("abort")
        assert reply.ok and "along the course" in reply.message, reply.message
        job = c.wait_final([jid], 60)[jid]
        assert job.state == "interrupted"

        def stop_note():
            return next((e for e in c.status().events if e.kind == "stop-collision"), None)

        ev = c.wait_for(stop_note, 30, "the stop's note")
        assert ev.job_id == jid
        m = re.match(r"the abort stop comes within (\d+\.\d) mm of obstacle 'post (\d+)' \(head, ", ev.message)
        assert m and ev.message.endswith("below the 20 mm clearance (safety.min_clearance)"), ev.message
        said = float(m.group(1)) * 1e-3
        assert ev.message in (tmp_path / "daemon.log").read_text()
        # the record and the job say it too, after the interruption's own reason
        rec = c.record(job)
        assert rec["outcome"] == "interrupted" and ev.message in rec["reason"] and ev.message in job.reason
        assert job.reason.startswith("aborted by the operator")
        csv = c.record_csv(job)
        stop = csv["phase"] == "stop"
        assert stop.any() and not stop[: np.flatnonzero(stop)[0]].any()
        assert emu.status == "running", emu.stop_reason
        c.stop_emulator()
        robot = robot_log(emu)
    # the robot's view: the stop right after the course (within the limits across the splice), to rest
    use = robot.usage(ROBOT)
    assert use.within(), str(use)
    first_stop = int(np.flatnonzero(robot.ipoc == csv["ipoc"][np.flatnonzero(stop)[0]])[0])
    # a stop along the course — or, where the robot held when the abort came (a loaded host's
    # late cycles), one that stays where it stands (one sample): it is held right before it
    assert stop.sum() > 10 or robot.held_runs()[max(first_stop - 8, 0) : first_stop + 1].any(), stop.sum()
    taken_stop = robot.cmd[first_stop:][~robot.late[first_stop:]]  # the stop, then holding where it ended
    v_end = np.linalg.norm(np.diff(tcp(robot.taken[-20:]), axis=0), axis=1) / robot.dt
    assert v_end.max() < 1e-4  # at rest, holding
    ds, _ = sample_distances(cm, taken_stop)
    print(f"{ev.message}; from the robot's commands: {ds.min() * 1e3:.2f} mm")
    # (said to 0.1 mm; the daemon's closest() is within CLOSEST_TOL above the true minimum)
    assert ds.min() - 0.06e-3 <= said <= ds.min() + CLOSEST_TOL + 0.06e-3
    assert cm.margin < ds.min() < cell.safety.min_clearance
