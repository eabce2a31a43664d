"""A planner farm: several real planner processes serve one cell's daemon (peer mode, loopback).

The daemon spreads its look-ahead over the planners whose liveliness tokens it sees; a planner
killed mid-plan costs a re-plan by another, nothing lost, nothing laid twice. Judged by the
queue's history (who planned what, when) and by what the robot took (the emulator's tick log).
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from layla_daemon.queue import CourseQueue
from layla_planner.messages import LAID_STATES
from layla_tools.localcell import Cell
from robot_view import demo_laid_once

ITEMS = [(1, 6), (1, 7), (1, 8), (3, 5), (3, 6), (3, 7)]  # the whole demo laminate, in order


def name_of(pid: int) -> str:
    """A planner's name (its liveliness token) as :func:`layla_planner.service.planner_name` makes it."""
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", socket.gethostname()) + f"-{pid}"


def planned_by(history) -> list[str]:
    """The planners a job's history says planned it (each ``ready`` transition)."""
    return [m.group(1) for t in history if t.to_state == "ready" and (m := re.match(r"planned by (\S+) in ", t.reason))]


def test_two_planners_share_the_laminate_and_a_killed_one_costs_a_replan(tmp_path):
    with Cell(tmp_path) as c:
        a = name_of(c.start_planner(name="planner").pid)
        pb = c.start_planner(name="planner2")
        b = name_of(pb.pid)
        c.start_daemon()
        emu = c.start_emulator_process(log=True)
        c.wait_for(lambda: sorted(c.status().planners) == sorted([a, b]), 60, "both planners seen by the daemon")
        # `layla status` names them
        out = subprocess.run(
            [sys.executable, "-m", "cli", "status", "--once", "--cell", str(c.cell_file)],
            capture_output=True,
            text=True,
            timeout=60,
            env=dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1])),
        )
        assert out.returncode == 0 and f"| planners {', '.join(sorted([a, b]))}" in out.stdout, (out.stdout, out.stderr)
        # two courses, planned at once by the two planners while the robot holds
        ids = c.enqueue(ITEMS[:2])
        c.wait_for(lambda: all(j.state == "ready" for j in c.jobs(ids).values()), 60, "both courses planned")
        # b freezes (alive for the bus until its link's lease runs out, about 10 s; never
        # answering) and the rest of the laminate comes: the planner idle longest gets the next
        # course, so b gets the third (look-ahead 3) or, once the robot lays the first, the fourth
        os.kill(pb.pid, signal.SIGSTOP)
        ids += c.enqueue(ITEMS[2:])
        c.resume()

        def held_by_b():
            held = [j for j in c.jobs(ids).values() if j.state == "planning" and j.reason == f"sent to planner {b}"]
            return held[0].id if held else None

        victim = c.wait_for(held_by_b, 60, "a course sent to the frozen planner b")
        time.sleep(1.0)
        assert held_by_b() == victim  # b holds it: the request is in b's hands, unanswered
        assert c.stop("planner2", kill=True) == -signal.SIGKILL  # dies mid-plan

        jobs = c.wait_final(ids, 240)
        for i in ids:
            assert jobs[i].state in LAID_STATES, (i, jobs[i].reason)
        st = c.wait_for(lambda: (s := c.status()).planners == [a] and s, 30, "the daemon to see b gone")
        assert st.planner.startswith("ok: 1 planner: " + a), st.planner
        c.stop_emulator()
        daemon_log = (tmp_path / "daemon.log").read_text()

    q = CourseQueue(c.queue)
    try:
        hist = {i: q.history(i) for i in ids}
    finally:
        q.close()
    by = {i: planned_by(hist[i]) for i in ids}
    assert all(len(p) == 1 for p in by.values()), by  # each course planned (and stored) once
    assert {p[0] for p in by.values()} == {a, b}, by  # both planners planned courses
    # the killed planner's course: sent to b, given back to the queue when b died, planned by a
    sent = [t.reason for t in hist[victim] if t.to_state == "planning"]
    assert sent[0] == f"sent to planner {b}" and sent[-1] == f"sent to planner {a}", sent
    back = [t for t in hist[victim] if t.from_state == "planning" and t.to_state == "queued"]
    assert len(back) == 1 and f"planner {b}" in back[0].reason, [t.reason for t in hist[victim]]
    assert by[victim] == [a]
    assert re.search(rf"planner-left: planner {re.escape(b)} is gone \(1 left\)", daemon_log), daemon_log[-3000:]

    # the robot's view: every course laid exactly once, in queue order (whichever was planned first)
    starts = demo_laid_once(emu, [(i, layer, course) for i, (layer, course) in zip(ids, ITEMS)], daemon_log)
    assert list(starts.values()) == sorted(starts.values()), starts
