"""The Zenoh bus layer with real processes on loopback (no threads standing in for processes).

The pytest process itself never opens a Zenoh session (it spawns the subprocesses, and one must
not fork after opening a session); every session lives in a fresh interpreter.
"""

from __future__ import annotations

import itertools
import json
import os
import queue
import re
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
import zenoh

from layla_planner import bus
from layla_planner.bus import BusConfigError, Keys, endpoints, rendezvous_endpoints
from layla_planner.cell import ZenohConfig

REPO = Path(__file__).resolve().parents[1]
_counter = itertools.count()


def unique_cell() -> str:
    return f"t{os.getpid()}x{next(_counter)}x{time.monotonic_ns() % 100000}"


# --- scripts run in their own interpreters --------------------------------------------------
COMMON = textwrap.dedent("""
    import json, os, sys, threading, time
    import msgspec
    from layla_planner.bus import (BusReplyError, BusTimeout, Keys, call, pack, request, serve,
                                   session, unpack)
    from layla_planner.cell import ZenohConfig

    class Echo(msgspec.Struct):
        seq: int
        text: str

    class EchoReply(msgspec.Struct):
        seq: int
        text: str
        pid: int

    class Status(msgspec.Struct):
        seq: int
        state: str

    cell, cfg_file, role = sys.argv[1], sys.argv[2], sys.argv[3]
    cfg = ZenohConfig(config_file=cfg_file or None)
    keys = Keys(cell)
""")

SERVER = COMMON + textwrap.dedent("""
    run_s = float(sys.argv[4])
    stop = threading.Event()

    def echo(b):
        m = unpack(b, Echo)
        return pack(EchoReply(m.seq, m.text.upper(), os.getpid()))

    def fail(b):
        raise ValueError("course 7 not found in flat.txt")

    def do_stop(b):
        threading.Timer(0.3, stop.set).start()  # the reply goes out before the session closes
        return pack("stopping")

    seq = 0
    with session(cfg, cell=cell, role=role) as s:
        served = [serve(s, keys.cmd("echo"), echo), serve(s, keys.cmd("fail"), fail),
                  serve(s, keys.cmd("stop"), do_stop), serve(s, keys.plan, echo)]
        pub = s.declare_publisher(keys.status)
        print("ready", s.info.zid(), flush=True)
        t_end = time.monotonic() + run_s
        while not stop.is_set() and time.monotonic() < t_end:
            pub.put(pack(Status(seq, "idle")))
            seq += 1
            stop.wait(0.02)
        t_stop = time.time()
    print("closed", json.dumps({"published": seq, "t_stop": t_stop, "t_closed": time.time()}),
          flush=True)
""")

CLIENT = COMMON + textwrap.dedent("""
    action, timeout = sys.argv[4], float(sys.argv[5])
    out = {}
    t0 = time.monotonic()
    with session(cfg, cell=cell, role=role) as s:
        if action == "full":
            got = []
            sub = s.declare_subscriber(keys.status, lambda smp: got.append(
                unpack(smp.payload.to_bytes(), Status)))
            r = call(s, keys.cmd("echo"), Echo(41, "lay course 3"), EchoReply, timeout)
            out["echo"] = [r.seq, r.text, r.pid]
            try:
                request(s, keys.cmd("fail"), b"", timeout)
            except BusReplyError as e:
                out["fail"] = str(e)
            t = time.monotonic()
            while len(got) < 10 and time.monotonic() - t < 5:
                time.sleep(0.02)
            out["status"] = [g.seq for g in got]
            out["status_state"] = sorted({g.state for g in got})
            sub.undeclare()
            out["stop"] = unpack(request(s, keys.cmd("stop"), b"", timeout), str)
        elif action in ("plan", "echo"):
            key = keys.plan if action == "plan" else keys.cmd("echo")
            try:
                r = call(s, key, Echo(7, "plan me"), EchoReply, timeout)
                out["reply"] = [r.seq, r.text, r.pid]
            except BusTimeout as e:
                out["timeout"] = str(e)
        elif action == "get":
            # a plain query (the querier declared first, as request() does), whatever the
            # router lets through: the replies and how long it took
            querier = s.declare_querier(keys.cmd("echo"))
            time.sleep(0.5)
            t = time.monotonic()
            replies = list(s.get(keys.cmd("echo"), payload=pack(Echo(7, "get")), timeout=timeout))
            out["get_elapsed"] = time.monotonic() - t
            out["replies"] = [unpack(r.ok.payload.to_bytes(), EchoReply).text if r.ok is not None
                              else f"error: {r.err.payload.to_string()}" for r in replies]
            querier.undeclare()
        elif action == "timeout":
            try:
                request(s, keys.cmd("queue"), b"", timeout)
                out["unexpected"] = "got a reply"
            except BusTimeout as e:
                out["timeout"] = str(e)
        out["elapsed"] = time.monotonic() - t0
        out["zid"] = str(s.info.zid())
    out["t_closed"] = time.time()
    print(json.dumps(out), flush=True)
""")


_ANSI = re.compile(r"\x1b\[[0-9;]*m")


class Proc:
    """A subprocess with its stdout lines collected by a reader thread."""

    def __init__(self, script: str, *args: str, rust_log: str = "error"):
        env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""), RUST_LOG=rust_log)
        self.p = subprocess.Popen(
            [sys.executable, "-c", script, *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            cwd=REPO,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.err: list[str] = []
        self.out: list[str] = []  # every stdout line (Zenoh's log goes to stdout too)
        threading.Thread(target=self._read, args=(self.p.stdout, self._out), daemon=True).start()
        threading.Thread(target=self._read, args=(self.p.stderr, self.err.append), daemon=True).start()

    def _out(self, line: str) -> None:
        self.out.append(line)
        self.lines.put(line)

    def log_has(self, pattern: str, timeout: float = 10.0) -> bool:
        """Whether a stdout or stderr line (ANSI colours removed) matches ``pattern`` (regex)
        within ``timeout`` s."""
        rx = re.compile(pattern)
        end = time.monotonic() + timeout
        while True:
            if any(rx.search(_ANSI.sub("", ln)) for ln in (*self.out, *self.err)):
                return True
            if time.monotonic() >= end:
                return False
            time.sleep(0.05)

    @staticmethod
    def _read(stream, sink):
        for line in stream:
            sink(line.rstrip("\n"))

    def line(self, prefix: str = "", timeout: float = 10.0) -> str:
        end = time.monotonic() + timeout
        while True:
            try:
                ln = self.lines.get(timeout=max(end - time.monotonic(), 0.01))
            except queue.Empty:
                raise AssertionError(
                    f"no {prefix!r} line within {timeout} s; rc={self.p.poll()} stderr={self.err[-20:]}"
                ) from None
            if ln.startswith(prefix):
                return ln

    def json(self, timeout: float = 15.0) -> dict:
        return json.loads(self.line("{", timeout))

    def wait(self, timeout: float) -> int:
        try:
            return self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"process {self.p.pid} did not exit within {timeout} s") from None


@pytest.fixture
def spawn():
    procs: list[Proc] = []

    def start(script: str, *args: str, **kw) -> Proc:
        pr = Proc(script, *args, **kw)
        procs.append(pr)
        return pr

    yield start
    for pr in procs:  # only the processes this test started, by their own handle
        if pr.p.poll() is None:
            pr.p.kill()
            pr.p.wait(5)


# --- pure parts --------------------------------------------------------------------------
def test_keys():
    k = Keys("cell1")
    assert k.plan == "layla/cell1/plan"
    assert k.trajectory(17) == "layla/cell1/trajectory/17"
    assert k.trajectory("L1_C3") == "layla/cell1/trajectory/L1_C3"
    assert k.trajectories == "layla/cell1/trajectory/*"
    assert k.status == "layla/cell1/status"
    assert k.event == "layla/cell1/event"
    assert k.cmd("queue") == "layla/cell1/cmd/queue"
    assert k.cmds == "layla/cell1/cmd/*"
    assert k.everything == "layla/cell1/**"
    for bad in ("", "a/b", "c*", "x y", "$x", "a?b"):
        with pytest.raises(ValueError):
            Keys(bad)
    with pytest.raises(ValueError):
        k.cmd("que/ue")
    with pytest.raises(ValueError):
        k.trajectory("**")


def test_rendezvous_and_endpoints():
    rv = rendezvous_endpoints("cell1")
    port = int(rv["daemon"].rsplit(":", 1)[1])
    assert rv == {"daemon": f"tcp/127.0.0.1:{port}", "planner": f"tcp/127.0.0.1:{port + 1}"}
    assert 17400 <= port < 19400 and port % 2 == 0
    assert rendezvous_endpoints("cell1") == rv  # stable, not random
    assert rendezvous_endpoints("cell2") != rv
    cfg = ZenohConfig()
    assert endpoints(cfg, "cell1", "daemon") == ([rv["daemon"]], [rv["planner"]])
    assert endpoints(cfg, "cell1", "planner") == ([rv["planner"]], [rv["daemon"]])
    assert endpoints(cfg, "cell1", "client") == (["tcp/127.0.0.1:0"], [rv["daemon"], rv["planner"]])
    extra = ZenohConfig(connect=["tcp/10.0.0.5:7447"])
    assert endpoints(extra, "cell1", "client")[1] == ["tcp/10.0.0.5:7447", rv["daemon"], rv["planner"]]
    router = ZenohConfig(mode="client", connect=["tcp/router:7447"])
    assert endpoints(router, "cell1", "daemon") == ([], ["tcp/router:7447"])
    with pytest.raises(BusConfigError, match="needs `zenoh.connect`"):
        endpoints(ZenohConfig(mode="client"), "cell1", "client")
    with pytest.raises(BusConfigError, match="unknown bus role"):
        endpoints(cfg, "cell1", "robot")
    with pytest.raises(BusConfigError, match="unknown zenoh mode"):
        endpoints(ZenohConfig(mode="mesh"), "cell1", "client")


def test_build_config_values(tmp_path):
    z = bus.build_config(ZenohConfig(), cell="cell1", role="daemon")
    rv = rendezvous_endpoints("cell1")
    assert json.loads(z.get_json("mode")) == "peer"
    assert json.loads(z.get_json("listen/endpoints")) == [rv["daemon"]]
    assert json.loads(z.get_json("connect/endpoints")) == [rv["planner"]]
    assert json.loads(z.get_json("scouting/multicast/enabled")) is False
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/192.0.2.1:7447"] }, // router\n}')
    z = bus.build_config(ZenohConfig(config_file=str(f)), cell="cell1", role="daemon")
    assert json.loads(z.get_json("mode")) == "client"
    assert json.loads(z.get_json("connect/endpoints")) == ["tcp/192.0.2.1:7447"]
    with pytest.raises(BusConfigError, match="not found"):
        bus.build_config(ZenohConfig(config_file=str(tmp_path / "missing.json5")))
    (tmp_path / "bad.json5").write_text("{ mode: ")
    with pytest.raises(BusConfigError, match="not a usable zenoh configuration"):
        bus.build_config(ZenohConfig(config_file=str(tmp_path / "bad.json5")))


def doc_json5_blocks() -> list[str]:
    lines = bus.__doc__.splitlines()
    blocks, i = [], 0
    while i < len(lines):
        if lines[i].rstrip().endswith("::"):
            j, body = i + 1, []
            while j < len(lines) and (not lines[j].strip() or lines[j].startswith("    ")):
                body.append(lines[j])
                j += 1
            text = textwrap.dedent("\n".join(body)).strip()
            if text.startswith("{"):
                blocks.append(text)
            i = j
        else:
            i += 1
    return blocks


def test_docstring_json5_examples_are_valid_zenoh_configs():
    blocks = doc_json5_blocks()
    assert len(blocks) == 3  # router client, TLS client, router with ACL
    modes = []
    for b in blocks:
        c = zenoh.Config.from_json5(b)
        modes.append(json.loads(c.get_json("mode")))
    assert modes == ["client", "client", "router"]
    tls = zenoh.Config.from_json5(blocks[1])
    assert json.loads(tls.get_json("transport/link/tls/enable_mtls")) is True
    acl = json.loads(zenoh.Config.from_json5(blocks[2]).get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"


# --- real processes ----------------------------------------------------------------------
def test_two_processes_query_and_subscribe_then_close(spawn):
    cell = unique_cell()
    srv = spawn(SERVER, cell, "", "daemon", "20")
    srv.line("ready")
    cli = spawn(CLIENT, cell, "", "client", "full", "3.0")
    out = cli.json()
    assert cli.wait(5) == 0
    # request/reply with msgspec Structs, answered by the other process
    seq, text, pid = out["echo"]
    assert (seq, text) == (41, "LAY COURSE 3") and pid == srv.p.pid != cli.p.pid
    # an exception in the server arrives as a clear error
    assert out["fail"] == f"layla/{cell}/cmd/fail: ValueError: course 7 not found in flat.txt"
    # the subscription received consecutive status messages from the publisher
    st = out["status"]
    assert len(st) >= 10 and st == sorted(st) and st[-1] - st[0] <= len(st) + 2
    assert out["status_state"] == ["idle"]
    assert out["stop"] == "stopping"
    # the server closes its session and exits promptly
    closed = json.loads(srv.line("closed", 5).split(" ", 1)[1])
    assert srv.wait(5) == 0
    assert closed["t_closed"] - closed["t_stop"] < 2.0
    assert closed["published"] >= 10


def test_request_timeout_when_nobody_answers(spawn):
    cell = unique_cell()
    cli = spawn(CLIENT, cell, "", "client", "timeout", "1.0")
    out = cli.json()
    assert cli.wait(5) == 0
    assert out["timeout"] == f"no reply from layla/{cell}/cmd/queue within 1.0 s — is the daemon running?"
    assert 1.0 <= out["elapsed"] < 3.0


def test_planner_found_without_daemon_even_when_it_starts_later(spawn):
    """Rendezvous: a client started first finds a planner (no daemon at all) once it is up."""
    cell = unique_cell()
    cli = spawn(CLIENT, cell, "", "client", "plan", "12.0")
    time.sleep(1.5)  # the client is up and waiting; nobody serves the key yet
    assert cli.p.poll() is None
    srv = spawn(SERVER, cell, "", "planner", "20")
    srv.line("ready")
    out = cli.json(20)
    assert cli.wait(5) == 0
    assert out["reply"][:2] == [7, "PLAN ME"] and out["reply"][2] == srv.p.pid
    assert 1.5 <= out["elapsed"] < 12.0
    srv.p.terminate()  # SIGTERM: no clean close, still must go away
    srv.wait(5)


def test_second_daemon_of_a_cell_is_refused(spawn):
    cell = unique_cell()
    first = spawn(SERVER, cell, "", "daemon", "15")
    first.line("ready")
    second = spawn(SERVER, cell, "", "daemon", "15")
    assert second.wait(10) != 0
    msg = "\n".join(second.err)
    assert "BusConfigError" in msg and "already running" in msg and f"cell {cell!r}" in msg
    # the first one is unaffected and still answers
    cli = spawn(CLIENT, cell, "", "client", "echo", "3.0")
    out = cli.json()
    assert out["reply"][2] == first.p.pid
    cli.wait(5)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


ROUTER = textwrap.dedent("""
    import sys, time, zenoh
    zenoh.init_log_from_env_or("error")  # RUST_LOG from the test: the ACL decisions
    s = zenoh.open(zenoh.Config.from_file(sys.argv[1]))
    print("ready", flush=True)
    time.sleep(float(sys.argv[2]))   # the test kills it sooner
    s.close()
    print("closed", flush=True)
""")


def test_router_config_file_with_documented_acl(spawn, tmp_path):
    """The module docstring's ACL rules on a router; processes join via `config_file`."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    acl = json.loads(zenoh.Config.from_json5(doc_json5_blocks()[2]).get_json("access_control"))
    acl["subjects"] = [{"id": "daemon", "usernames": ["layla-daemon"]}, {"id": "cli", "usernames": ["layla-cli"]}]
    (tmp_path / "users.txt").write_text("layla-daemon:pw-d\nlayla-cli:pw-c\n")
    router_cfg = {
        "mode": "router",
        "listen": {"endpoints": [ep]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"dictionary_file": str(tmp_path / "users.txt")}}},
        "access_control": acl,
    }
    (tmp_path / "router.json5").write_text(json.dumps(router_cfg))
    for user, pw in (("layla-daemon", "pw-d"), ("layla-cli", "pw-c")):
        (tmp_path / f"{user}.json5").write_text(
            json.dumps(
                {
                    "mode": "client",
                    "connect": {"endpoints": [ep]},
                    "scouting": {"multicast": {"enabled": False}},
                    "transport": {"auth": {"usrpwd": {"user": user, "password": pw}}},
                }
            )
        )
    d_cfg, c_cfg = str(tmp_path / "layla-daemon.json5"), str(tmp_path / "layla-cli.json5")
    cell = "cell1"  # the documented rules are written for cell1; the router port is private

    # the router logs its ACL decisions (Zenoh's access_control at trace level): "[Using cached
    # result: ]<zid>[ on <subject>] is (un)authorized to <action> (<flow>) on <key>", and drops
    # a denied message ("Declare/Undeclare …" lines are the permissions it caches, not decisions)
    router = spawn(
        ROUTER,
        str(tmp_path / "router.json5"),
        "40",
        rust_log="error,zenoh::net::routing::interceptor::access_control=trace",
    )
    router.line("ready")
    key = re.escape(f"layla/{cell}/cmd/echo")

    def decision(zid: str, verdict: str, action: str) -> str:
        return rf"(Using cached result: )?{zid}( on \S+)? is {verdict} to {re.escape(action)} on {key}\b"

    # a process with CLI credentials may not serve commands: the router refuses its queryable
    rogue = spawn(SERVER, cell, c_cfg, "daemon", "10")
    rogue_zid = rogue.line("ready").split()[1]
    assert router.log_has(decision(rogue_zid, "unauthorized", "Declare Queryable (ingress)")), router.out[-20:]
    # … so nobody gets its answers: a CLI's query ends with no reply, at once
    out = spawn(CLIENT, cell, c_cfg, "client", "get", "10.0").json()
    assert out["replies"] == [] and out["get_elapsed"] < 5.0, out
    out = spawn(CLIENT, cell, c_cfg, "client", "echo", "1.0").json()
    assert "timeout" in out and "reply" not in out and "is the daemon running?" in out["timeout"]
    rogue.p.kill()
    rogue.wait(5)
    # the daemon serves; the CLI calls it and receives status
    daemon = spawn(SERVER, cell, d_cfg, "daemon", "90")  # until "stop" (a loaded machine is slow)
    daemon_zid = daemon.line("ready").split()[1]
    assert router.log_has(decision(daemon_zid, "authorized", "Declare Queryable (ingress)"))
    # the daemon's credentials may not call commands: the router does not tell such a session
    # that anyone serves them (it refuses to pass the daemon's queryable on), so its query ends
    # at once with no reply — while a CLI's same query, at the same time, gets the answer
    out = spawn(CLIENT, cell, d_cfg, "client", "get", "10.0").json()
    assert out["replies"] == [] and out["get_elapsed"] < 5.0, out
    assert router.log_has(decision(out["zid"], "unauthorized", "Declare Queryable (egress)")), router.out[-20:]
    ok = spawn(CLIENT, cell, c_cfg, "client", "get", "10.0").json()
    assert ok["replies"] == ["GET"], ok
    assert router.log_has(decision(ok["zid"], "authorized", "Declare Queryable (egress)"))
    out = spawn(CLIENT, cell, d_cfg, "client", "echo", "1.0").json()
    assert "timeout" in out
    cli = spawn(CLIENT, cell, c_cfg, "client", "full", "10.0")  # generous: a loaded machine
    out = cli.json(60.0)
    assert out["echo"][:2] == [41, "LAY COURSE 3"] and out["echo"][2] == daemon.p.pid
    assert len(out["status"]) >= 10
    assert cli.wait(5) == 0
    daemon.line("closed", 5)
    assert daemon.wait(5) == 0


def test_a_slow_server_is_a_timeout_not_its_error_and_answer_timeout_waits_for_it():
    """zenoh delivers an expired query as an error reply "Timeout": that is a server that did not
    answer in time (the daemon waits and asks again), not a server that failed (the daemon fails
    the job). ``answer_timeout`` gives a known-slow server (the planner) longer to answer."""
    cell = unique_cell()
    key = Keys(cell).plan
    with bus.session(None, cell=cell, role="planner") as srv, bus.session(None, cell=cell, role="client") as cli:
        bus.serve(srv, key, lambda b: (time.sleep(1.0), b"planned " + b)[1])
        t0 = time.monotonic()
        with pytest.raises(bus.BusTimeout, match="did not answer"):
            bus.request(cli, key, b"c1", 3.0, answer_timeout=0.3)
        assert time.monotonic() - t0 < 2.5
        assert bus.request(cli, key, b"c2", 3.0, answer_timeout=10.0) == b"planned c2"


# --- a client that talks to the daemon alone (`layla abort`) ---------------------------------
def test_daemon_only_config_is_one_link_to_the_daemon(tmp_path):
    rv = rendezvous_endpoints("cell1")
    z = bus.build_config(ZenohConfig(), cell="cell1", role="client", daemon_only=2.5)
    assert json.loads(z.get_json("mode")) == "client"
    assert json.loads(z.get_json("connect/endpoints")) == [rv["daemon"]]
    assert json.loads(z.get_json("listen/endpoints")) == []
    assert json.loads(z.get_json("scouting/multicast/enabled")) is False
    assert json.loads(z.get_json("connect/timeout_ms")) == 2500
    # a router's file, or another mode, is used as configured: no shortcut around it
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/192.0.2.1:7447"] } }')
    z = bus.build_config(ZenohConfig(config_file=str(f)), cell="cell1", role="client", daemon_only=2.5)
    assert json.loads(z.get_json("connect/endpoints")) == ["tcp/192.0.2.1:7447"]
    z = bus.build_config(ZenohConfig(mode="client", connect=["tcp/192.0.2.1:7447"]), cell="cell1", daemon_only=2.5)
    assert json.loads(z.get_json("connect/endpoints")) == ["tcp/192.0.2.1:7447"]
    # the daemon and the planner keep their peer sessions
    z = bus.build_config(ZenohConfig(), cell="cell1", role="daemon", daemon_only=2.5)
    assert json.loads(z.get_json("mode")) == "peer"


def test_daemon_only_session_without_a_daemon_says_so_after_its_time():
    cell = unique_cell()
    t0 = time.monotonic()
    with pytest.raises(bus.BusTimeout, match=f"no daemon of cell '{cell}' listens on tcp/127.0.0.1:"):
        bus.open_session(ZenohConfig(), cell=cell, role="client", daemon_only=0.6)
    assert 0.5 <= time.monotonic() - t0 < 5.0


def test_a_query_sent_at_once_runs_once_even_before_the_daemon_serves_it():
    """`at_once` sends before knowing the server; a query nobody served comes back empty and is
    sent again once the queryable is there: answered, and run exactly once."""
    cell = unique_cell()
    key = Keys(cell).cmd("abort")
    runs: list[bytes] = []
    daemon = bus.open_session(ZenohConfig(), cell=cell, role="daemon")
    try:
        client = bus.open_session(ZenohConfig(), cell=cell, role="client", daemon_only=5.0)
        try:

            def serve_late():
                time.sleep(0.5)
                bus.serve(daemon, key, lambda b: runs.append(b) or b"stopping " + b)

            threading.Thread(target=serve_late, daemon=True).start()
            t0 = time.monotonic()
            assert bus.request(client, key, b"job 3", timeout=10.0, at_once=True) == b"stopping job 3"
            assert time.monotonic() - t0 >= 0.45  # it waited for the daemon's queryable …
            assert runs == [b"job 3"]  # … and the early, unserved query did not run
            # once served: one round trip, one run each
            for k in range(5):
                assert bus.request(client, key, b"%d" % k, timeout=5.0, at_once=True) == b"stopping %d" % k
            assert runs == [b"job 3", b"0", b"1", b"2", b"3", b"4"]
            with pytest.raises(bus.BusTimeout, match="within 0.5 s"):
                bus.request(client, Keys(cell).cmd("nobody"), b"", timeout=0.5, at_once=True)
            # a daemon that got the query but answers late: a timeout, and the query is not sent again
            slow: list[bytes] = []
            bus.serve(daemon, Keys(cell).cmd("slow"), lambda b: (slow.append(b), time.sleep(1.0), b"late")[2])
            with pytest.raises(bus.BusTimeout, match="did not answer"):
                bus.request(client, Keys(cell).cmd("slow"), b"once", timeout=0.4, at_once=True)
            time.sleep(1.5)
            assert slow == [b"once"]
        finally:
            bus.close_session(client)
    finally:
        bus.close_session(daemon)
