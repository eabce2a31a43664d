"""The daemon under faults and operator commands, judged by what the robot received.

Real processes: the daemon and planner as spawned by :class:`layla_tools.localcell.Cell`,
the RSI emulator as its own process over UDP with its tick log as the oracle.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import threading
import time

import numpy as np
import pytest

from layla_tools.localcell import Cell
from layla_planner.cell import default_cell
from robot_view import QUANT, robot_log

CELL = default_cell()
ROBOT = CELL.robot_model()
HOME = (90.0, -59.6, 59.6, 0.0, 90.0, 0.0)


def test_daemon_start_and_reconnect_hold_the_robot_until_resume(tmp_path):
    """Connected, nothing queued, robot away from home: nothing moves until the operator says so."""
    away = (80.0, -55.0, 62.0, 5.0, 85.0, 10.0)
    with Cell(tmp_path) as c:
        c.start_daemon()
        emu = c.start_emulator_process(["--start", *map(str, away)], log=True)
        c.wait_for(lambda: c.status().rsi.connected, 20, "the robot to connect")
        time.sleep(2.0)
        st = c.status()
        assert st.state == "idle" and st.paused and "layla resume" in st.holding_reason
        r = c.call("resume")
        assert r.ok, r.message
        c.wait_for(
            lambda: (
                (s := c.status()).state == "idle"
                and not s.paused
                and np.abs(np.array(s.q_cmd) - CELL.home()).max() < 1e-9
                and s
            ),
            60,
            "the robot at home",
        )
        c.stop_emulator()
        robot = robot_log(emu)
    # before the resume, the robot held exactly where it was
    t_resume = np.flatnonzero(np.abs(robot.cmd - np.radians(away)).max(axis=1) > 4 * QUANT)
    assert len(t_resume) and t_resume[0] > 2.0 / 0.004 * 0.9
    use = robot.usage(ROBOT)
    assert use.within(), str(use)


def test_a_fault_is_cleared_only_by_reset_naming_it(tmp_path):
    with Cell(tmp_path) as c:
        c.start_daemon()
        c.start_emulator_process()
        c.wait_for(lambda: c.status().rsi.connected, 20, "the robot to connect")
        c.stop_emulator()  # RSI ends on the controller: the link is lost, a fault
        st = c.wait_for(
            lambda: (s := c.status()).fault_kind == "robot-link" and "robot side:" in s.fault and s,
            20,
            "the link fault with the robot's stop reason",
        )
        c.start_emulator_process()
        c.wait_for(lambda: c.status().rsi.connected, 20, "the robot to reconnect")
        r = c.call("resume")
        assert not r.ok and "layla reset robot-link" in r.message  # resume does not clear a fault
        from layla_planner.messages import ResetRequest

        r = c.call("reset", ResetRequest(fault="following-error"))
        assert not r.ok and "robot-link" in r.message  # the operator must name the active fault
        r = c.call("reset", ResetRequest(fault="robot-link"))
        assert r.ok, r.message
        st = c.status()
        assert not st.fault and st.paused  # cleared, still holding
        assert c.call("resume").ok


def test_sigterm_stops_along_the_course_and_ends_rsi_cleanly(tmp_path):
    with Cell(tmp_path) as c:
        emu = c.start_all(log=True)
        (jid,) = c.enqueue([(3, 7)])
        c.resume()
        c.wait_deposit()
        d = c.procs["daemon"]
        d.send_signal(signal.SIGTERM)
        assert d.wait(30) == 0
        c.procs.pop("daemon")
        emu.proc.wait(10)  # the robot ends RSI: the <Stop> it received, not a timeout
        assert emu.status == "stopped-ok", emu.stop_reason
        robot = robot_log(emu)
        use = robot.usage(ROBOT)
        assert use.within(), str(use)
        c.start_daemon()
        job = c.jobs()[jid]
        assert job.state == "interrupted" and "daemon stopped" in job.reason, job.reason


def test_a_stalled_robot_fails_the_course_and_faults(tmp_path):
    """Axes blocked mid-deposit: the daemon sees the following error, stops, fails the course."""
    with Cell(tmp_path) as c:
        # 1 s into the first deposit, however long planning, the transfer and held cycles took
        emu = c.start_all(["--stall-after-laser", "1.0", "--stall-kind", "axes"], log=True)
        ids = c.enqueue([(1, 8), (1, 6)])
        c.resume()
        first = c.wait_final(ids[:1], timeout=60)[ids[0]]
        assert first.state == "failed", first.reason
        assert "following error" in first.reason
        st = c.wait_for(lambda: (s := c.status()).fault_kind == "following-error" and s, 10, "the fault")
        assert st.paused
        time.sleep(1.0)
        assert c.jobs()[ids[1]].state in ("queued", "planning", "ready")  # the queue holds
        c.stop_emulator()
        robot = robot_log(emu)
        use = robot.usage(ROBOT)
        assert use.within(), str(use)


IMPOSTOR_ROB = (
    '<Rob Type="KUKA"><RIst X="0" Y="0" Z="0" A="0" B="0" C="0"/>'
    '<AIPos A1="10.0" A2="-90.0" A3="90.0" A4="0.0" A5="0.0" A6="0.0"/>'
    '<ASPos A1="10.0" A2="-90.0" A3="90.0" A4="0.0" A5="0.0" A6="0.0"/>'
    '<Delay D="0"/><IPOC>{ipoc}</IPOC></Rob>'
)


def test_an_impostor_on_another_host_is_ignored(tmp_path):
    """A sender that is not the configured robot host is never the robot, even if it comes first."""
    with Cell(tmp_path) as c:
        c.start_daemon()
        stop = threading.Event()
        got = []

        def impostor():
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                s.bind(("127.0.0.2", 0))
                s.settimeout(0.004)
                ipoc = 1000
                while not stop.is_set():
                    s.sendto(IMPOSTOR_ROB.format(ipoc=ipoc).encode(), ("127.0.0.1", c.port))
                    ipoc += 4
                    try:
                        got.append(s.recv(4096))
                    except OSError:
                        pass
                    time.sleep(0.004)

        t = threading.Thread(target=impostor, daemon=True)
        t.start()
        try:
            time.sleep(1.0)
            assert not c.status().rsi.connected and not got  # never answered
            emu = c.start_emulator_process(log=True)
            c.wait_for(lambda: c.status().rsi.connected, 20, "the real robot to connect")
            time.sleep(1.0)
            assert emu.status == "running", emu.stop_reason
        finally:
            stop.set()
            t.join(2)
        assert not got
        log = (tmp_path / "daemon.log").read_text()
        assert "127.0.0.2" in log and "not the configured robot address" in log


def test_duplicated_and_reordered_robot_packets_never_advance_the_stream(tmp_path):
    """1 % of the robot's packets sent twice, 1 % reordered: no double step reaches the robot."""
    from layla_planner.laminate import index_laminate
    from layla_planner.placement import course_as_laid
    from layla_planner.planner import plan_course
    from layla_tools.localcell import DEMO
    from robot_view import find_block

    with Cell(tmp_path) as c:
        emu = c.start_all(["--seed", "5", "--duplicate-out", "0.01", "--reorder", "0.01"], log=True)
        (jid,) = c.enqueue([(1, 7)])
        c.resume()
        job = c.wait_final([jid], timeout=60)[jid]
        assert job.state in ("done", "deviated"), job.reason
        c.stop_emulator()
        robot = robot_log(emu)
        use = robot.usage(ROBOT)
        assert use.within(), str(use)  # a duplicate answered as a new packet would be a double step
        plan = plan_course(course_as_laid(index_laminate(DEMO), 1, 7, CELL), CELL, ROBOT).trajectory
        if f"rejoined job {jid}:" not in (tmp_path / "daemon.log").read_text():  # (else ramped after a hold)
            find_block(robot.taken, plan.q_array())  # every planned sample, once, in order


def test_after_held_cycles_the_plan_is_rejoined_without_a_velocity_step(tmp_path):
    """The robot gets no reply it can take for 3–4 cycles in a row, mid-motion: it stands still.
    The daemon holds it there and rejoins the plan with a jerk-limited ramp — judged on the
    commands the robot applied *including* the held cycles (only isolated single ones, which a
    resend covers, are left out)."""
    with Cell(tmp_path) as c:
        c.start_planner()
        c.start_daemon()
        emu = c.start_emulator_process(
            ["--stall-at", "5.0", "--stall-kind", "replies", "--stall-for", "0.014"], log=True
        )
        ids = c.enqueue([(1, 8)])
        c.resume()
        job = c.wait_final(ids, timeout=60)[ids[0]]
        assert job.state in ("done", "deviated"), job.reason
        assert emu.status == "running", emu.stop_reason
        c.stop_emulator()
        robot = robot_log(emu)
        assert robot.held_runs().sum() >= 2  # the robot really stood still for several cycles
        for a, b, use in robot.usage_from_rests(ROBOT):
            assert use.within(), f"rows {a}..{b}: {use}"
        assert "rejoined the plan" in (tmp_path / "daemon.log").read_text()


@pytest.mark.parametrize("loss", [["--drop-out", "0.12"], ["--drop-in", "0.15"]], ids=["robot-packets", "replies"])
def test_heavy_packet_loss_is_counted_as_the_robot_counted_it_and_never_steps(tmp_path, loss):
    """12 % of the robot's packets never reach the daemon (IPOC gaps), or 15 % of our replies
    never reach the robot: the robot holds a cycle for each, and from two in a row it stands
    still — hundreds of times in a course, also during a rejoin ramp. The daemon counts the held
    cycles from the robot's Delay across the gaps (the late figure in its record is the
    robot's own), resends only what moved the robot on, and rejoins after every run of holds:
    the robot never sees a step — forwards, or backwards to a sample it has passed — and stays
    within its limits (its watchdog would stop it)."""
    with Cell(tmp_path) as c:
        emu = c.start_all(["--seed", "11", *loss], log=True)
        ids = c.enqueue([(1, 8)])
        c.resume()
        job = c.wait_final(ids, timeout=90)[ids[0]]
        assert emu.status == "running", emu.stop_reason
        assert job.state in ("done", "deviated"), job.reason
        rec = c.record(job)
        csv = c.record_csv(job)
        c.stop_emulator()
        robot = robot_log(emu)
        assert robot.held_runs().sum() >= 10  # many multi-cycle holds really happened
        for a, b, use in robot.usage_from_rests(ROBOT):
            assert use.within(), f"rows {a}..{b}: {use}"
        # the robot's late cycles between the course's first and last packet the daemon received
        span = (robot.ipoc > csv["ipoc"][0]) & (robot.ipoc <= csv["ipoc"][-1])
        assert rec["robot_late"] == int(robot.late[span].sum()) > 0
        if loss[0] == "--drop-out":
            assert rec["ipoc_gaps"] > 0


def test_abort_while_the_robot_stands_still_after_held_cycles_keeps_it_there(tmp_path):
    """The robot gets no reply it can take for 0.3 s mid-deposit (it stands still, its Delay
    climbing) and the operator aborts meanwhile: the stop is to stay where it stands — checked
    from that rest — not a stop planned from speed, which restarted the robot with a step its
    watchdog stopped (the fault campaign's 'axes blocked' row: the following-error abort came
    during a hold)."""
    with Cell(tmp_path) as c:
        # 0.3 s into the deposit, however long planning and the transfer took
        emu = c.start_all(["--stall-after-laser", "0.3", "--stall-kind", "replies", "--stall-for", "0.3"], log=True)
        ids = c.enqueue([(1, 8)])
        c.resume()
        # 20 held cycles in a row: the injected hold (a loaded host's own holds are shorter)
        c.wait_for(lambda: c.status().rsi.delay >= 20, 60, "the robot to hold several cycles")
        reply = c.call("abort")
        assert reply.ok, reply.message
        job = c.wait_for(lambda: (j := c.jobs()[ids[0]]).state == "interrupted" and j, 30, "the job to be stopped")
        assert "aborted by the operator" in job.reason, job.reason
        time.sleep(1.0)
        assert emu.status == "running", emu.stop_reason
        c.stop_emulator()
        robot = robot_log(emu)
        assert robot.held_runs().sum() >= 3
        for a, b, use in robot.usage_from_rests(ROBOT):
            assert use.within(), f"rows {a}..{b}: {use}"
        # it stayed where it stood: from the injected hold on (0.3 s: the first run of 40 held
        # cycles; a loaded host adds holds of its own, once 18 cycles on the transfer), the
        # commands do not move
        ten = np.convolve(robot.late.astype(int), np.ones(40, int), "valid") == 40
        assert ten.any(), "the injected 0.3 s hold is not in the robot's log"
        first = int(np.flatnonzero(ten)[0])
        assert np.abs(robot.cmd[first:] - robot.cmd[first]).max() < 1e-9


def _interrupted_by_the_operator(c: Cell, emu, ids: list[int]):
    """The job ends interrupted by the operator's abort and the robot still runs RSI (no
    watchdog tripped): what it received (the emulator stopped and its log read)."""
    job = c.wait_final(ids, timeout=60)[ids[0]]
    assert job.state == "interrupted" and "aborted by the operator" in job.reason, job.reason
    time.sleep(0.5)
    assert emu.status == "running", emu.stop_reason
    c.stop_emulator()
    return robot_log(emu)


def test_a_hold_at_the_first_sample_of_an_abort_stop_is_rejoined_from_that_rest(tmp_path):
    """The operator aborts mid-deposit and the robot misses the stop's first sample (the first
    reply turning the laser off is lost, 0.1 s of replies with it): it holds the last deposit
    command, and the stop goes on from that rest — every start from a rest within the limits
    the robot saw, the emulator's watchdogs untripped — and the course ends interrupted."""
    with Cell(tmp_path) as c:
        emu = c.start_all(["--stall-at-laser-off", "--stall-kind", "replies", "--stall-for", "0.1"], log=True)
        ids = c.enqueue([(1, 8)])
        c.resume()
        c.wait_deposit(beyond=0.1)
        reply = c.call("abort")
        assert reply.ok and "stopping along the course" in reply.message, reply.message
        robot = _interrupted_by_the_operator(c, emu, ids)
    assert "held for several cycles before the first sample of the stop" in (tmp_path / "daemon.log").read_text()
    for a, b, use in robot.usage_from_rests(ROBOT):
        assert use.within(), f"rows {a}..{b}: {use}"
    # the injected hold: 0.1 s of lost replies (25 cycles; a loaded host's own holds are shorter)
    twenty = np.convolve(robot.late.astype(int), np.ones(20, int), "valid") == 20
    assert twenty.any(), "the injected 0.1 s hold is not in the robot's log"
    end = int(np.flatnonzero(twenty)[0]) + 20
    while end < len(robot.late) and robot.late[end]:
        end += 1
    # the stop went on after the hold (the robot moved on from where it held, then came to rest)
    after = robot.cmd[end:]
    assert np.abs(after - robot.cmd[end - 1]).max() > 10 * QUANT
    assert np.abs(np.diff(after[-25:], axis=0)).max() < 4 * QUANT


def test_an_abort_while_the_robot_is_silent_mid_deposit_keeps_it_where_it_stands(tmp_path):
    """The link goes silent for 0.3 s mid-deposit (no packet, no reply: the robot holds the
    last command it took) and the operator aborts meanwhile, so the stop is spliced in from
    the motion while the robot already stands. When the packets come back the robot has held
    right after the last sample kept before that stop: the stop is to stay there, checked from
    that rest. Before, the daemon found nothing to rejoin and sent the stop on at the speed the
    robot no longer had (``benchmarks/abort_latency.py`` under load: A6 jerk 4384 rad/s³, the
    emulator's watchdog stopped RSI)."""
    with Cell(tmp_path) as c:
        emu = c.start_all(["--stall-after-laser", "1.0", "--stall-kind", "link", "--stall-for", "0.3"], log=True)
        ids = c.enqueue([(1, 8)])
        c.resume()
        c.wait_deposit()

        def silent():
            a = c.status().rsi.packets
            time.sleep(0.02)  # 5 cycles
            return c.status().rsi.packets == a

        c.wait_for(silent, 30, "the link to go silent")
        reply = c.call("abort")
        assert reply.ok, reply.message
        robot = _interrupted_by_the_operator(c, emu, ids)
    log = (tmp_path / "daemon.log").read_text()
    assert "the robot held right before the stop spliced in while it moved" in log
    for a, b, use in robot.usage_from_rests(ROBOT):
        assert use.within(), f"rows {a}..{b}: {use}"
    # it stayed where it stood: from the silence (the first run of 60 cycles the robot held) on,
    # the commands do not move
    ten = np.convolve(robot.late.astype(int), np.ones(60, int), "valid") == 60
    assert ten.any(), "the injected 0.3 s silence is not in the robot's log"
    first = int(np.flatnonzero(ten)[0])
    assert np.abs(robot.cmd[first:] - robot.cmd[first]).max() < 1e-9


def test_a_robot_lost_while_its_course_is_being_stopped_leaves_no_job_executing(tmp_path):
    """The operator aborts mid-deposit and the robot goes silent during the stop (e-stop,
    cable): the course ends interrupted, saying both, with its record — it was left
    'executing' for ever (the fault campaign's 'axes blocked' row: data lost 1)."""
    with Cell(tmp_path) as c:
        emu = c.start_all()
        ids = c.enqueue([(3, 7)])
        c.resume()
        c.wait_deposit()
        assert c.call("abort").ok
        emu.proc.kill()  # during the stop along the course
        job = c.wait_final(ids, timeout=60)[ids[0]]
        assert job.state == "interrupted", job.reason
        assert "aborted by the operator" in job.reason and "stopped sending RSI packets" in job.reason, job.reason
        rec = c.record(job)
        assert rec["outcome"] == "interrupted" and rec["interrupted_at_s"] == job.interrupted_at_s


def test_a_full_records_disk_is_a_fault_and_nothing_stays_executing(tmp_path):
    """The records directory fills up mid-course (a 160 kB tmpfs): the course is laid, its job is
    never left 'executing' nor called 'done', the daemon faults and holds after it."""
    records = tmp_path / "records"
    records.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=160k", "tmpfs", str(records)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here (needs root): {r.stderr.decode().strip()}")
    try:
        with Cell(tmp_path) as c:
            c.start_all()
            ids = c.enqueue([(1, 8), (1, 6)])
            c.resume()
            first = c.wait_final(ids[:1], timeout=60)[ids[0]]
            assert first.state == "deviated" and "could not be written" in first.reason, first.reason
            st = c.wait_for(lambda: (s := c.status()).fault_kind == "record" and s, 10, "the record fault")
            assert "No space left" in st.fault and st.paused
            time.sleep(1.0)
            assert c.jobs()[ids[1]].state in ("queued", "planning", "ready")  # held after the course
            assert not c.call("resume").ok  # the fault must be reset first
    finally:
        subprocess.run(["umount", "-l", str(records)], capture_output=True)
