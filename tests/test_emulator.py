"""The emulator over real UDP on loopback, driven by a scripted external system.

Each test binds the external system's socket to an OS-assigned port on 127.0.0.1 and points
the emulator at it. The scripted system parses ``<Rob>`` and formats ``<Sen>`` itself (not with
``rsi_emulator.protocol``), so the emulator's codec is checked, not just self-consistent.

The machine is shared: the test thread may now and then answer too late. Assertions that
depend on a reply being on time are conditioned on what the robot reports (``Delay D`` of the
next packet says whether the previous reply counted), or the scenario is retried.
"""

from __future__ import annotations

import socket
import sys
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np
import pytest

from layla_planner.kinematics import fk
from layla_planner.robot import load_robot
from layla_planner.transforms import kuka_abc_from_matrix
from rsi_emulator import Emulator, EmulatorConfig, FaultConfig

START = (0.0, -90.0, 90.0, 0.0, 90.0, 0.0)
IPOC0 = 762192
ZERO = (0.0,) * 6
AXES = ("A1", "A2", "A3", "A4", "A5", "A6")


@dataclass
class Rob:
    """A received <Rob> datagram, parsed by the test."""

    raw: bytes
    addr: tuple[str, int]
    t_ns: int
    ipoc: int
    delay: int
    aipos: tuple[float, ...]
    aspos: tuple[float, ...]
    rist: tuple[float, ...]
    rsol: tuple[float, ...]
    order: list[str]
    k: int = -1
    """Tick index (from the IPOC)."""


def parse(raw: bytes, addr, t_ns) -> Rob:
    root = ET.fromstring(raw)
    assert root.tag == "Rob" and root.get("Type") == "KUKA"

    def axes(tag):
        return tuple(float(root.find(tag).get(a)) for a in AXES)

    def cart(tag):
        return tuple(float(root.find(tag).get(k)) for k in "XYZABC")

    return Rob(
        raw,
        addr,
        t_ns,
        int(root.find("IPOC").text),
        int(root.find("Delay").get("D")),
        axes("AIPos"),
        axes("ASPos"),
        cart("RIst"),
        cart("RSol"),
        [e.tag for e in root],
    )


def sen(ipoc: int, ak=ZERO, typ: str = "ImFree", stop: bool = False) -> bytes:
    attrs = " ".join(f'A{i + 1}="{v:.4f}"' for i, v in enumerate(ak))
    return (
        f'<Sen Type="{typ}"><AK {attrs}/><IPOC>{ipoc}</IPOC>' + ("<Stop>1</Stop>" if stop else "") + "</Sen>"
    ).encode()


class Sensor:
    """The scripted external system: a UDP socket on 127.0.0.1, OS-assigned port."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]

    def __enter__(self) -> "Sensor":
        return self

    def __exit__(self, *exc) -> None:
        self.sock.close()

    def recv(self, timeout: float = 1.0) -> Rob | None:
        self.sock.settimeout(timeout)
        try:
            raw, addr = self.sock.recvfrom(4096)
        except socket.timeout:
            return None
        return parse(raw, addr, time.perf_counter_ns())

    def send(self, data: bytes, addr) -> None:
        self.sock.sendto(data, addr)

    def silence(self, seconds: float) -> list[Rob]:
        """Datagrams that arrive within ``seconds`` (expected: none)."""
        out, end = [], time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            if (r := self.recv(left)) is not None:
                out.append(r)
        return out

    def exchange(self, n: int, policy=lambda k, rob: ZERO, cycle_ms: int = 4) -> list[Rob]:
        """Receive the packets of ticks 0..n-1 (a tick the robot skipped is missing); answer
        the packet of tick k with ``policy(k, rob)``: AK tuple, raw bytes or None (no reply)."""
        got: list[Rob] = []
        while not got or got[-1].k < n - 1:
            rob = self.recv()
            assert rob is not None, f"no packet after {len(got)}"
            rob.k = (rob.ipoc - IPOC0) // cycle_ms
            got.append(rob)
            reply = policy(rob.k, rob)
            if reply is not None:
                self.send(reply if isinstance(reply, bytes) else sen(rob.ipoc, reply), rob.addr)
        return got


#: The default watchdogs (README "Watchdogs"); ``emulator`` leaves them off unless a test asks:
#: most tests here step the correction (0.01° steps trip a KR C4-like jerk watchdog at 4 ms).
WATCHDOGS = dict(
    acc_watchdog_rad_s2=EmulatorConfig().acc_watchdog_rad_s2, jerk_watchdog_rad_s3=EmulatorConfig().jerk_watchdog_rad_s3
)


def emulator(sensor: Sensor, **kw) -> Emulator:
    """The emulator for ``sensor``; ``clock='stretch'`` unless a test asks for the wall clock: a
    descheduled emulator thread then stretches emulated time instead of skipping ticks, so the
    tests' tick-by-tick expectations hold on a loaded machine."""
    kw.setdefault("ipoc_start", IPOC0)
    kw.setdefault("clock", "stretch")
    kw.setdefault("acc_watchdog_rad_s2", None)
    kw.setdefault("jerk_watchdog_rad_s3", None)
    return Emulator(EmulatorConfig(sensor_port=sensor.port, **kw))


def assert_ipoc_steps(got: list[Rob], step: int, emu: Emulator) -> None:
    """IPOC advances by exactly one cycle per tick. A tick the robot did not send (it woke more
    than half a cycle late on this shared machine: an overrun it reports) leaves a gap."""
    steps = [b.ipoc - a.ipoc for a, b in zip(got, got[1:])]
    assert all(d > 0 and d % step == 0 for d in steps), steps
    c = emu.counters()
    assert sum(d // step - 1 for d in steps) <= c.overruns + c.tx_dropped
    if c.overruns + c.tx_dropped == 0:
        assert steps == [step] * len(steps)


def by_tick(got: list[Rob]) -> dict[int, Rob]:
    return {r.k: r for r in got}


# ------------------------------------------------------------------ IPOC, addressing, layout
def test_packets_ipoc_source_and_layout():
    with Sensor() as s, emulator(s) as emu:
        got = s.exchange(30)
        robot_port = emu.address[1]
    assert got[0].ipoc == IPOC0 or got[0].k > 0
    assert_ipoc_steps(got, 4, emu)  # IPOC steps of exactly 4
    assert {r.addr for r in got} == {("127.0.0.1", robot_port)}  # one ephemeral source port
    assert robot_port != s.port
    for r in got:
        assert r.order == ["RIst", "RSol", "AIPos", "ASPos", "Delay", "IPOC"]
        assert r.raw.endswith(b"</IPOC></Rob>\n") and b"\n" not in r.raw[:-1]
        assert r.aipos == START and r.aspos == START
        assert b'<AIPos A1="0.0000" A2="-90.0000" A3="90.0000" A4="0.0000" A5="90.0000" A6="0.0000"/>' in r.raw
    T = fk(load_robot(), np.radians(START))
    flange = [*(T[:3, 3] * 1000), *np.degrees(kuka_abc_from_matrix(T[:3, :3]))]
    assert got[0].rsol == pytest.approx(flange, abs=1e-4) and got[0].rist == got[0].rsol
    assert emu.counters().on_time >= 20  # replies to the source address are accepted
    assert emu.status == "stopped-ok" and emu.stop_reason.code == "user"


def test_ipoc_advances_on_absolute_time_without_replies():
    with Sensor() as s, emulator(s, timeout=10_000, clock="wall") as emu:  # absolute time: the wall clock
        got = s.exchange(60, lambda k, r: None)
    assert_ipoc_steps(got, 4, emu)
    assert [r.delay for r in got] == [r.k for r in got]  # Delay counts every tick, sent or not
    # no drift: arrival time − IPOC stays put. The test thread may receive some packets late on
    # a loaded machine, so compare the earliest arrivals of the first and last 15 packets.
    off = np.array([r.t_ns / 1e6 - r.ipoc for r in got])
    assert abs(off[-15:].min() - off[:15].min()) < 0.5
    j = emu.jitter()
    assert j.samples == emu.counters().tx_packets + emu.counters().overruns >= 60
    # a tick this (shared) machine woke the emulator more than half a cycle late for is skipped
    # and reported as a host overrun, apart from the sensor's late cycles
    log = emu.log()
    skipped = [r for r in log if r.host_late_us > 2000]
    assert emu.counters().overruns == len(skipped) and all(not r.sent and r.overrun for r in skipped)


def test_replies_from_another_address_are_foreign():
    with Sensor() as s, Sensor() as other, emulator(s, servo_lag_s=0.0) as emu:
        foreign = []

        def policy(k, rob):
            if 5 <= k < 10:  # a valid reply, from another socket: foreign, ignored
                other.send(sen(rob.ipoc, (0.5, 0, 0, 0, 0, 0)), rob.addr)
                foreign.append(k)
                return None
            # before: replies from the sensor; after: silence, so no later reject (a late
            # reply on a loaded machine) can overwrite what the robot said about the foreign ones
            return ZERO if k < 5 else None

        got = by_tick(s.exchange(20, policy))
        c = emu.counters()
    assert c.rx_foreign == len(foreign) >= 4
    assert c.last_reject == f"foreign datagram from 127.0.0.1:{other.port}"
    for k in range(6, 11):
        if k in got and k - 1 in got:
            assert got[k].delay == got[k - 1].delay + 1
    assert all(r.aipos[0] == 0.0 for r in got.values())


def test_foreign_replies_can_be_accepted():
    with Sensor() as s, Sensor() as other, emulator(s, servo_lag_s=0.0, accept_foreign=True) as emu:
        got = s.exchange(20, lambda k, rob: other.send(sen(rob.ipoc, (0.01, 0, 0, 0, 0, 0)), rob.addr))
    assert emu.counters().rx_foreign == 0
    assert emu.counters().on_time >= 10 and got[-1].aipos[0] == 0.01


# ------------------------------------------------------------------ correction, servo
def test_correction_is_applied_after_one_cycle_of_servo_delay():
    def ak(k):
        return (0.001 * k, 0.0, -0.0005 * k, 0.0, 0.0, 0.002 * k)

    with Sensor() as s, emulator(s, servo_lag_s=0.0) as emu:
        got = by_tick(s.exchange(60, lambda k, rob: ak(k)))
    log = {row.ipoc: row for row in emu.log()}
    checked = 0
    for k, r in got.items():
        assert r.aspos == START  # the setpoint without the correction
        if k + 1 in got and got[k + 1].delay == 0 and k + 2 in got:
            # the reply to packet k counted: it commands cycle k+1 and is the actual of packet k+2
            assert got[k + 2].aipos == tuple(round(x + a, 4) for x, a in zip(START, ak(k)))
            assert log[got[k + 1].ipoc].q_cmd == pytest.approx([x + a for x, a in zip(START, ak(k))])
            checked += 1
    assert checked >= 30


def test_servo_lag_follows_a_step():
    lag = 0.02
    alpha = 1 - np.exp(-0.004 / lag)
    with Sensor() as s, emulator(s, servo_lag_s=lag) as emu:
        got = by_tick(s.exchange(45, lambda k, rob: (0.02, 0, 0, 0, 0, 0) if k >= 2 else ZERO))
    # HOLDON keeps the command at 0.02 from the first cycle that got it (late replies or not)
    k0 = next(i for i, row in enumerate(emu.log()) if row.q_cmd[0] > 0)
    assert k0 >= 3  # the reply to packet 2 commands cycle 3 at the earliest
    if k0 in got:  # the packet of that cycle still shows the old actual position
        assert got[k0].aipos[0] == 0.0
    checked = 0
    for m in range(1, 40):
        if k0 + m in got:  # actual of packet k0+m: 0.02·(1 − (1−α)^m)
            assert got[k0 + m].aipos[0] == round(0.02 * (1 - (1 - alpha) ** m), 4)
            checked += 1
    assert checked >= 30
    last = got[max(got)]
    assert last.aipos[0] == pytest.approx(0.02, abs=3e-4)
    # RIst is the flange pose of the (unquantised) actual position: Y = −1550 mm · sin(A1)
    assert last.rist[1] == pytest.approx(-1550.0 * np.sin(np.radians(last.aipos[0])), abs=3e-3)


# ------------------------------------------------------------------ Delay, Timeout, late replies
def test_delay_counts_late_cycles_and_resets():
    skip = {10, 11, 12, 20}
    with Sensor() as s, emulator(s, timeout=50) as emu:
        got = by_tick(s.exchange(40, lambda k, rob: None if k in skip else ZERO))
    for k in sorted(got):
        if k + 1 in got:
            d, nxt = got[k].delay, got[k + 1].delay
            if k in skip:
                assert nxt == d + 1  # no reply: always one more
            else:
                assert nxt in (0, d + 1)  # a reply: reset (unless this machine made it late)
    assert max(r.delay for r in got.values()) >= 3
    assert sum(r.delay == 0 for r in got.values()) >= 20
    c = emu.counters()
    assert c.late_cycles >= 4 and c.max_delay >= 3
    log = {row.ipoc: row for row in emu.log()}
    assert all(log[r.ipoc].delay == r.delay and log[r.ipoc].late == (r.delay > 0) for r in got.values())


def test_a_late_reply_is_ignored_and_counted():
    held = {}

    def policy(k, rob):
        if k == 10:  # hold the reply to packet 10 until packet 11 has arrived
            held["reply"] = sen(rob.ipoc, (0.5, 0, 0, 0, 0, 0))
            return None
        if "reply" in held:
            s.send(held.pop("reply"), rob.addr)  # too late: the robot has moved on
        return ZERO

    with Sensor() as s, emulator(s, servo_lag_s=0.0) as emu:
        got = s.exchange(20, policy)
    c = emu.counters()
    assert c.stale >= 1
    assert next(r for r in got if r.k > 10).delay >= 1
    assert all(r.aipos[0] == 0.0 for r in got)  # the late correction was never applied
    assert all(row.q_cmd[0] == 0.0 for row in emu.log())


@pytest.mark.parametrize("answered", [0, 5])
def test_timeout_stops_rsi_after_exactly_timeout_late_cycles(answered):
    with Sensor() as s, emulator(s, timeout=10) as emu:
        got = s.exchange(answered, lambda k, rob: ZERO) if answered else []
        while (r := s.recv(0.3)) is not None:
            got.append(r)
        assert emu.wait(1.0)
        assert s.silence(0.1) == []  # a stopped RSI sends nothing
    c = emu.counters()
    r = emu.stop_reason
    assert emu.status == "stopped-error" and r.code == "timeout"
    assert r.message == "RSI timeout: 10 consecutive cycles without an on-time reply (Timeout 10)"
    assert got[-1].delay <= 9 and c.max_delay == 10
    # the robot stops in the cycle after the 10th consecutive one without an on-time reply
    last_ok = max([i for i, row in enumerate(emu.log()) if row.delay == 0])
    assert r.tick == last_ok + 10 and r.ipoc == IPOC0 + 4 * r.tick
    if c.on_time == answered:  # the test thread's replies were all on time (late_cycles == 10 does not say
        assert r.tick == answered + 10  # so: with all five late, the robot times out at tick 10 as well)
        assert len(got) + c.overruns == answered + 10
    assert emu._sock.fileno() == -1  # socket closed


# ------------------------------------------------------------------ HOLDON
def _hold_scenario(holdon: bool):
    with Sensor() as s, emulator(s, servo_lag_s=0.0, holdon=holdon, timeout=50) as emu:
        got = by_tick(s.exchange(24, lambda k, rob: None if 10 <= k < 14 else (0.01, 0, 0, 0, 0, 0)))
    log = {i: row for i, row in enumerate(emu.log())}
    assert [log[k].delay for k in range(11, 15)] == [log[10].delay + i for i in range(1, 5)]
    first = next(i for i, row in log.items() if row.q_cmd[0] > 0)  # first cycle with the correction
    return got, log, first


def test_holdon_keeps_the_last_correction_on_late_cycles():
    got, log, first = _hold_scenario(True)
    assert all(log[k].q_cmd[0] == pytest.approx(0.01) for k in log if k >= first)
    assert all(r.aipos[0] == 0.01 for k, r in got.items() if k > first)


def test_without_holdon_the_correction_falls_back_to_zero():
    got, log, first = _hold_scenario(False)
    for k in log:
        if k >= first:  # zero in every late cycle, 0.01 otherwise
            assert log[k].q_cmd[0] == pytest.approx(0.0 if log[k].late else 0.01)
        if k > first and k in got:
            assert got[k].aipos[0] == (0.0 if log[k - 1].late else 0.01)
    assert [got[k].aipos[0] for k in range(12, 16) if k in got] == [0.0] * len([k for k in range(12, 16) if k in got])


# ------------------------------------------------------------------ AXISCORR
def test_axiscorr_clamps_the_correction():
    with (
        Sensor() as s,
        emulator(
            s, servo_lag_s=0.0, axiscorr_lower_deg=(-0.05,) * 6, axiscorr_upper_deg=(0.05,) * 6, axiscorr_monitor=False
        ) as emu,
    ):
        got = s.exchange(30, lambda k, rob: (0.04, 0, -0.04, 0, 0, 0) if k < 5 else (0.08, 0, -0.09, 0, 0, 0))
    assert got[-1].aipos[0] == 0.05 and got[-1].aipos[2] == 89.95
    assert emu.counters().clamped >= 15 and emu.status == "stopped-ok"


def test_axiscorr_monitor_stops_with_a_message():
    with Sensor() as s, emulator(s, axiscorr_lower_deg=(-0.05,) * 6, axiscorr_upper_deg=(0.05,) * 6) as emu:
        s.exchange(5, lambda k, rob: (0, 0.04, 0, 0, 0, 0))
        while (r := s.recv(0.3)) is not None:  # keep asking for 0.2° on A6 until the robot stops
            s.send(sen(r.ipoc, (0, 0.04, 0, 0, 0, 0.2)), r.addr)
        assert emu.wait(1.0)
    r = emu.stop_reason
    assert emu.status == "stopped-error" and (r.code, r.axis, r.value, r.limit) == ("axiscorr", "A6", 0.2, 0.05)
    assert r.message == "AXISCORR monitor: A6 correction 0.2000° outside [-0.0500, 0.0500]°"


# ------------------------------------------------------------------ limits
def test_software_limit_stop_names_axis_value_and_limit():
    start = (184.9, -90.0, 90.0, 0.0, 90.0, 0.0)
    with Sensor() as s, emulator(s, start_deg=start) as emu:
        n = 0
        while (rob := s.recv(0.3)) is not None:  # push A1 by 0.01° per answered cycle
            n += 1
            s.send(sen(rob.ipoc, (0.01 * n, 0, 0, 0, 0, 0)), rob.addr)
        assert emu.wait(1.0)
    assert n >= 11
    r = emu.stop_reason
    assert (r.code, r.axis, r.limit) == ("position-limit", "A1", 185.0)
    # the first command beyond the limit the robot took: 185.01°, or on a loaded host, where a
    # reply of this thread came late and the robot took the next one, a later step of 0.01°
    k = round((r.value - 184.9) / 0.01)
    assert r.value == pytest.approx(184.9 + 0.01 * k) and 11 <= k <= n, r.value
    if emu.counters().stale == 0:
        assert k == 11
    assert r.message == f"Software limit switch +A1: commanded {184.9 + 0.01 * k:.4f}° beyond 185.0000°"


def test_a_one_degree_step_stops_with_command_gear_torque():
    with Sensor() as s, emulator(s, **WATCHDOGS) as emu:
        s.exchange(5, lambda k, rob: ZERO)
        while (r := s.recv(0.3)) is not None:
            s.send(sen(r.ipoc, (0, 0, 1.0, 0, 0, 0)), r.addr)
        assert emu.wait(1.0)
    r = emu.stop_reason
    assert (r.code, r.axis, r.limit) == ("acceleration", "A3", 40.0)
    assert r.message == (
        "A3 command gear torque: commanded acceleration 1090.8 rad/s² exceeds the watchdog limit 40.0 rad/s²"
    )


def test_speed_limit_stop():
    with Sensor() as s, emulator(s, acc_watchdog_rad_s2=None, jerk_watchdog_rad_s3=None) as emu:
        n = 0
        while (r := s.recv(0.3)) is not None:  # 0.6° per answered cycle: 150 °/s > 124.2 °/s
            n += 1
            s.send(sen(r.ipoc, (0.6 * n, 0, 0, 0, 0, 0)), r.addr)
        assert emu.wait(1.0)
    r = emu.stop_reason
    assert (r.code, r.axis) == ("speed-limit", "A1")
    assert r.value > r.limit == pytest.approx(np.degrees(load_robot().vel_max[0]) * 1.01)
    assert r.message.startswith("A1 commanded speed ") and "°/s exceeds the limit 124.23 °/s" in r.message


# ------------------------------------------------------------------ bad replies, Stop
BAD = [
    (b"garbage", "malformed"),
    (b'<Rob Type="ImFree"><AK A1="0" A2="0" A3="0" A4="0" A5="0" A6="0"/><IPOC>{ipoc}</IPOC></Rob>', "malformed"),
    (b'<Sen Type="ImFree"><AK A1="0.5" A2="0" A3="0" A4="0" A5="0"/><IPOC>{ipoc}</IPOC></Sen>', "malformed"),
    (b'<Sen Type="ImFree"><AK A1="0.5" A2="0" A3="abc" A4="0" A5="0" A6="0"/><IPOC>{ipoc}</IPOC></Sen>', "malformed"),
    (b'<Sen Type="ImFree"><AK A1="nan" A2="0" A3="0" A4="0" A5="0" A6="0"/><IPOC>{ipoc}</IPOC></Sen>', "malformed"),
    (b'<Sen Type="ImFree"><AK A1="0.5" A2="0" A3="0" A4="0" A5="0" A6="0"/></Sen>', "malformed"),
    (b'<Sen Type="ImFree"><AK A1="0.5" A2="0" A3="0" A4="0" A5="0" A6="0"/><IPOC>{ipoc}', "malformed"),
    (b'<Sen Type="KUKA"><AK A1="0.5" A2="0" A3="0" A4="0" A5="0" A6="0"/><IPOC>{ipoc}</IPOC></Sen>', "wrong_type"),
    (b'<Sen Type="ImFree"><AK A1="0.5" A2="0" A3="0" A4="0" A5="0" A6="0"/><IPOC>{future}</IPOC></Sen>', "wrong_ipoc"),
]


def test_malformed_and_wrong_replies_are_ignored_and_counted():
    sent = []

    def policy(k, rob):
        if 5 <= k < 5 + len(BAD):
            template, kind = BAD[k - 5]
            sent.append(kind)
            return template.replace(b"{ipoc}", str(rob.ipoc).encode()).replace(
                b"{future}", str(rob.ipoc + 400).encode()
            )
        return ZERO

    with Sensor() as s, emulator(s, servo_lag_s=0.0, timeout=100) as emu:
        got = by_tick(s.exchange(25, policy))
    c = emu.counters()
    assert (c.malformed, c.wrong_type, c.wrong_ipoc) == (
        sent.count("malformed"),
        sent.count("wrong_type"),
        sent.count("wrong_ipoc"),
    )
    assert len(sent) >= 7 and c.rejected - c.stale == len(sent)  # (stale: a good reply this machine delayed)
    # no usable reply in ticks 5..13: Delay climbs by one every cycle from packet 6 to 14
    for k in range(6, 15):
        if k in got and k - 1 in got:
            assert got[k].delay == got[k - 1].delay + 1
    assert all(r.aipos[0] == 0.0 for r in got.values())  # none of their corrections was applied
    assert emu.status == "stopped-ok"


def test_duplicate_reply_is_ignored_and_counted():
    def policy(k, rob):
        if k == 5:
            s.send(sen(rob.ipoc, (0.01, 0, 0, 0, 0, 0)), rob.addr)
            return (0.5, 0, 0, 0, 0, 0)  # a second reply to the same packet: ignored
        return None if k > 5 else ZERO

    with Sensor() as s, emulator(s, servo_lag_s=0.0) as emu:
        got = s.exchange(10, policy)
    c = emu.counters()
    assert c.duplicates == 1 or c.stale >= 1  # stale if the tick came between the two replies
    assert all(row.q_cmd[0] in (0.0, 0.01) for row in emu.log())
    assert all(r.aipos[0] in (0.0, 0.01) for r in got)


def test_stop_flag_ends_rsi_cleanly():
    with Sensor() as s, emulator(s, servo_lag_s=0.0) as emu:
        s.exchange(10, lambda k, rob: (0.01, 0, 0, 0, 0, 0))
        while (last := s.recv(0.3)) is not None:  # until the robot takes the Stop
            s.send(sen(last.ipoc, (0.02, 0, 0, 0, 0, 0), stop=True), last.addr)
            stopped_at = last.ipoc
        assert emu.wait(1.0)
        assert s.silence(0.1) == []
    r = emu.stop_reason
    assert emu.status == "stopped-ok" and r.code == "stop-flag" and not r.error
    assert r.message == f"RSI ended by the sensor (<Stop>1</Stop> answering IPOC {stopped_at})"
    assert emu.log()[-1].q_cmd[0] == pytest.approx(0.02) and emu.log()[-1].sent is False


# ------------------------------------------------------------------ 12 ms mode
def test_12ms_cycle():
    # Timeout 25 cycles = 0.3 s: on a loaded machine this test's own reply can be tens of ms late
    # (a Timeout of 3, 36 ms, once ended RSI before the 20th packet)
    with Sensor() as s, emulator(s, cycle_ms=12, timeout=25, clock="wall") as emu:
        got = s.exchange(20, lambda k, rob: ZERO, cycle_ms=12)
        while (r := s.recv(0.6)) is not None:  # then no more replies: the robot times out
            got.append(r)
        assert emu.wait(1.0)
    assert_ipoc_steps(got, 12, emu)
    off = np.array([r.t_ns / 1e6 - r.ipoc for r in got])  # arrival − IPOC: constant, no drift
    assert abs(off[-8:].min() - off[:8].min()) < 0.5
    assert emu.stop_reason.code == "timeout" and emu.stop_reason.tick == emu.counters().ticks - 1
    assert (emu.stop_reason.ipoc - IPOC0) % 12 == 0


# ------------------------------------------------------------------ API
def test_api_counters_log_csv_and_cleanup(tmp_path):
    csv = tmp_path / "ticks.csv"
    switch = sys.getswitchinterval()
    with Sensor() as s:
        emu = emulator(s, log_csv=str(csv), servo_lag_s=0.0)
        assert emu.status == "idle" and emu.stop_reason is None
        with emu:
            assert emu.status == "running"
            assert sys.getswitchinterval() <= 2e-4
            got = s.exchange(25, lambda k, rob: (0.001 * k, 0, 0, 0, 0, 0))
            live = emu.counters()
            assert live.tx_packets >= len(got) - 1 and live.rx_datagrams >= len(got) - 1
    assert sys.getswitchinterval() == switch  # runtime tuning restored
    assert emu.status == "stopped-ok" and emu.stop_reason.message == "stopped by the user"
    assert emu._sock.fileno() == -1
    c = emu.counters()
    log = emu.log()
    assert len(log) == c.ticks and sum(row.sent for row in log) == c.tx_packets
    # every tick is sent, skipped (overrun), dropped, or (the last) computed but stopped by the user
    assert c.ticks - (c.tx_packets + c.overruns + c.tx_dropped) in (0, 1)
    sent = {row.ipoc for row in log if row.sent}
    assert {r.ipoc for r in got} <= sent and len(sent) == c.tx_packets
    rows = csv.read_text().splitlines()
    # the original columns first (tests and tools read them by name), the oracle's columns after
    assert rows[0] == (
        "ipoc,t_s,cmd_A1,cmd_A2,cmd_A3,cmd_A4,cmd_A5,cmd_A6,act_A1,act_A2,act_A3,act_A4,act_A5,"
        "act_A6,delay,late,sent,reply,held,late_cause,host_late_us,overrun,latency_us,"
        "rx_A1,rx_A2,rx_A3,rx_A4,rx_A5,rx_A6"
    )
    assert len(rows) == len(log) + 1
    fields = rows[21].split(",")
    assert int(fields[0]) == log[20].ipoc and float(fields[1]) == pytest.approx(0.080)
    assert float(fields[2]) == pytest.approx(log[20].q_cmd[0], abs=1e-6)
    assert float(fields[8]) == pytest.approx(log[20].q_act[0], abs=1e-6)
    assert fields[14:17] == [str(log[20].delay), str(int(log[20].late)), str(int(log[20].sent))]
    assert fields[17] == log[20].reply and fields[17] in ("on-time", "late", "missing")
    assert (fields[17] == "on-time") == (not log[20].late)
    if log[20].rx is not None:  # as received: start + AK
        assert float(fields[23]) == pytest.approx(log[20].rx[0], abs=1e-6)
    j = emu.jitter()
    assert j.samples == c.tx_packets + c.overruns and 0 <= j.p50_us <= j.p99_us <= j.max_us
    with pytest.raises(RuntimeError, match="started once"):
        emu.start()


# ------------------------------------------------------------------ fault injection
def _collect(s: Sensor, n_ticks: int, reply=True) -> list[Rob]:
    """Packets until the IPOC of tick ``n_ticks - 1`` has passed."""
    got = []
    while (r := s.recv(0.3)) is not None:
        r.k = (r.ipoc - IPOC0) // 4
        got.append(r)
        if reply:
            s.send(sen(r.ipoc), r.addr)
        if r.k >= n_ticks - 1:
            break
    return got


def _dropped_ticks(seed: int) -> tuple[set[int], int]:
    with Sensor() as s, emulator(s, faults=FaultConfig(seed=seed, drop_out=0.3)) as emu:
        got = _collect(s, 60)
    c = emu.counters()
    missing = set(range(60)) - {r.k for r in got}
    assert len(missing) <= c.tx_dropped + c.overruns
    return missing, c.overruns


def test_dropped_outgoing_packets_are_seeded_and_reproducible():
    a, oa = _dropped_ticks(1)
    b, ob = _dropped_ticks(1)
    c, oc = _dropped_ticks(2)
    assert 5 <= len(a) <= 35
    if oa == ob == 0:
        assert a == b
    if oa == oc == 0:
        assert a != c


def test_dropped_replies_lead_to_timeout():
    with Sensor() as s, emulator(s, timeout=5, faults=FaultConfig(drop_in=1.0)) as emu:
        got = _collect(s, 100)
        assert emu.wait(1.0)
    c = emu.counters()
    assert emu.stop_reason.code == "timeout" and c.on_time == 0
    assert c.rx_dropped in (len(got), len(got) - 1)  # the last reply may come after the stop


def test_a_replies_stall_from_the_first_reply_turning_the_laser_off():
    """``stall_at_laser_off``: replies are lost from the first one commanding laser 0 after
    power (the sample after a deposit), for ``stall_for_s``; the robot holds meanwhile (its
    Delay climbs) and takes replies again after. Replies without laser before power do not
    place it. Judged by which replies the robot took (each tick's reply moves A1 to k·0.001°:
    the robot's log says whose it took), not by tick timing: this thread's own replies can come
    late on a loaded machine."""

    def laser_sen(k: int, rob) -> bytes:
        power = "" if k < 5 else "<Laser>%.4f</Laser>" % (0.5 if k < 15 else 0.0)
        return sen(rob.ipoc, (0.001 * k, 0, 0, 0, 0, 0)).replace(b"</Sen>", power.encode() + b"</Sen>")

    # 0.1 s of the wall clock: a loaded host that stretches the robot's ticks still fits several
    faults = FaultConfig(stall_at_laser_off=True, stall_kind="replies", stall_for_s=0.1)
    with Sensor() as s, emulator(s, faults=faults) as emu:
        got = s.exchange(80, laser_sen)
    c = emu.counters()
    delay = {r.k: r.delay for r in got}
    start = EmulatorConfig().start_deg[0]
    taken = sorted({round((r.rx[0] - start) / 0.001) for r in emu.log() if r.rx is not None})
    # the laser-0 reply of tick 15 placed the stall and was lost; the ones before it, without
    # laser or with power, were taken; after the stall replies are taken again
    assert 15 not in taken and any(1 <= k < 15 for k in taken) and taken[-1] > 16, taken
    after = [k for k in taken if k > 15]
    assert max(delay[k] for k in range(16, after[0] + 2) if k in delay) >= 4, (delay, taken)
    assert c.rx_dropped >= 4 and emu.controller.faults.laser_off_at is not None, c


def test_duplicated_and_reordered_packets():
    with Sensor() as s, emulator(s, faults=FaultConfig(duplicate_out=1.0)) as emu:
        got = [s.recv() for _ in range(20)]
    ipocs = [r.ipoc for r in got]
    assert ipocs[0::2] == ipocs[1::2] and emu.counters().tx_duplicated >= 10
    with Sensor() as s, emulator(s, faults=FaultConfig(reorder_out=0.3, seed=3)) as emu:
        got = [s.recv() for _ in range(40)]
    ipocs = [r.ipoc for r in got]
    assert any(b < a for a, b in zip(ipocs, ipocs[1:])) and emu.counters().tx_reordered >= 1


def test_incoming_latency_makes_replies_late():
    # wall clock: a reply delivered 5 ms after it arrived is past every deadline (a stretched
    # tick, taken late by a busy host, could still take it)
    # Timeout 25: enough ticks that some packets go out even when a loaded host skips ticks
    with Sensor() as s, emulator(s, timeout=25, clock="wall", faults=FaultConfig(in_latency_ms=5.0)) as emu:
        _collect(s, 100)
        assert emu.wait(1.0)
    c = emu.counters()
    assert emu.stop_reason.code == "timeout" and c.on_time == 0
    assert c.stale >= 1, c
    with Sensor() as s, emulator(s, faults=FaultConfig(in_latency_ms=1.0)) as emu:
        _collect(s, 40)
    # 1 ms of latency still makes the 4 ms cycle: every reply carries the injected millisecond
    # (one can still be late when this thread or the robot's was descheduled on a loaded host)
    log = emu.log()
    on_time = [r.latency_us for r in log if r.reply == "on-time"]
    assert len(on_time) >= 10 and min(on_time) >= 1000
    assert all(r.latency_us >= 1000 for r in log if r.reply == "late")


def test_estop_and_link_stall():
    with Sensor() as s, emulator(s, faults=FaultConfig(estop_at_s=0.1)) as emu:
        got = _collect(s, 100)
        assert emu.wait(1.0)
    r = emu.stop_reason
    assert r.code == "estop" and r.error and r.tick == 25 and got[-1].k <= 24
    with Sensor() as s, emulator(s, faults=FaultConfig(stall_at_s=0.04, stall_for_s=0.04, stall_kind="link")) as emu:
        got = _collect(s, 30)
    ticks = {r.k for r in got}
    assert not ticks & set(range(10, 20))  # 40 ms of silence from t = 40 ms
    assert ticks & set(range(10)) and ticks & set(range(20, 30))
    assert emu.counters().max_delay >= 10 and emu.counters().tx_dropped >= 10


def test_duplicated_replies_and_injected_send_jitter(tmp_path):
    with Sensor() as s, emulator(s) as plain:  # the host's own send jitter, now, for comparison
        _collect(s, 50)
    with Sensor() as s, emulator(s, faults=FaultConfig(duplicate_in=1.0, out_jitter_ms=1.5)) as emu:
        got = _collect(s, 50)
    c = emu.counters()
    assert c.duplicates + c.stale >= 0.8 * len(got)  # every reply delivered twice
    off = np.array([r.t_ns / 1e6 - r.ipoc for r in got])
    assert np.ptp(off) > 0.5  # packets leave up to 1.5 ms after the tick (750 µs median) ...
    # ... which the self-reported jitter does not count: it stays the host's own (a loaded host's
    # median reaches 500 µs by itself), well short of the injected delays' median added to it
    assert emu.jitter().p50_us < plain.jitter().p50_us + 375, (emu.jitter(), plain.jitter())
    assert emu.write_csv(tmp_path / "x.csv") == len(emu.log()) == c.ticks


def test_an_internal_error_is_an_error_stop():
    switch = sys.getswitchinterval()
    with Sensor() as s, emulator(s) as emu:
        s.exchange(3)

        def broken():
            raise ZeroDivisionError("boom")

        emu.controller.advance = broken
        assert emu.wait(1.0)
    assert emu.status == "stopped-error" and emu.stop_reason.code == "internal"
    assert "ZeroDivisionError('boom')" in emu.stop_reason.message and isinstance(emu.error, ZeroDivisionError)
    assert emu._sock.fileno() == -1 and sys.getswitchinterval() == switch


def test_inputs_change_while_running():
    """The cell's I/O as the robot sends it: ``set_inputs`` changes a configured ``<Di>`` value
    from the next packet on, keeps the element's other inputs, and refuses one not configured."""
    from layla_kuka.rsi import parse_rob

    inputs = (("Di", "ToolReady", "1"), ("Di", "LaserReady", "1"))
    with Sensor() as s, emulator(s, inputs=inputs, timeout=1000) as emu:
        first = s.recv()
        s.send(sen(first.ipoc), first.addr)
        emu.set_inputs(("Di", "LaserReady", "0"))
        with pytest.raises(ValueError, match="not among the configured"):
            emu.set_inputs(("Di", "Vacuum", "1"))
        seen = []
        for _ in range(5):
            r = s.recv()
            s.send(sen(r.ipoc), r.addr)
            seen.append(parse_rob(r.raw).inputs)
    assert parse_rob(first.raw).inputs == (("ToolReady", 1), ("LaserReady", 1))
    assert seen[-1] == (("ToolReady", 1), ("LaserReady", 0))
