"""A cell on a network: router, daemon + robot, two planners and operators in four network namespaces.

Each namespace is its own host (own interfaces, own loopback); the router's namespace is joined
to each of the other three by a veth pair. Everything runs over mutual TLS with certificates
made here; nothing is mocked: real ``layla router``, ``layla daemon``, ``layla planner``, the RSI
emulator over UDP and the operators' ``layla`` commands. Judged by what the robot took (the
emulator's tick log) and by the daemon's queue file.

Needs root (``ip netns``); skipped, saying why, where namespaces cannot be made.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from layla_tools.localcell import EmulatorProcess
from layla_tools.processes import emulator_argv, free_udp_port, spawn, write_cell
from robot_view import demo_laid_once

REPO = Path(__file__).resolve().parents[1]
HOSTS = ("d", "p", "c")  # daemon + robot, the planners, client: each joined to the router's namespace
PORT = 7447


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=20)


def _why_no_netns() -> str:
    if sys.platform != "linux":
        return "network namespaces are Linux only"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    if os.geteuid() != 0:
        return "creating network namespaces needs root (ip netns add)"
    name = f"llprobe{os.getpid() % 100000}"
    r = _ip("netns", "add", name, check=False)
    if r.returncode != 0:
        return f"ip netns add is not permitted here: {r.stderr.strip()}"
    _ip("netns", "del", name, check=False)
    return ""


class Network:
    """Namespaces ``<tag>r`` (router), ``<tag>d``, ``<tag>p``, ``<tag>c``; host ``h`` is
    10.213.<i>.2, the router 10.213.<i>.1 on the pair to it."""

    def __init__(self, tag: str):
        self.tag = tag
        self.ns = {k: f"{tag}{k}" for k in ("r",) + HOSTS}
        self.made: list[str] = []

    def router_ip(self, host: str) -> str:
        return f"10.213.{HOSTS.index(host) + 1}.1"

    def up(self) -> None:
        for name in self.ns.values():
            _ip("netns", "add", name)
            self.made.append(name)
            _ip("-n", name, "link", "set", "lo", "up")
        r = self.ns["r"]
        for i, h in enumerate(HOSTS, 1):
            a, b = f"{self.tag}{h}0", f"{self.tag}{h}1"
            _ip("link", "add", a, "type", "veth", "peer", "name", b)
            _ip("link", "set", a, "netns", r)
            _ip("link", "set", b, "netns", self.ns[h])
            _ip("-n", r, "addr", "add", f"10.213.{i}.1/24", "dev", a)
            _ip("-n", self.ns[h], "addr", "add", f"10.213.{i}.2/24", "dev", b)
            _ip("-n", r, "link", "set", a, "up")
            _ip("-n", self.ns[h], "link", "set", b, "up")

    def down(self) -> None:
        for name in reversed(self.made):  # the veth pairs go with their namespaces
            _ip("netns", "del", name, check=False)
        self.made.clear()

    def argv(self, host: str, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns[host], *argv]


@pytest.fixture
def net():
    why = _why_no_netns()
    if why:
        pytest.skip(why)
    n = Network(f"ll{os.getpid() % 10000}")
    try:
        n.up()
        yield n
    finally:
        n.down()


def _cell_file(path: Path, base: str, connect: str, ca: Path, pki: Path, cn: str, token_file: str = "") -> Path:
    """The shared cell file ``base`` with this process's ``[zenoh]`` (client of the router at
    ``connect``, mutual TLS with ``cn``'s certificate in ``pki``, authority ``ca``)."""
    text = base + (
        f'\n[zenoh]\nmode = "client"\nconnect = ["{connect}"]\n'
        f'tls_ca = "{ca}"\ntls_cert = "{pki / (cn + ".pem")}"\ntls_key = "{pki / (cn + "-key.pem")}"\n'
        f'\n[commands]\noperators = ["alice"]\n' + (f'token_file = "{token_file}"\n' if token_file else "")
    )
    path.write_text(text)
    return path


class Procs:
    def __init__(self, work: Path, net: Network):
        self.work, self.net = work, net
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, host: str, argv: list[str]) -> subprocess.Popen:
        return spawn(self.procs, self.work, name, self.net.argv(host, argv), env={"PYTHONPATH": str(REPO)})

    def log(self, name: str) -> str:
        return (self.work / f"{name}.log").read_text(errors="replace")

    def wait_log(self, name: str, pattern: str, timeout: float) -> re.Match:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = re.search(pattern, self.log(name))
            if m:
                return m
            p = self.procs.get(name)
            if p is not None and p.poll() is not None:
                break
            time.sleep(0.1)
        raise AssertionError(f"no {pattern!r} in {name}.log within {timeout} s:\n{self.log(name)[-3000:]}")

    def stop(self, name: str, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int | None:
        p = self.procs.pop(name, None)
        if p is None:
            return None
        if p.poll() is None:
            p.send_signal(sig)
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        return p.returncode

    def stop_all(self) -> None:
        for name in ("emulator", "daemon", *[n for n in self.procs if n.startswith("planner")], "router"):
            self.stop(name)
        for name in list(self.procs):
            self.stop(name)


def layla(net: Network, host: str, *args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """A ``layla`` command on ``host`` (a one-shot client)."""
    return subprocess.run(
        net.argv(host, [sys.executable, "-m", "cli", *args]),
        capture_output=True,
        text=True,
        timeout=timeout,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )


def jobs_in(queue: Path) -> dict[int, tuple[int, int, str, str]]:
    """id → (layer, course, state, reason), read-only from the daemon's queue file."""
    db = sqlite3.connect(f"file:{queue}?mode=ro", uri=True, timeout=5.0)
    try:
        return {r[0]: r[1:] for r in db.execute("SELECT id, layer, course, state, reason FROM jobs")}
    finally:
        db.close()


@pytest.mark.xdist_group("netns")  # one set of namespaces at a time
def test_cell_over_tls_across_namespaces_with_operators_and_a_router_restart(net, tmp_path):
    from tlscerts import CertAuthority

    pki = tmp_path / "pki"
    ca = CertAuthority(pki)
    ca.issue("layla-router", [net.router_ip(h) for h in HOSTS])
    for cn in ("layla-daemon", "layla-planner", "alice", "mallory"):
        ca.issue(cn)
    other = tmp_path / "other-pki"  # a certificate of another authority: not admitted at all
    CertAuthority(other, "someone else's CA").issue("eve")

    rsi_port = free_udp_port()
    queue = tmp_path / "queue.sqlite"
    write_cell(tmp_path / "base.toml", "press1", rsi_port, tmp_path / "records", queue)
    base = (tmp_path / "base.toml").read_text()
    ep = {h: f"tls/{net.router_ip(h)}:{PORT}" for h in HOSTS}
    no_token = str(tmp_path / "office" / "operator.token")  # the office has no token file: identity only
    ca_pem = pki / "ca.pem"
    cells = {
        "daemon": _cell_file(tmp_path / "daemon.toml", base, ep["d"], ca_pem, pki, "layla-daemon"),
        "planner": _cell_file(tmp_path / "planner.toml", base, ep["p"], ca_pem, pki, "layla-planner"),
        "alice": _cell_file(tmp_path / "alice.toml", base, ep["c"], ca_pem, pki, "alice", no_token),
        "mallory": _cell_file(tmp_path / "mallory.toml", base, ep["c"], ca_pem, pki, "mallory", no_token),
        # the cell's authority, but her certificate is signed by another one
        "eve": _cell_file(tmp_path / "eve.toml", base, ep["c"], ca_pem, other, "eve", no_token),
    }
    router_cell = tmp_path / "router.toml"
    router_cell.write_text(
        f'[zenoh]\ntls_ca = "{pki / "ca.pem"}"\ntls_cert = "{pki / "layla-router.pem"}"\n'
        f'tls_key = "{pki / "layla-router-key.pem"}"\n'
    )
    py = sys.executable
    router_argv = [py, "-m", "cli", "router", "--listen", f"tls/0.0.0.0:{PORT}", "--cell", str(router_cell)]
    P = Procs(tmp_path, net)
    try:
        # plain TCP off loopback: the router and the daemon refuse to start
        r = layla(net, "r", "router", "--listen", f"tcp/0.0.0.0:{PORT}")
        assert r.returncode == 2 and "refuses to run unprotected" in r.stderr and "--insecure" in r.stderr, r
        P.start("router", "r", router_argv)
        P.wait_log("router", r"listening on tls/0\.0\.0\.0:7447 \(mutual TLS", 30)
        P.start(
            "daemon",
            "d",
            [
                py,
                "-m",
                "cli",
                "daemon",
                "--cell",
                str(cells["daemon"]),
                "--records",
                str(tmp_path / "records"),
                "--realtime",
                "50",
            ],
        )
        # two planners on the planner host: the daemon spreads the layer over both
        for name in ("planner1", "planner2"):
            P.start(name, "p", [py, "-m", "cli", "planner", "--cell", str(cells["planner"])])
        P.wait_log("daemon", r"daemon for cell 'press1'", 60)  # then the robot's RSI program starts
        emu_csv = tmp_path / "emulator.csv"
        emu = EmulatorProcess(
            P.start("emulator", "d", emulator_argv(rsi_port, ["--log", str(emu_csv)])),
            emu_csv,
            tmp_path / "emulator.log",
        )
        P.wait_log("router", r"certificate 'layla-daemon'", 60)
        P.wait_log("router", r"certificate 'layla-planner'", 60)
        planners = {
            P.wait_log(n, r"planner (\S+) for cell 'press1' serving", 60).group(1) for n in ("planner1", "planner2")
        }
        P.wait_log("daemon", r"planner-joined: .*\(2 in all\)", 60)

        # status is open: mallory (a certificate of the cell, not an operator) may watch
        end = time.monotonic() + 60
        while True:
            st = layla(net, "c", "status", "--once", "--cell", str(cells["mallory"]), "--timeout", "10")
            if st.returncode == 0 or time.monotonic() > end:
                break
        assert st.returncode == 0, st.stderr
        # … but not move the robot: refused, saying why, and the daemon logs who tried
        r = layla(net, "c", "enqueue", "demo", "--layer", "1", "--cell", str(cells["mallory"]), "--timeout", "10")
        assert r.returncode == 1, (r.stdout, r.stderr)
        assert "'mallory' is not an operator of this cell" in r.stderr, r.stderr
        r = layla(net, "c", "resume", "--cell", str(cells["mallory"]), "--timeout", "10")
        assert r.returncode == 1 and "'mallory' is not an operator" in r.stderr, r.stderr
        P.wait_log("daemon", r"refused enqueue from .*: enqueue refused: 'mallory' is not an operator", 10)
        P.wait_log("daemon", r"refused resume from .*'mallory' is not an operator", 10)
        assert jobs_in(queue) == {}
        # a certificate of another authority does not even get onto the bus
        r = layla(net, "c", "status", "--once", "--cell", str(cells["eve"]), "--timeout", "5")
        assert r.returncode != 0 and "cannot reach the zenoh router" in r.stderr, r.stderr

        # alice, an operator, enqueues a layer and says go
        r = layla(net, "c", "enqueue", "demo", "--layer", "1", "--cell", str(cells["alice"]), "--timeout", "20")
        assert r.returncode == 0, r.stderr
        ids = [int(x) for x in re.findall(r"\d+", r.stdout.rsplit("job(s)", 1)[1])]
        ids = list(range(ids[0], ids[-1] + 1))
        assert len(ids) == 3
        P.wait_log("daemon", r"enqueue from .*operator 'alice'", 10)
        r = layla(net, "c", "resume", "--cell", str(cells["alice"]), "--timeout", "10")
        assert r.returncode == 0, r.stderr
        P.wait_log("daemon", r"resume from .*operator 'alice'", 10)

        # mid-layer (the second course being laid) the router dies and comes back
        second = ids[1]
        P.wait_log("daemon", rf"course-started job {second}:", 120)
        assert P.stop("router", signal.SIGKILL) is not None
        time.sleep(2.0)
        P.start("router2", "r", router_argv)
        P.wait_log("router2", r"certificate 'layla-daemon'", 30)
        P.wait_log("router2", r"certificate 'layla-planner'", 30)

        # everything reconnected: alice enqueues one more course, the planner plans it, it is laid
        r = layla(
            net,
            "c",
            "enqueue",
            "demo",
            "--layer",
            "3",
            "--course",
            "5",
            "--cell",
            str(cells["alice"]),
            "--timeout",
            "20",
        )
        assert r.returncode == 0, r.stderr
        extra = int(re.findall(r"\d+", r.stdout.rsplit("job(s)", 1)[1])[0])
        ids.append(extra)
        end = time.monotonic() + 180
        while time.monotonic() < end:
            jobs = jobs_in(queue)
            if all(jobs.get(i, (0, 0, ""))[2] in ("done", "deviated", "failed", "interrupted") for i in ids):
                break
            time.sleep(0.5)
        # every course laid within tolerance; on a loaded machine a course may be "deviated",
        # only when the robot itself held cycles (late replies) during it
        for i in ids:
            state, reason = jobs[i][2], jobs[i][3]
            assert state == "done" or (state == "deviated" and re.search(r"[1-9]\d* late cycle", reason)), (i, jobs[i])
        assert emu.status == "running"  # the robot never stopped RSI (no timeout, no limit)
        P.stop("emulator")
    finally:
        P.stop_all()

    # the robot's view: each course of the layer, and the one after the restart, laid exactly once
    daemon_log = (tmp_path / "daemon.log").read_text()
    demo_laid_once(emu, [(i, jobs[i][0], jobs[i][1]) for i in ids], daemon_log)
    # both planners planned courses of it, each course once (the queue's history says who)
    db = sqlite3.connect(f"file:{queue}?mode=ro", uri=True, timeout=5.0)
    try:
        ready = db.execute("SELECT job_id, reason FROM transitions WHERE to_state = 'ready'").fetchall()
    finally:
        db.close()
    by = {i: re.match(r"planned by (\S+) in ", reason).group(1) for i, reason in ready}
    assert len(ready) == len(by) == len(ids) and set(by) == set(ids), ready
    assert set(by.values()) == planners, (by, planners)
    # the operators' identities as the router saw them
    assert "certificate 'alice'" in P.log("router") and "certificate 'mallory'" in P.log("router")


def test_status_all_lists_every_cell_on_the_router(tmp_path):
    """Two cells' daemons, clients of one router (loopback: no TLS needed), and an office
    client that names neither: ``layla status --all`` lists both, each with its state, and
    ``layla view --live --cell press2`` follows one by its name."""
    py = sys.executable
    router_port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{router_port}"
    procs: dict[str, subprocess.Popen] = {}
    env = {"PYTHONPATH": str(REPO)}
    files = {}
    for name in ("press1", "press2", "office"):
        write_cell(
            tmp_path / f"{name}.base", name, free_udp_port(), tmp_path / name / "records", tmp_path / name / "q.sqlite"
        )
        f = tmp_path / f"{name}.toml"
        f.write_text((tmp_path / f"{name}.base").read_text() + f'\n[zenoh]\nmode = "client"\nconnect = ["{ep}"]\n')
        files[name] = f

    def status_all() -> subprocess.CompletedProcess:
        return subprocess.run(
            [py, "-m", "cli", "status", "--all", "--cell", str(files["office"])],
            capture_output=True,
            text=True,
            timeout=60,
            env=dict(os.environ, **env),
        )

    try:
        spawn(procs, tmp_path, "router", [py, "-m", "cli", "router", "--listen", ep], env=env)
        for name in ("press1", "press2"):
            spawn(procs, tmp_path, name, [py, "-m", "cli", "daemon", "--cell", str(files[name])], env=env)
        planner = spawn(
            procs, tmp_path, "planner", [py, "-m", "cli", "planner", "--cell", str(files["press1"])], env=env
        )
        end = time.monotonic() + 90
        # each `layla status --all` is a process start: first the logs say the three serve
        served = {"press1": "daemon for cell 'press1'", "press2": "daemon for cell 'press2'", "planner": "serving"}
        while time.monotonic() < end and not all(
            (tmp_path / f"{n}.log").exists() and text in (tmp_path / f"{n}.log").read_text()
            for n, text in served.items()
        ):
            time.sleep(0.2)
        while True:
            r = status_all()
            if (r.stdout.count("\n") >= 2 and "planners" in r.stdout) or time.monotonic() > end:
                break
            time.sleep(0.5)
        lines = r.stdout.splitlines()
        assert [ln.split()[0] for ln in lines] == ["press1", "press2"], (r.stdout, r.stderr)
        # each line says what that daemon does: no robot connected, holding, empty queue
        assert all(" disconnected (paused) " in ln and "RSI DOWN" in ln and "queue empty" in ln for ln in lines), lines
        # … and which planners serve it: press1's one (host-pid), none for press2
        assert lines[0].endswith(f"| planners {socket.gethostname()}-{planner.pid}"), lines[0]
        assert lines[1].endswith("| NO PLANNER"), lines[1]

        # the office follows any cell by its name: `view --live --cell press2`, the bus settings
        # from the office's own file ($LAYLA_CELL)
        def view(name: str) -> subprocess.CompletedProcess:
            return subprocess.run(
                [py, "-m", "cli", "view", "--live", "--cell", name, "--port", "0", "--duration", "2"],
                capture_output=True,
                text=True,
                timeout=120,
                env=dict(os.environ, **env, LAYLA_CELL=str(files["office"])),
            )

        r = view("press2")
        assert r.returncode == 0, r.stderr
        assert "layla view: following cell 'press2' (" in r.stderr and "live view of cell press2" in r.stdout, r
        r = view("press9")  # nobody of that name: the view says so and which cells there are
        assert r.returncode == 0, r.stderr
        assert "no daemon of cell 'press9' answers yet" in r.stderr, r.stderr
        assert "cells that answer: press1, press2" in r.stderr, r.stderr
    finally:
        stop = {n: p for n, p in procs.items()}
        for names in (("planner", "press1", "press2"), ("router",)):  # the router once they are gone
            ending = [p for n in names if (p := stop.get(n)) is not None and p.poll() is None]
            for p in ending:
                p.send_signal(signal.SIGTERM)
            for p in ending:
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    # nobody answers: a clear error, not an empty list
    r = status_all()
    assert r.returncode != 0 and "cannot reach the zenoh router" in r.stderr, r.stderr


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
