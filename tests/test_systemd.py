"""The systemd side of a cell: sd_notify (READY, STATUS, WATCHDOG, STOPPING) from the real
daemon and planner processes, and the unit files as ``systemd-analyze verify`` sees them."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import socket
import subprocess
import tempfile
import threading
import time
import uuid
from pathlib import Path

import pytest

from layla_planner.messages import CurrentCourse, RsiHealth, Status
from layla_planner.notify import Notifier, socket_address, watchdog_interval
from layla_daemon.executor import WAITING_FOR_OPERATOR
from layla_daemon.service import status_line
from layla_tools.localcell import Cell

ROOT = Path(__file__).resolve().parents[1]
UNITS = ROOT / "systemd"


# --- the notify function ---------------------------------------------------------------------------
def _receiver(address: str | bytes) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(address)
    s.settimeout(2.0)
    return s


def test_notify_reaches_an_abstract_socket():
    name = f"layla-test-{uuid.uuid4().hex}"
    rx = _receiver(b"\0" + name.encode())
    try:
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.enabled and n.address == b"\0" + name.encode()
        assert n.ready("holding: waiting\nfor the operator")
        assert rx.recv(4096) == b"READY=1\nSTATUS=holding: waiting for the operator"  # one line per field
        assert not n.status("holding: waiting\nfor the operator"), "an unchanged STATUS is not sent again"
        assert n.status("laying L1 C3")
        assert rx.recv(4096) == b"STATUS=laying L1 C3"
        assert n.ping() and rx.recv(4096) == b"WATCHDOG=1"
        assert n.stopping() and rx.recv(4096) == b"STOPPING=1"
        n.close()
    finally:
        rx.close()


def test_notify_reaches_a_socket_path_and_never_blocks(tmp_path):
    path = str(tmp_path / "n.sock") if len(str(tmp_path)) < 90 else tempfile.mktemp(prefix="ln", dir="/tmp")
    rx = _receiver(path)
    try:
        n = Notifier({"NOTIFY_SOCKET": path})
        assert n.send(STATUS="x") and rx.recv(4096) == b"STATUS=x"
        # nobody reads: the socket fills up; sending must neither block nor raise
        t0 = time.perf_counter()
        sent = [n.ping() for _ in range(5000)]
        assert time.perf_counter() - t0 < 2.0
        assert sent[0] and not sent[-1], "a full socket drops the message (MSG_DONTWAIT)"
        n.close()
    finally:
        rx.close()
    # the listener went away: still no exception
    assert not Notifier({"NOTIFY_SOCKET": path}).ping()


def test_notify_is_a_no_op_without_a_socket():
    n = Notifier({})
    assert not n.enabled and n.ping_period is None
    assert not n.ready("x") and not n.ping() and not n.stopping()
    assert socket_address("vsock:2:1") is None and socket_address("@") is None and socket_address("") is None
    assert not Notifier({"NOTIFY_SOCKET": "vsock:2:1"}).enabled


def test_watchdog_interval_from_the_environment():
    assert watchdog_interval({"WATCHDOG_USEC": "5000000"}) == 5.0
    assert watchdog_interval({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": str(os.getpid())}) == 5.0
    assert watchdog_interval({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "1"}, pid=2) is None  # not for us
    assert watchdog_interval({}) is None and watchdog_interval({"WATCHDOG_USEC": "0"}) is None
    assert watchdog_interval({"WATCHDOG_USEC": "soon"}) is None
    n = Notifier({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "3000000"})
    assert n.watchdog == 3.0 and n.ping_period == 1.5
    assert Notifier({"WATCHDOG_USEC": "3000000"}).ping_period is None, "no socket: no pings"


def test_status_line_says_what_the_daemon_does():
    holding = Status(
        state="disconnected", paused=True, holding_reason=WAITING_FOR_OPERATOR, message="waiting for the robot"
    )
    line = status_line(holding)
    assert line.startswith("holding: waiting for the operator") and line.endswith("; robot not connected")
    laying = Status(
        state="course",
        current=CurrentCourse(
            job_id=7,
            layer=1,
            course=3,
            source="x",
            phase="deposit",
            s=0.1,
            length=1.0,
            planned_speed=0.1,
            measured_speed=0.1,
            laser=0.0,
        ),
        rsi=RsiHealth(connected=True),
        queue={"queued": 2, "ready": 1, "done": 4},
    )
    assert status_line(laying) == "laying L1 C3 (job 7, deposit); queue: 2 queued, 1 ready"
    fault = Status(
        state="idle",
        paused=True,
        fault="robot connection lost",
        fault_kind="link",
        holding_reason="fault link: robot connection lost",
        rsi=RsiHealth(connected=True),
        planner="unreachable: no reply",
    )
    assert status_line(fault) == "holding: fault link: robot connection lost; planner unreachable: no reply"
    idle = Status(state="idle", message="next: L1 C6", rsi=RsiHealth(connected=True))
    assert status_line(idle) == "idle; queue empty", "not the last course's message"
    assert status_line(Status(state="transfer", message="moving home", rsi=RsiHealth(connected=True))) == "moving home"
    assert len(status_line(Status(state="stopping", message="x" * 500))) == 200


def test_watchdog_pings_stop_when_a_daemon_task_dies(tmp_path):
    """The pings say the loop runs *and* its tasks live: a task that failed ends them."""
    import asyncio

    from layla_daemon.service import Daemon
    from layla_planner.cell import default_cell

    name = f"layla-test-{uuid.uuid4().hex}"
    rx = _receiver(b"\0" + name.encode())
    rx.settimeout(0.0)
    d = Daemon(default_cell(), tmp_path / "records", tmp_path / "queue.sqlite")
    d.notifier = Notifier({"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "200000"})  # pings every 0.1 s

    async def fails_later():
        await asyncio.sleep(0.45)
        raise RuntimeError("executor bug")

    async def run():
        d._tasks = [
            asyncio.create_task(asyncio.sleep(60), name="status"),
            asyncio.create_task(fails_later(), name="executor"),
        ]
        t0 = time.monotonic()
        await asyncio.wait_for(d.watchdog_task(), 10.0)  # returns: no more pings
        for t in d._tasks:
            t.cancel()
        return time.monotonic() - t0

    took = asyncio.run(run())
    got = []
    while True:
        try:
            got.append(rx.recv(4096).decode())
        except BlockingIOError:
            break
    rx.close()
    pings = got.count("WATCHDOG=1")
    assert took >= 0.45 and 2 <= pings <= 6, (took, got)
    assert got[-1] == "STATUS=broken: the executor task failed: RuntimeError('executor bug')", got


# --- the real processes ---------------------------------------------------------------------------------
class Listener:
    """A datagram socket standing in for systemd's notify socket; records (time, fields)."""

    def __init__(self, path: str):
        self.path = path
        self.sock = _receiver(path)
        self.sock.settimeout(0.2)
        self.got: list[tuple[float, dict[str, str]]] = []
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except socket.timeout:
                continue
            fields = dict(line.split("=", 1) for line in data.decode().splitlines())
            with self._lock:
                self.got.append((time.monotonic(), fields))

    def messages(self) -> list[tuple[float, dict[str, str]]]:
        with self._lock:
            return list(self.got)

    def statuses(self) -> list[str]:
        return [f["STATUS"] for _, f in self.messages() if "STATUS" in f]

    def first(self, key: str, timeout: float, what: str = "") -> float:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            for t, f in self.messages():
                if key in f:
                    return t
            time.sleep(0.02)
        raise AssertionError(f"no {key} within {timeout} s {what}; got {self.messages()[-20:]}")

    def wait_status(self, pred, timeout: float, what: str) -> str:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            hit = next((s for s in self.statuses() if pred(s)), None)
            if hit:
                return hit
            time.sleep(0.05)
        raise AssertionError(f"no STATUS {what} within {timeout} s; got {self.statuses()}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.sock.close()


def _socket_path(work: Path, name: str) -> str:
    path = str(work / name)
    return path if len(path) < 100 else os.path.join(tempfile.mkdtemp(prefix="ln"), name)


def test_daemon_and_planner_notify_systemd(tmp_path):
    """READY=1 once the daemon serves (it answers status at once), STATUS= lines that follow what
    it does, WATCHDOG=1 at half the watchdog interval, STOPPING=1 on SIGTERM; the same for the
    planner."""
    d_sock, p_sock = _socket_path(tmp_path, "daemon.notify"), _socket_path(tmp_path, "planner.notify")
    daemon, planner = Listener(d_sock), Listener(p_sock)
    watchdog_s = 1.0
    try:
        with Cell(tmp_path) as c:
            c.start_planner(env={"NOTIFY_SOCKET": p_sock, "WATCHDOG_USEC": str(int(20e6))})
            c.start_daemon(wait=False, env={"NOTIFY_SOCKET": d_sock, "WATCHDOG_USEC": str(int(watchdog_s * 1e6))})
            t_ready = daemon.first("READY", 60, "from the daemon")
            st = c.status(timeout=3.0)  # serving: it answers right away
            assert st.cell == c.name and st.paused
            msgs = daemon.messages()
            before = [f for t, f in msgs if t < t_ready]
            assert any(f.get("STATUS", "").startswith("starting: ") for f in before), "start-up said nothing"
            ready = next(f for _, f in msgs if "READY" in f)
            assert ready["READY"] == "1"
            assert ready["STATUS"].startswith("holding: waiting for the operator"), ready
            assert "robot not connected" in ready["STATUS"]

            # the watchdog: pinged every 0.5 s from the daemon's loop; counted over 3 s with
            # bounds a loaded 2-core machine keeps
            t0 = time.monotonic()
            time.sleep(3.0)
            pings = [t for t, f in daemon.messages() if "WATCHDOG" in f and t0 <= t < t0 + 3.0]
            assert 3 <= len(pings) <= 9, f"{len(pings)} pings in 3 s (expected about 6)"

            # the robot connects: STATUS follows
            c.start_emulator_process()
            daemon.wait_status(
                lambda s: s.startswith("holding: waiting for the operator") and "robot not connected" not in s,
                30,
                "with the robot connected",
            )
            planner.first("READY", 30, "from the planner")
            assert planner.statuses()[0] == f"serving layla/{c.name}/plan: 0 planned, 0 failed"
            [job] = c.enqueue([(1, 6)])
            c.resume()
            laying = daemon.wait_status(lambda s: s.startswith(f"laying L1 C6 (job {job}, "), 60, "laying L1 C6")
            assert re.fullmatch(rf"laying L1 C6 \(job {job}, \w+\)(; .*)?", laying), laying
            jobs = c.wait_final([job], timeout=90)
            assert jobs[job].state in ("done", "deviated"), jobs[job].reason
            planner.wait_status(lambda s: s.endswith(": 1 planned, 0 failed"), 10, "counting the plan")
            pings_total = sum("WATCHDOG" in f for _, f in daemon.messages())

            assert c.stop("daemon") == 0  # SIGTERM
            assert c.stop("planner") == 0
        for who, listener in (("daemon", daemon), ("planner", planner)):
            msgs = listener.messages()
            stops = [i for i, (_, f) in enumerate(msgs) if "STOPPING" in f]
            assert stops, f"no STOPPING=1 from the {who}: {msgs[-5:]}"
            assert not any("READY" in f for _, f in msgs[stops[0] :]), who
        assert not [s for s in daemon.statuses() if s.startswith("broken")], "a clean stop is not a broken task"
        assert pings_total >= 10, "the daemon stopped pinging while laying"
    finally:
        daemon.close()
        planner.close()


# --- the unit files -------------------------------------------------------------------------------------
def _unit_keys(path: Path) -> dict[str, list[str]]:
    keys: dict[str, list[str]] = {}
    for line in path.read_text().splitlines():
        if "=" in line and not line.startswith(("#", ";", "[")):
            k, v = line.split("=", 1)
            keys.setdefault(k.strip(), []).append(v.strip())
    return keys


def test_units_are_notify_services_with_a_watchdog_and_pinning_in_drop_ins():
    from cli.main import build_parser

    parser = build_parser()
    for name in ("layla-daemon", "layla-planner"):
        keys = _unit_keys(UNITS / f"{name}.service")
        assert keys["Type"] == ["notify"] and keys["NotifyAccess"] == ["main"]
        assert keys["WatchdogSec"] and keys["User"] == ["layla"]
        assert "CPUAffinity" not in keys, "pinning is site-specific: the drop-in sets it"
        assert _unit_keys(UNITS / f"{name}.service.d" / "cpu.conf")["CPUAffinity"]
        argv = shlex.split(keys["ExecStart"][0])
        assert argv[0] == "/opt/layla/.venv/bin/layla"
        args = parser.parse_args(argv[1:])  # a command line the CLI accepts (argparse exits otherwise)
        assert args.cell == "/etc/layla/cell.toml"
    assert _unit_keys(UNITS / "layla-daemon.service.d" / "cpu.conf")["CPUAffinity"] == ["3"]


def _root_with_units(root: Path, extra_dropin: str | None = None) -> Path:
    """A root directory for ``systemd-analyze verify --root``: this machine's distribution units
    (sysinit.target & co., which every service depends on), our units and drop-ins where the
    install puts them, and an executable at the path ExecStart names (the install's virtualenv
    entry point; here a stub, the units are checked, not the program)."""
    shutil.copytree("/usr/lib/systemd/system", root / "usr/lib/systemd/system", symlinks=True)
    etc = root / "etc/systemd/system"
    shutil.copytree(UNITS, etc)
    if extra_dropin:
        (etc / "layla-daemon.service.d" / "zz-test.conf").write_text(extra_dropin)
    exe = root / "opt/layla/.venv/bin/layla"
    exe.parent.mkdir(parents=True)
    exe.write_text("#!/bin/sh\nexit 0\n")
    exe.chmod(0o755)
    return root


def _verify(root: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [
            "systemd-analyze",
            "verify",
            f"--root={root}",
            "layla-daemon.service",
            "layla-planner.service",
            "layla-router.service",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
@pytest.mark.skipif(
    not Path("/usr/lib/systemd/system/sysinit.target").exists(),
    reason="no distribution units (/usr/lib/systemd/system/sysinit.target) to verify against",
)
def test_units_pass_systemd_analyze_verify(tmp_path):
    root = _root_with_units(tmp_path / "root")
    r = _verify(root)
    assert r.returncode == 0 and r.stdout == "" and r.stderr == "", r.stdout + r.stderr
    # the check can fail: a misspelt key in a drop-in is reported (so ours were read and clean)
    bad = _root_with_units(tmp_path / "bad", "[Service]\nWatchdogSec=soon\nCPUAfinity=2\n")
    r = _verify(bad)
    out = r.stdout + r.stderr
    assert "zz-test.conf:2: Failed to parse sec value" in out and "Unknown key 'CPUAfinity'" in out, out
