"""The robot's interlock inputs (``rsi.interlock_inputs``: ToolReady, LaserReady in its ``<Di>``),
end to end: daemon process, emulator on UDP, judged by what the robot received (its tick log)."""

from __future__ import annotations

import time

import numpy as np

from layla_tools.localcell import Cell

READY = (("Di", "ToolReady", "1"), ("Di", "LaserReady", "1"))


def _moved_deg(rows) -> float:
    """Largest change of the commanded axes over ``rows`` of the emulator's log, deg."""
    q = np.array([r.q_cmd for r in rows])
    return float(np.abs(q - q[0]).max()) if len(q) else 0.0


def test_a_course_waits_for_its_inputs_and_one_that_loses_them_is_stopped(tmp_path):
    with Cell(tmp_path) as c:
        c.start_planner()
        c.start_daemon()
        emu = c.start_emulator(inputs=(("Di", "ToolReady", "1"), ("Di", "LaserReady", "0")), log_capacity=200_000)
        c.wait_for(lambda: c.status().rsi.connected, 30, "the robot to connect")
        c.resume()
        (first,) = c.enqueue([(3, 7)])
        # LaserReady 0: the course waits, the robot does not move, every screen says why
        st = c.wait_for(lambda: "LaserReady" in (s := c.status()).message and s, 30, "the wait for LaserReady")
        assert st.inputs == {"ToolReady": 1, "LaserReady": 0}
        assert f"job {first}" in st.message
        n0 = len(emu.log())
        time.sleep(1.0)
        assert _moved_deg(emu.log()[n0:]) == 0.0, "the robot moved without its laser ready"
        assert c.jobs([first])[first].state == "ready"
        # ready: the course is laid
        emu.set_inputs(("Di", "LaserReady", "1"))
        jobs = c.wait_final([first], 120)
        assert jobs[first].state in ("done", "deviated"), jobs[first].reason

        # LaserReady drops mid-deposit: the course stops along its path and the daemon faults
        (second,) = c.enqueue([(1, 6)])
        c.wait_deposit(beyond=0.05, job_id=second)
        emu.set_inputs(("Di", "LaserReady", "0"))
        jobs = c.wait_final([second], 60)
        job = jobs[second]
        assert job.state == "interrupted", job.reason
        assert "LaserReady dropped" in job.reason and job.interrupted_at_s > 0.05, job.reason
        st = c.wait_for(lambda: (s := c.status()).fault_kind == "robot-input" and s, 10, "the fault")
        assert "LaserReady" in st.fault
        # the robot came to rest and holds: nothing more is commanded while the fault stands
        time.sleep(1.0)
        n1 = len(emu.log())
        time.sleep(1.0)
        assert _moved_deg(emu.log()[n1:]) == 0.0
        assert emu.status == "running", emu.stop_reason  # stopped by us, not by its watchdog
        r = c.call("resume")
        assert not r.ok and "'layla reset robot-input'" in r.message, r.message
