"""An operator client that vanishes mid-command: SIGKILLed during a large signed ``layla enqueue``.

The daemon enqueues each message of an enqueue whole or not at all (a client that is gone
cannot leave half a message in the queue) and keeps answering the robot meanwhile. Judged by the
queue file and by what the robot took (the emulator's tick log)."""

from __future__ import annotations

import itertools
import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

from layla_planner.cell import load_cell
from layla_planner.laminate import index_laminate
from layla_planner.messages import LAID_STATES, CancelRequest, CourseSpec
from layla_tools.client import course_data, enqueue_requests
from layla_tools.localcell import Cell
from robot_view import demo_laid_once

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
from whole_laminate import write_laminate  # noqa: E402  (a sample's courses repeated as layers)


def jobs_in(queue: Path) -> int:
    with sqlite3.connect(f"file:{queue}?mode=ro", uri=True, timeout=5.0) as db:
        return db.execute("SELECT COUNT(*) FROM jobs").fetchone()[0]


def test_an_operator_killed_mid_enqueue_leaves_whole_messages_and_the_robot_served(tmp_path):
    from tlscerts import CertAuthority

    pki = CertAuthority(tmp_path / "pki")
    for cn in ("layla-daemon", "alice"):
        pki.issue(cn)
    with Cell(tmp_path) as c:
        base = c.cell_file.read_text()
        tls = '\n[zenoh]\ntls_ca = "{0}/ca.pem"\ntls_cert = "{0}/{1}.pem"\ntls_key = "{0}/{1}-key.pem"\n'
        ops = '\n[commands]\noperators = ["alice"]\n'
        c.cell_file.write_text(base + tls.format(pki.folder, "layla-daemon") + ops)
        c.cell = load_cell(c.cell_file)
        alice = tmp_path / "alice.toml"
        alice.write_text(base + tls.format(pki.folder, "alice") + ops)
        emu = c.start_all(log=True)
        c.resume()
        (first,) = c.enqueue([(1, 6)])
        c.wait_deposit(0.02, first)

        # a laminate of 2000 courses: a signed enqueue of several messages of up to 8 MiB
        big = tmp_path / "big.txt"
        write_laminate(REPO / "layla_planner" / "data" / "laminates" / "complexPath.txt", 2000, big)
        idx = index_laminate(big)
        specs = [CourseSpec(source=str(big), layer=l, course=k) for l in idx.layers() for k in idx.courses(l)]
        parts = [len(r.items) for r in enqueue_requests(load_cell(alice), course_data(specs, load_cell(alice)))]
        assert len(parts) >= 2, parts
        log = open(tmp_path / "client.log", "w")
        client = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "cli",
                "enqueue",
                str(big),
                "--file-order",
                "--cell",
                str(alice),
                "--timeout",
                "120",
            ],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=dict(os.environ, PYTHONPATH=str(REPO)),
        )
        # the moment the daemon stores the first message's courses, the client dies
        end = time.monotonic() + 120
        while (n_seen := jobs_in(c.queue)) <= 1 and client.poll() is None and time.monotonic() < end:
            time.sleep(0.005)
        client.send_signal(signal.SIGKILL)
        client.wait()
        assert client.returncode == -signal.SIGKILL, (client.returncode, (tmp_path / "client.log").read_text())
        assert 1 < n_seen < 1 + parts[0], n_seen  # caught mid-message
        # the daemon finishes what reached it; nothing more arrives
        last, still = jobs_in(c.queue), time.monotonic()
        while time.monotonic() - still < 3.0:
            time.sleep(0.2)
            if (n := jobs_in(c.queue)) != last:
                last, still = n, time.monotonic()
        assert last - 1 == parts[0], (last - 1, parts)  # the whole first message, not one course more or less
        assert last - 1 in itertools.accumulate(parts)
        daemon_log = (tmp_path / "daemon.log").read_text()
        assert len(re.findall(r"enqueue from .*operator 'alice'", daemon_log)) == 1, daemon_log[-2000:]

        # the daemon still answers: the operator cancels the rest, the first course was laid
        r = c.call("cancel", CancelRequest(all=True), timeout=60.0)
        assert len(r.ids) >= parts[0] - 3, r.message  # (one may be being laid)
        job = c.wait_final([first], 120)[first]
        assert job.state in LAID_STATES, job.reason
        assert emu.status == "running", emu.stop_reason  # the robot's RSI never timed out
        c.stop_emulator()

    # the robot's view: the course laid meanwhile is in its log exactly once, no limit broken
    demo_laid_once(emu, [(first, 1, 6)], (tmp_path / "daemon.log").read_text())
