"""Worker processes end with the process that started them: a SIGKILLed daemon or `layla plan`
leaves no worker idling with its memory (they used to, for ever)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

DAEMON_POOL = """
import os, sys
from layla_daemon.executor import record_pool
pool = record_pool()
print(*sorted({pool.submit(os.getpid).result() for _ in range(8)}), flush=True)
sys.stdin.read()
"""

PLAN_POOL = """
import os, sys
from layla_planner.batch import WorkerPool, _worker_ready
from layla_planner.cell import default_cell
pool = WorkerPool(2, default_cell())
print(*sorted({pool.executor.submit(_worker_ready).result() for _ in range(8)}), flush=True)
sys.stdin.read()
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie waiting for a reaper counts as gone
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.parametrize("script", [DAEMON_POOL, PLAN_POOL], ids=["daemon workers", "planning workers"])
def test_workers_end_when_their_parent_is_killed(script):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    p = subprocess.Popen(
        [sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        pids = [int(x) for x in p.stdout.readline().split()]
        assert pids and all(_alive(w) for w in pids) and p.pid not in pids
        p.send_signal(signal.SIGKILL)
        p.wait(10)
        deadline = time.monotonic() + 30.0  # the watch polls every second; a loaded host is slow
        while time.monotonic() < deadline and any(_alive(w) for w in pids):
            time.sleep(0.2)
        assert not any(_alive(w) for w in pids), f"workers {[w for w in pids if _alive(w)]} outlived their parent"
    finally:
        if p.poll() is None:
            p.kill()
