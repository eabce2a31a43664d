"""The RSI Ethernet configuration and context as data, shared by the emulator and the daemon.

Parsing and writing (layla_kuka.rsi_config), the emulator configured from the same files
(EmulatorConfig.from_rsi_config, rsi-emulator --rsi-config), the daemon's reply built from the
configured receive elements (ReplyFormat, CommandStream(reply=...)), and a changed
configuration (another sensor type, an extra element) on which both still agree — and a
mismatch that is reported with its reason instead of a silent timeout.
"""

from __future__ import annotations

import re

import socket
import subprocess
import sys
import threading
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from layla_kuka.krl_export import ExportOptions, export
from layla_kuka.rsi import format_sen
from layla_kuka.rsi_config import (
    Element,
    ReplyFormat,
    RsiConfigError,
    check_consistency,
    check_reply,
    ethernet_config_for_cell,
    find_context,
    parse_context,
    parse_ethernet_config,
    write_ethernet_config,
)
from layla_daemon.stream import CommandStream, make_segment
from layla_planner.cell import CellConfig, RsiConfig
from rsi_emulator import Controller, EmulatorConfig
from rsi_emulator.config import rsi_config_fields

HOME = (90.0, -59.6, 59.6, 0.0, 90.0, 0.0)

# The layout of KUKA's example Ethernet configurations (comments, tabs, upper/lower case values).
KUKA_STYLE = """<ROOT>
   <CONFIG>
      <IP_NUMBER>192.168.1.25</IP_NUMBER>   <!-- IP-number of the external socket -->
      <PORT>59152</PORT>
      <SENTYPE>ImFree</SENTYPE>
      <ONLYSEND>FALSE</ONLYSEND>
   </CONFIG>
   <SEND>
      <ELEMENTS>
         <ELEMENT TAG="DEF_RIst" TYPE="DOUBLE" INDX="INTERNAL" />
         <ELEMENT TAG="DEF_AIPos" TYPE="DOUBLE" INDX="INTERNAL" />
         <ELEMENT TAG="DEF_Delay" TYPE="LONG" INDX="INTERNAL" />
      </ELEMENTS>
   </SEND>
   <RECEIVE>
      <ELEMENTS>
         <ELEMENT TAG="AK.A1" TYPE="DOUBLE" INDX="1" HOLDON="1" />
         <ELEMENT TAG="AK.A2" TYPE="DOUBLE" INDX="2" HOLDON="1" />
         <ELEMENT TAG="AK.A3" TYPE="DOUBLE" INDX="3" HOLDON="1" />
         <ELEMENT TAG="AK.A4" TYPE="DOUBLE" INDX="4" HOLDON="1" />
         <ELEMENT TAG="AK.A5" TYPE="DOUBLE" INDX="5" HOLDON="1" />
         <ELEMENT TAG="AK.A6" TYPE="DOUBLE" INDX="6" HOLDON="1" />
\t <ELEMENT TAG="Out.01" TYPE="BOOL" INDX="7" HOLDON="1" />
      </ELEMENTS>
   </RECEIVE>
</ROOT>
"""


def cell(**rsi) -> CellConfig:
    return CellConfig(rsi=RsiConfig(**rsi))


@pytest.fixture
def exported(tmp_path):
    """Files exported for a cell with another sensor type and port, loopback IP."""

    def make(rsi_version=4, **rsi):
        rsi.setdefault("sensor_type", "LayLaAFP")
        rsi.setdefault("listen_port", 50001)
        c = cell(**rsi)
        out = tmp_path / f"krl{rsi_version}"
        r, _ = export(c, out, ExportOptions(rsi_version=rsi_version, emulator=True))
        return c, out / r.ethernet_file, out / r.context_file

    return make


# ------------------------------------------------------------------ Ethernet configuration
def test_kuka_style_file_parses():
    e = parse_ethernet_config(KUKA_STYLE)
    assert (e.ip_number, e.port, e.sentype, e.onlysend) == ("192.168.1.25", 59152, "ImFree", False)
    assert [x.tag for x in e.send] == ["DEF_RIst", "DEF_AIPos", "DEF_Delay"] and all(x.internal for x in e.send)
    assert [x.element for x in e.send] == ["RIst", "AIPos", "Delay"]
    ak = e.ak()
    assert [x.indx for x in ak] == [1, 2, 3, 4, 5, 6] and all(x.holdon for x in ak)
    out = e.receive_element("Out.01")
    assert (out.element, out.attribute, out.type, out.indx, out.holdon) == ("Out", "01", "BOOL", 7, True)


def test_write_parse_round_trip(tmp_path):
    e = ethernet_config_for_cell(cell(), sensor_ip="192.168.10.1")
    text = write_ethernet_config(e, header=["a header"], comments={"AK.A1": "deg"})
    ET.fromstring(text)  # well-formed
    p = tmp_path / "x.xml"
    p.write_text(text)
    assert parse_ethernet_config(p) == e
    assert parse_ethernet_config(text) == e


@pytest.mark.parametrize(
    "edit, words",
    [
        (lambda t: t.replace("<PORT>59152</PORT>", ""), "<CONFIG> has no <PORT>"),
        (lambda t: t.replace("<PORT>59152", "<PORT>x"), "<PORT> 'x' is not a number"),
        (
            lambda t: t.replace('TAG="AK.A2" TYPE="DOUBLE" INDX="2"', 'TAG="AK.A2" TYPE="DOUBLE" INDX="1"'),
            "INDX 1 is already used by 'AK.A1'",
        ),
        (lambda t: t.replace('INDX="7"', 'INDX="65"'), "INDX 65 is not in 1..64"),
        (lambda t: t.replace('TYPE="BOOL"', 'TYPE="FLOAT"'), "TYPE 'FLOAT' is not one of"),
        (lambda t: t.replace('INDX="7"', 'INDX="seven"'), "neither a channel number nor INTERNAL"),
        (lambda t: t.replace("<ROOT>", "<RSI>").replace("</ROOT>", "</RSI>"), "expected <ROOT>"),
        (lambda t: t.replace("</ROOT>", ""), "not well-formed XML"),
        (lambda t: t.replace("192.168.1.25", "robot-pc"), "IP_NUMBER 'robot-pc' is not an IPv4 address"),
    ],
)
def test_bad_files_say_what_is_wrong(tmp_path, edit, words):
    p = tmp_path / "bad.xml"
    p.write_text(edit(KUKA_STYLE))
    with pytest.raises(RsiConfigError) as ei:
        parse_ethernet_config(p)
    assert words in str(ei.value) and str(p) in str(ei.value)


def test_missing_file_and_incomplete_ak(tmp_path):
    with pytest.raises(RsiConfigError, match="not found"):
        parse_ethernet_config(tmp_path / "nope.xml")
    e = parse_ethernet_config(KUKA_STYLE.replace('<ELEMENT TAG="AK.A5" TYPE="DOUBLE" INDX="5" HOLDON="1" />', ""))
    with pytest.raises(RsiConfigError, match="lacks AK.A5"):
        e.ak()


# ------------------------------------------------------------------ RSI context
@pytest.mark.parametrize("version", [4, 3])
def test_exported_context_parses_and_fits_the_xml(exported, version):
    c, xml, ctx_path = exported(rsi_version=version, timeout_packets=77)
    ctx = parse_context(ctx_path)
    eth = parse_ethernet_config(xml)
    assert ctx.version == version and ctx.config_file == xml.name
    assert (ctx.timeout, ctx.flag, ctx.precision) == (77, 1, 4)
    assert ctx.axiscorr_inputs == (1, 2, 3, 4, 5, 6)
    assert ctx.stop_channels == {7: 4} and ctx.anout == {8: 1} and ctx.digin == {1: 1, 2: 2}
    lower = np.degrees(c.robot_model().lower) - HOME
    assert ctx.axiscorr_lower == pytest.approx(lower, abs=1e-4)
    assert ctx.axiscorrmon_max == pytest.approx(np.maximum(np.abs(ctx.axiscorr_lower), np.abs(ctx.axiscorr_upper)))
    assert check_consistency(eth, ctx, str(xml)) == []
    assert find_context(xml) == ctx_path


def test_consistency_finds_miswiring(exported):
    _, xml, ctx_path = exported()
    text = ctx_path.read_text()
    ctx_path.write_text(text.replace('OutObjId="Ethernet_1" OutIdx="6"', 'OutObjId="Ethernet_1" OutIdx="9"'))
    eth = parse_ethernet_config(xml)
    problems = check_consistency(eth, parse_context(ctx_path), str(xml))
    assert any("'Stop' arrives on ETHERNET output 7, which no STOP object reads" in p for p in problems)
    assert any("output 10, which the RECEIVE section does not declare" in p for p in problems)
    eth2 = eth.replace(receive=tuple(e for e in eth.receive if e.tag != "Laser"))
    assert any(
        "output 8, which the RECEIVE section does not declare" in p
        for p in check_consistency(eth2, parse_context(ctx_path))
    )


def test_context_errors(tmp_path):
    p = tmp_path / "x.rsix"
    p.write_text("<Foo/>")
    with pytest.raises(RsiConfigError, match="expected <RsiContext>"):
        parse_context(p)
    p.write_text('<RSIObjects><RSIObject ObjType="AXISCORR" ObjTypeID="33" ObjID="A"/></RSIObjects>')
    with pytest.raises(RsiConfigError, match="expected one ETHERNET object, found 0"):
        parse_context(p)


# ------------------------------------------------------------------ the daemon's reply
def test_reply_format_carries_exactly_the_configured_elements():
    e = ethernet_config_for_cell(cell(sensor_type="LayLaAFP"))
    r = ReplyFormat(e)
    msg = r.format(762192, (0.5, 0, 0, 0, 0, -1.25), laser=0.25)
    assert msg == (
        b'<Sen Type="LayLaAFP"><AK A1="0.500000" A2="0.000000" A3="0.000000" A4="0.000000" '
        b'A5="0.000000" A6="-1.250000"/><Stop>0</Stop><Laser>0.2500</Laser><IPOC>762192</IPOC></Sen>'
    )
    assert check_reply(msg, e) == []
    assert b"<Stop>1</Stop>" in r.format(1, (0,) * 6, stop=True)
    # an extra plain element is filled with a constant; an attribute group the daemon cannot fill is refused
    extra = e.replace(receive=e.receive + (Element(tag="TowCut", type="BOOL", indx=9, holdon=False),))
    assert b"<TowCut>0</TowCut>" in ReplyFormat(extra).format(1, (0,) * 6)
    with pytest.raises(RsiConfigError, match="only fill plain elements"):
        ReplyFormat(e.replace(receive=e.receive + (Element(tag="Tool.Cut", type="BOOL", indx=9, holdon=False),)))
    with pytest.raises(RsiConfigError, match="ONLYSEND"):
        ReplyFormat(e.replace(onlysend=True))


def test_check_reply_names_each_problem():
    e = ethernet_config_for_cell(cell(sensor_type="LayLaAFP"))
    problems = check_reply(format_sen(5, (0,) * 6, "ImFree", extra={"Tow": "1"}), e)
    assert 'Type="ImFree", but the configuration expects SENTYPE "LayLaAFP"' in problems
    assert "<Stop> is missing (RECEIVE element Stop)" in problems
    assert "<Laser> is missing (RECEIVE element Laser)" in problems
    assert "<Tow> is not in the RECEIVE section: the controller ignores it" in problems
    assert check_reply(b"<Sen Type='LayLaAFP'><AK A1='x'/></Sen>", e)[0] == "AK.A1='x' is not a DOUBLE"
    assert check_reply(b"<Rob/>", e) == ["root element is <Rob>, expected <Sen>"]


def test_stream_replies_from_the_configured_elements_and_the_old_signature():
    q = np.radians(np.array([HOME, np.add(HOME, 0.1)]))
    start = np.radians(HOME)
    e = ethernet_config_for_cell(cell(sensor_type="LayLaAFP"))
    e = e.replace(receive=e.receive + (Element(tag="TowCut", type="BOOL", indx=9, holdon=False),))
    r = ReplyFormat(e)
    stream = CommandStream(q[0], start, "ignored", reply=r)
    assert stream.sensor_type == "LayLaAFP"
    stream.append(
        make_segment(
            "course", q, start, laser=np.array([0.0, 0.5]), reply=r, stop_at_end=True, after=stream.tail_history()
        )
    )
    d0, _, _ = stream.datagram(5)
    d1, seg, i = stream.datagram(9)
    assert i == 1 and d1 == r.format(9, [0.1] * 6, stop=True, laser=0.5)
    assert b"<TowCut>0</TowCut>" in d1 and b"<Stop>1</Stop>" in d1
    assert check_reply(d0, e) == [] and check_reply(d1, e) == []
    # the old signature: no reply format, the cell's sensor type and the Laser element
    old = CommandStream(q[0], start, "ImFree")
    old.append(
        make_segment("course", q, start, sensor_type="ImFree", laser=np.array([0.0, 0.5]), after=old.tail_history())
    )
    old.datagram(1)
    d, _, _ = old.datagram(2)
    assert d.startswith(b'<Sen Type="ImFree"><AK A1="0.100000"') and b"<Stop>" not in d and b"<Laser>0.5000" in d


def test_reply_format_is_format_sen_exactly():
    e = ethernet_config_for_cell(cell(sensor_type="LayLaAFP"))
    e = e.replace(receive=e.receive + (Element(tag="Aux", type="LONG", indx=9, holdon=False),))
    r = ReplyFormat(e, constants={"Aux": "3"})
    rng = np.random.default_rng(1)
    for _ in range(200):
        ak = rng.uniform(-360, 360, 6).tolist()
        laser, stop, ipoc = float(rng.uniform(0, 1)), bool(rng.integers(2)), int(rng.integers(0, 2**31))
        want = format_sen(
            ipoc, ak, "LayLaAFP", stop=stop, extra={"Laser": f"{laser:.4f}", "Aux": "3"}, explicit_stop=True
        )
        assert r.format(ipoc, ak, stop=stop, laser=laser) == want
    with pytest.raises(ValueError, match="non-finite"):
        r.format(1, (0, 0, float("nan"), 0, 0, 0))
    with pytest.raises(ValueError, match="non-finite"):
        r.format(1, (0,) * 6, laser=float("inf"))


# ------------------------------------------------------------------ the emulator, from the same files
def test_emulator_configures_itself_from_the_files(exported):
    _, xml, _ = exported(timeout_packets=33, listen_port=50123)
    cfg = EmulatorConfig.from_rsi_config(xml, start_deg=HOME)
    assert (cfg.sensor_host, cfg.sensor_port, cfg.sensor_type) == ("127.0.0.1", 50123, "LayLaAFP")
    assert (cfg.timeout, cfg.precision, cfg.holdon, cfg.axiscorr_monitor) == (33, 4, True, True)
    assert cfg.send_elements == ("RIst", "RSol", "AIPos", "ASPos", "Delay")
    assert cfg.axiscorr_lower_deg[1] == pytest.approx(-140 - HOME[1]) and cfg.axiscorr_upper_deg[4] == pytest.approx(35)
    _, notes = rsi_config_fields(xml)
    # the digital inputs the configuration declares are sent, after Delay, before IPOC
    assert cfg.inputs == (("Di", "ToolReady", "0"), ("Di", "LaserReady", "0"))
    assert not any("Di." in n for n in notes)
    data = Controller(cfg).tick().data.decode()
    assert re.search(r'<Delay D="0"/><Di ToolReady="0" LaserReady="0"/><IPOC>\d+</IPOC></Rob>\n$', data)
    # without a context next to it: the ETHERNET values only, and a note
    alone = xml.parent / "alone" / xml.name
    alone.parent.mkdir()
    alone.write_text(xml.read_text())
    fields, notes = rsi_config_fields(alone)
    assert "timeout" not in fields and any("no RSI context names" in n for n in notes)


def test_emulator_refuses_what_it_cannot_run(tmp_path):
    p = tmp_path / "e.xml"
    p.write_text(
        KUKA_STYLE.replace(
            'TAG="AK.A3" TYPE="DOUBLE" INDX="3" HOLDON="1"', 'TAG="AK.A3" TYPE="DOUBLE" INDX="3" HOLDON="0"'
        )
    )
    with pytest.raises(ValueError, match="HOLDON differs between AK.A1..AK.A6"):
        EmulatorConfig.from_rsi_config(p)
    p.write_text(KUKA_STYLE.replace("<ONLYSEND>FALSE", "<ONLYSEND>TRUE"))
    with pytest.raises(ValueError, match="ONLYSEND is TRUE"):
        EmulatorConfig.from_rsi_config(p)
    p.write_text(KUKA_STYLE.replace('HOLDON="1"', 'HOLDON="0"'))
    assert EmulatorConfig.from_rsi_config(p).holdon is False


def _play(ctrl: Controller, stream: CommandStream, n: int) -> list[str]:
    """Answer n packets of the deterministic controller with the stream's datagrams; the verdicts."""
    verdicts = []
    for _ in range(n):
        tick = ctrl.tick()
        assert tick.stop is None, tick.stop
        ctrl.sent(tick.ipoc)
        data, _, _ = stream.datagram(tick.ipoc)
        verdicts.append(ctrl.receive(data))
        ctrl.advance()
    return verdicts


def test_changed_configuration_emulator_and_daemon_still_agree(exported):
    """Another sensor type and an extra receive element: the daemon's replies, built from the
    XML, are accepted by the emulator configured from the same XML, and move it."""
    _, xml, ctx = exported()
    text = xml.read_text().replace(
        '<ELEMENT TAG="Laser"',
        '<ELEMENT TAG="TowCut" TYPE="BOOL" INDX="9" HOLDON="0" />\r\n         <ELEMENT TAG="Laser"',
    )
    xml.write_text(text)
    eth = parse_ethernet_config(xml)
    assert eth.receive_element("TowCut") is not None and eth.sentype == "LayLaAFP"
    # (watchdogs off: the ramp below starts at full speed, a jerk step no planned motion has)
    emu_cfg = EmulatorConfig.from_rsi_config(
        xml, start_deg=HOME, servo_lag_s=0.0, ipoc_start=1000, acc_watchdog_rad_s2=None, jerk_watchdog_rad_s3=None
    )
    reply = ReplyFormat(eth)
    start = np.radians(HOME)
    q = start + np.radians(np.linspace(0, 0.2, 40))[:, None] * np.array([1, 0, 0, 0, 0, 0])
    stream = CommandStream(start, start, reply=reply)
    stream.append(make_segment("transfer", q, start, reply=reply, after=stream.tail_history()))
    ctrl = Controller(emu_cfg)
    assert _play(ctrl, stream, len(q)) == ["on-time"] * len(q)
    assert ctrl.counters.rejected == 0
    assert ctrl.tick().q_cmd[0] == pytest.approx(HOME[0] + 0.2)


def test_mismatch_is_reported_with_the_reason(exported):
    """A daemon still configured with the old sensor type: every reply is rejected, and both
    sides say why (not a bare timeout)."""
    c, xml, _ = exported(timeout_packets=8)
    emu_cfg = EmulatorConfig.from_rsi_config(xml, start_deg=HOME, ipoc_start=1000)
    stale_daemon_cell = cell(sensor_type="ImFree", listen_port=50001)
    reply = ReplyFormat.for_cell(stale_daemon_cell)
    stream = CommandStream(np.radians(HOME), np.radians(HOME), reply=reply)
    ctrl = Controller(emu_cfg)
    assert _play(ctrl, stream, 8) == ["wrong-type"] * 8
    assert ctrl.counters.wrong_type == 8
    assert ctrl.counters.last_reject == 'wrong type: Type="ImFree", expected Type="LayLaAFP"'
    tick = ctrl.tick()
    assert tick.stop is not None and tick.stop.code == "timeout"
    problems = check_reply(stream.datagram(1)[0], parse_ethernet_config(xml))
    assert problems == ['Type="ImFree", but the configuration expects SENTYPE "LayLaAFP"']


def test_emulator_cli_takes_the_files_and_says_why_replies_are_rejected(exported):
    _, xml, _ = exported(timeout_packets=40)
    sensor = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sensor.bind(("127.0.0.1", 0))
    port = sensor.getsockname()[1]
    sensor.settimeout(0.2)
    stop = threading.Event()

    def wrong_type_replies():
        while not stop.is_set():
            try:
                data, addr = sensor.recvfrom(4096)
            except (socket.timeout, OSError):
                continue
            ipoc = int(data.split(b"<IPOC>")[1].split(b"<")[0])
            sensor.sendto(format_sen(ipoc, (0,) * 6, "ImFree"), addr)

    t = threading.Thread(target=wrong_type_replies, daemon=True)
    t.start()
    try:
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "rsi_emulator",
                "--rsi-config",
                str(xml),
                "--sensor",
                f"127.0.0.1:{port}",
                "--start",
                *map(str, HOME),
                "--duration",
                "20",
                "--no-rt",
                "-q",
            ],
            capture_output=True,
            text=True,
            timeout=60,
        )
    finally:
        stop.set()
        t.join(2)
        sensor.close()
    assert r.returncode == 1, r.stdout + r.stderr
    assert "Type LayLaAFP, Timeout 40" in r.stdout  # from the files; --sensor given explicitly wins
    assert "Di.ToolReady" not in r.stdout  # sent, not a note
    assert 'latest rejected reply: wrong type: Type="ImFree", expected Type="LayLaAFP"' in r.stdout
    assert "RSI timeout: 40 consecutive cycles" in r.stderr
    assert 'the replies arrived but were rejected: wrong type: Type="ImFree"' in r.stderr
