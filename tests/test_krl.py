"""``layla krl export`` / ``check`` (controller files rendered from the cell) and
``layla rsi listen`` (zero corrections, rate/Delay/latency) against the RSI emulator.

The listen tests run the emulator in-process (its own thread, real UDP on loopback) configured
from the exported files, so what is tested is what goes on the robot. The machine is shared:
the agreeing case uses a large Timeout and asserts on accepted replies, not on zero lateness.
"""

from __future__ import annotations

import io
import re
import socket
import threading
from pathlib import Path

import numpy as np
import pytest

from cli.main import main as layla
from layla_kuka.krl_export import ExportError, ExportOptions, axiscorr_window, export, render
from layla_kuka.krl_reference import FILES, OBJECTS, check_export
from layla_kuka.rsi_config import ReplyFormat, check_reply, parse_context, parse_ethernet_config
from layla_planner.cell import CellConfig, RobotConfig, RsiConfig, load_cell
from rsi_emulator import Emulator, EmulatorConfig

HOME = (90.0, -59.6, 59.6, 0.0, 90.0, 0.0)


def cell(**rsi) -> CellConfig:
    return CellConfig(rsi=RsiConfig(**rsi))


def write_cell(path: Path, **rsi) -> Path:
    lines = ["[rsi]"] + [f"{k} = {v!r}".replace("'", '"') for k, v in rsi.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


# ------------------------------------------------------------------ rendering
def test_export_writes_the_four_files_from_the_cell(tmp_path):
    c = CellConfig(
        robot=RobotConfig(home_deg=(80.0, -60.0, 70.0, 1.5, 85.0, -2.0)),
        rsi=RsiConfig(listen_host="192.168.10.1", listen_port=50200, sensor_type="LayLaAFP", timeout_packets=50),
    )
    r, paths = export(c, tmp_path / "krl")
    assert sorted(p.name for p in paths) == ["README.txt", "layla_rsi.rsix", "layla_rsi.src", "layla_rsi_ethernet.xml"]
    assert r.warnings == []
    src = (tmp_path / "krl" / "layla_rsi.src").read_bytes()
    assert src.isascii() and b"\r\n" in src and b"\n" not in src.replace(b"\r\n", b"")  # Windows text
    src = src.decode()
    assert "DEF layla_rsi( )" in src
    home = "PTP {A1 80, A2 -60, A3 70, A4 1.5, A5 85, A6 -2}"
    assert src.count(home) == 2
    i = [
        src.index("\n" + s)
        for s in (
            home,
            'ret = RSI_CREATE("layla_rsi", CONTID, TRUE)',
            "  LAYLA_LO[I] = $SOFTN_END[I] - LAYLA_HOME[I]",
            'ret = RSI_SETPUBLICPAR(CONTID, "AxisCorr_1", "LowerLimA1", LAYLA_LO[1])',
            "$FLAG[1] = FALSE",
            "ret = RSI_ON(#ABSOLUTE, #IPO_FAST)",
            "RSI_MOVECORR()",
            "ret = RSI_OFF()",
            "$ANOUT[1] = 0.0",
            "ret = RSI_DELETE(CONTID)",
        )
    ]
    # home, create, window at run time, flag reset, on, correction loop, off, laser off, delete
    assert i == sorted(i)
    assert src.count("\n$ANOUT[1] = 0.0") == 1 and "WHEN $FLAG[1]==TRUE DO LAYLA_LINK_LOST" in src
    # the link-lost routine writes the output only after RSI_OFF, and resets the flag
    handler = src[src.index("DEF LAYLA_LINK_LOST") :]
    assert handler.index("r = RSI_OFF()") < handler.index("$ANOUT[1] = 0.0") < handler.index("$FLAG[1] = FALSE")
    # the exported window is what the program compares the controller's limits with
    lo, hi = axiscorr_window(c)
    for k in range(6):
        assert f"LAYLA_XLO[{k + 1}] = {lo[k]:g}" in src and f"LAYLA_XHI[{k + 1}] = {hi[k]:g}" in src
        assert f"LAYLA_HOME[{k + 1}] = {c.robot.home_deg[k]:g}" in src
    assert src.count("RSI_SETPUBLICPAR(") == 18 and check_export(tmp_path / "krl") == []
    assert "192.168.10.1:50200" in src and 'Type="LayLaAFP"' in src
    eth = parse_ethernet_config(tmp_path / "krl" / "layla_rsi_ethernet.xml")
    assert (eth.ip_number, eth.port, eth.sentype) == ("192.168.10.1", 50200, "LayLaAFP")
    ctx = parse_context(tmp_path / "krl" / "layla_rsi.rsix")
    assert ctx.timeout == 50 and ctx.config_file == "layla_rsi_ethernet.xml"
    lo, hi = axiscorr_window(c)
    assert ctx.axiscorr_lower == pytest.approx(lo) and ctx.axiscorr_upper == pytest.approx(hi)
    assert lo[0] == pytest.approx(-185 - 80) and hi[1] == pytest.approx(-5 + 60)
    # robot and daemon cannot disagree: the daemon's reply for this cell fits the exported XML
    assert check_reply(ReplyFormat.for_cell(c).format(1, (0,) * 6), eth) == []
    readme = (tmp_path / "krl" / "README.txt").read_text()
    assert r"KRC:\R1\Program" in readme and r"C:\KRC\ROBOTER\Config\User\Common\SensorInterface" in readme


def test_rsi3_and_12ms_variants():
    r = render(cell(listen_host="10.0.0.2"), ExportOptions(rsi_version=3, name="afp_rsi"))
    assert set(r.files) == {
        "afp_rsi.src",
        "afp_rsi.rsi.xml",
        "afp_rsi.rsi",
        "afp_rsi.rsi.diagram",
        "afp_rsi_ethernet.xml",
        "README.txt",
    }
    src = r.files["afp_rsi.src"]
    assert 'RSI_CREATE("afp_rsi.rsi", CONTID, TRUE)' in src and "ret = RSI_ON(#ABSOLUTE)\r\n" in src
    assert 'RSI_SETPUBLICPAR(CONTID, "AXISCORRMON1", "MaxA6", LAYLA_MAX[6])' in src
    ctx = parse_context(r.files["afp_rsi.rsi.xml"].encode())
    assert ctx.version == 3 and ctx.config_file == "afp_rsi_ethernet.xml"
    assert 'ObjType="AXISCORR" ObjTypeID="33"' in r.files["afp_rsi.rsi.xml"]
    assert "afp_rsi.rsi.diagram" in r.files["README.txt"]
    r = render(cell(cycle_ms=12, listen_host="10.0.0.2"))
    assert "ret = RSI_ON(#ABSOLUTE, #IPO)\r\n" in r.files["layla_rsi.src"]


def test_axiscorr_deg_cuts_the_window():
    lo, hi = axiscorr_window(cell(axiscorr_deg=40.0))
    assert lo == (-40.0,) * 6
    assert hi == (40.0, 40.0, 40.0, 40.0, 35.0, 40.0)  # A5: home 90, software limit 125


@pytest.mark.parametrize(
    "c, opt, words",
    [
        (cell(listen_host="0.0.0.0"), ExportOptions(), "give the daemon's address on the RSI network"),
        (cell(cycle_ms=8), ExportOptions(), "rsi.cycle_ms must be 4 (#IPO_FAST) or 12 (#IPO)"),
        (
            CellConfig(robot=RobotConfig(home_deg=(0.0, 0.0, 90.0, 0.0, 90.0, 0.0))),
            ExportOptions(emulator=True),
            "robot.home_deg A2=0° is outside the software limits",
        ),
        (cell(), ExportOptions(name="9lives", emulator=True), "must be a KRL name"),
        (cell(), ExportOptions(laser_anout=40, emulator=True), "laser analog output must be 1..32"),
        (cell(), ExportOptions(digital_inputs=(("Di x", 1),), emulator=True), "not a valid XML name"),
        (
            cell(),
            ExportOptions(),
            "the robot cannot reach 127.0.0.1 (loopback): give the daemon's address on the RSI "
            "network with --sensor-ip IP",
        ),
        (cell(listen_host="10.0.0.2"), ExportOptions(flag=1000), "--flag must be a $FLAG index 1..999"),
        (
            cell(listen_host="10.0.0.2", cycle_ms=12),
            ExportOptions(rsi_version=3),
            "RSI 3 export: rsi.cycle_ms must be 4",
        ),
    ],
)
def test_export_errors(c, opt, words):
    with pytest.raises(ExportError, match=re.escape(words)):
        render(c, opt)


def test_warnings_for_addresses_a_robot_cannot_use():
    assert "loopback: exported for the emulator" in render(cell(), ExportOptions(emulator=True)).warnings[0]
    assert "reserves 192.168.0.x" in render(cell(listen_host="192.168.0.5")).warnings[0]


# ------------------------------------------------------------------ CLI
def test_cli_export_and_check(tmp_path, capsys):
    c = write_cell(tmp_path / "cell.toml", listen_port=50300, sensor_type="LayLaAFP")
    out = tmp_path / "krl"
    assert (
        layla(
            [
                "krl",
                "export",
                "--cell",
                str(c),
                "--out",
                str(out),
                "--sensor-ip",
                "10.10.10.1",
                "--digital-input",
                "ToolReady=17",
                "--laser-anout",
                "3",
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "robot -> 10.10.10.1:50300 every 4 ms" in text and "layla_rsi.rsix" in text
    assert parse_context(out / "layla_rsi.rsix").digin == {1: 17} and parse_context(out / "layla_rsi.rsix").anout == {
        8: 3
    }
    assert layla(["krl", "export", "--cell", str(c), "--out", str(out), "--sensor-ip", "10.10.10.1"]) == 2
    assert "would overwrite" in capsys.readouterr().err
    # check: the exported files agree with a cell that listens on that address
    c2 = write_cell(tmp_path / "cell2.toml", listen_host="10.10.10.1", listen_port=50300, sensor_type="LayLaAFP")
    assert layla(["krl", "check", str(out), "--cell", str(c2)]) == 0
    assert "ok: the controller files and the cell agree" in capsys.readouterr().out
    # someone changed the sensor type on the controller and the daemon still has the old one
    xml = out / "layla_rsi_ethernet.xml"
    xml.write_text(xml.read_text().replace("<SENTYPE>LayLaAFP<", "<SENTYPE>ImFree<"))
    assert layla(["krl", "check", str(xml), "--cell", str(c2)]) == 1
    text = capsys.readouterr().out
    assert "SENTYPE 'ImFree', but the daemon replies with Type 'LayLaAFP'" in text
    assert "the robot would reject every reply" in text


def test_cli_export_usage_errors(tmp_path, capsys):
    assert layla(["krl", "export", "--out", str(tmp_path), "--digital-input", "x"]) == 2
    assert "expected NAME=INDEX" in capsys.readouterr().err
    c = write_cell(tmp_path / "c.toml", listen_host="0.0.0.0")
    assert layla(["krl", "export", "--cell", str(c), "--out", str(tmp_path / "o")]) == 2
    assert "layla: error: rsi.listen_host is 0.0.0.0" in capsys.readouterr().err
    assert layla(["krl", "export", "--out", str(tmp_path / "o")]) == 2  # the reference cell: 127.0.0.1
    assert "--sensor-ip IP" in capsys.readouterr().err
    assert layla(["krl", "export", "--out", str(tmp_path / "o"), "--emulator"]) == 0


# ------------------------------------------------------------------ layla rsi listen vs the emulator
class Out(io.StringIO):
    """Thread-safe output that tells when the listener is bound."""

    def __init__(self):
        super().__init__()
        self.ready = threading.Event()
        self.lock = threading.Lock()

    def write(self, s):
        with self.lock:
            if "waiting for the robot" in s:
                self.ready.set()
            return super().write(s)


def listen(args: list[str], out: Out) -> tuple[threading.Thread, dict]:
    import argparse

    from cli import rsi_cmd

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    rsi_cmd.register(sub)
    ns = parser.parse_args(["rsi", "listen", *args])
    result = {}

    def run():
        result["rc"] = rsi_cmd.run_listen(ns, out=out)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    assert out.ready.wait(10), out.getvalue()
    return t, result


def exported_cell(tmp_path, **rsi) -> tuple[Path, Path]:
    rsi.setdefault("listen_port", free_port())
    c = write_cell(tmp_path / "cell.toml", **rsi)
    r, _ = export(load_cell(c), tmp_path / "krl", ExportOptions(emulator=True))
    return c, tmp_path / "krl" / r.ethernet_file


def test_listen_answers_the_emulator_configured_from_the_same_files(tmp_path):
    c, xml = exported_cell(tmp_path, sensor_type="LayLaAFP", timeout_packets=5000)
    out = Out()
    t, res = listen(["--cell", str(c), "--duration", "2.2"], out)
    cfg = EmulatorConfig.from_rsi_config(xml, start_deg=HOME)
    assert (cfg.sensor_type, cfg.timeout) == ("LayLaAFP", 5000)
    with Emulator(cfg) as emu:
        t.join(15)
        emu.wait(2)
    text = out.getvalue()
    assert res.get("rc") == 0, text
    assert re.search(r"robot connected from 127\.0\.0\.1:\d+: IPOC \d+, AIPos 90 -59\.6 59\.6 0 90 0", text)
    lines = [l for l in text.splitlines() if "packets/s" in l]
    assert lines, text
    assert re.search(
        r"\d+ packets/s  IPOC step [\d/]+ ms  gaps \d+  Delay \d+ \(max \d+\)  reply latency p50 \d+ "
        r"p99 \d+ max \d+ us",
        lines[0],
    )
    assert "RSI ended by our Stop flag" in text and "packets answered over" in text
    c_ = emu.counters()
    assert emu.status == "stopped-ok" and emu.stop_reason.code == "stop-flag", emu.stop_reason
    # nothing rejected for its content (a loaded machine may make some replies stale: late, not wrong)
    assert c_.wrong_type == 0 and c_.malformed == 0 and c_.wrong_ipoc == 0 and c_.on_time > 100
    # zero corrections: the robot did not move
    assert all(np.allclose(r.q_cmd, HOME) for r in emu.log())


def test_listen_with_the_wrong_sensor_type_is_reported_not_silent(tmp_path):
    c, xml = exported_cell(tmp_path, sensor_type="LayLaAFP", timeout_packets=60)
    out = Out()
    t, res = listen(["--cell", str(c), "--duration", "3", "--sensor-type", "ImFree", "-q"], out)
    with Emulator(EmulatorConfig.from_rsi_config(xml, start_deg=HOME)) as emu:
        emu.wait(5)
        t.join(15)
    text = out.getvalue()
    assert res.get("rc") == 1, text
    assert "WARNING: the robot does not accept our replies" in text
    assert 'SENTYPE "ImFree" (we send <Sen Type="ImFree">)' in text
    assert "the robot stopped sending after" in text
    assert emu.status == "stopped-error" and emu.stop_reason.code == "timeout"
    assert emu.counters().wrong_type > 0 and emu.counters().on_time == 0
    assert emu.counters().last_reject == 'wrong type: Type="ImFree", expected Type="LayLaAFP"'


def test_listen_without_a_robot_says_what_to_check(tmp_path, capsys):
    c = write_cell(tmp_path / "cell.toml", listen_port=free_port())
    assert layla(["rsi", "listen", "--cell", str(c), "--duration", "0.3", "-q"]) == 1
    text = capsys.readouterr().out
    assert "0 packets answered" in text and "no packet from the robot on 127.0.0.1:" in text
    assert "IP_NUMBER and PORT" in text


def test_listen_port_in_use(tmp_path, capsys):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        assert layla(["rsi", "listen", "--port", str(s.getsockname()[1]), "--duration", "0.2"]) == 2
    finally:
        s.close()
    assert "is the daemon running on it?" in capsys.readouterr().err


def test_export_with_the_laser_disabled():
    r = render(cell(), ExportOptions(laser=False, emulator=True))
    eth = parse_ethernet_config(r.files[r.ethernet_file])
    assert eth.receive_element("Laser") is None
    assert parse_context(r.files[r.context_file].encode()).anout == {}
    assert "Map2AnOut" not in r.files[r.context_file]
    assert "$ANOUT[1] = 0.0" in r.files["layla_rsi.src"]  # the program still holds the output at 0


def test_listener_verdicts_without_sockets():
    """Delay rising one per cycle although every reply was answered: 'not accepted'; Delay back
    to 0 later: it was lateness, and the verdict is withdrawn. IPOC gaps count as cycles."""
    from cli.rsi_cmd import Listener
    from layla_kuka.rsi import RsiParseError, parse_rob

    def rob(ipoc, delay):
        ax = " ".join(f'A{i}="{v}"' for i, v in enumerate(HOME, 1))
        return f'<Rob Type="KUKA"><AIPos {ax}/><ASPos {ax}/><Delay D="{delay}"/><IPOC>{ipoc}</IPOC></Rob>'.encode()

    out = io.StringIO()
    lst = Listener(ReplyFormat.for_cell(cell(sensor_type="LayLaAFP")), 4, out, timeout=100)
    addr = ("10.0.0.2", 6008)
    ipoc, delays = 1000, [0, 0, 1, 2, 3, 5, 6] + list(range(7, 30))  # 3 -> 5: the robot skipped a packet
    for k, d in enumerate(delays):
        ipoc += 8 if k == 5 else 4
        reply = lst.handle(rob(ipoc, d), addr, 0, float(k), parse_rob, RsiParseError)
        assert reply is not None and reply.startswith(b'<Sen Type="LayLaAFP"><AK A1="0.000000"')
        assert reply.endswith(b"<Stop>0</Stop><Laser>0.0000</Laser><IPOC>%d</IPOC></Sen>" % ipoc)
        lst.sent(50_000)
    assert lst.rejected and "WARNING: the robot does not accept our replies" in out.getvalue()
    assert lst.gaps == 1 and lst.max_delay == 29
    lst.handle(rob(ipoc + 4, 0), addr, 0, 99.0, parse_rob, RsiParseError)
    assert not lst.rejected and "Delay is back to 0" in out.getvalue()
    assert lst.handle(rob(ipoc + 8, 0), ("10.0.0.9", 1), 0, 99.0, parse_rob, RsiParseError) is None
    assert lst.foreign == 1
    lst.stop = True
    assert b"<Stop>1</Stop>" in lst.handle(rob(ipoc + 12, 0), addr, 0, 99.0, parse_rob, RsiParseError)


# ------------------------------------------------------------------ every export variant vs the reference structure
VARIANTS = {
    "rsi4": (dict(listen_host="10.0.0.2"), dict()),
    "rsi4-12ms": (dict(listen_host="10.0.0.2", cycle_ms=12), dict()),
    "rsi4-no-laser-no-inputs": (dict(listen_host="10.0.0.2"), dict(laser=False, digital_inputs=())),
    "rsi4-window-40": (dict(listen_host="10.0.0.2", axiscorr_deg=40.0), dict(flag=999, laser_anout=4)),
    "rsi4-emulator": (dict(), dict(emulator=True)),
    "rsi3": (dict(listen_host="10.0.0.2"), dict(rsi_version=3)),
    "rsi3-no-laser": (
        dict(listen_host="10.0.0.2"),
        dict(rsi_version=3, laser=False, digital_inputs=(("ToolReady", 17),)),
    ),
    "rsi3-emulator": (dict(), dict(rsi_version=3, emulator=True)),
}


def _params(obj, version):
    """(name, parameter id) of an exported object, in file order."""
    pid = "ParamId" if version == 4 else "ParamID"
    return [(p.get("Name"), int(p.get(pid))) for sect in obj for p in sect if sect.tag.endswith("Parameters")]


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_every_export_variant_matches_the_reference_structure(variant, tmp_path, capsys):
    import xml.etree.ElementTree as ET

    rsi, opt = VARIANTS[variant]
    c = cell(**rsi)
    out = tmp_path / "krl"
    r, paths = export(c, out, ExportOptions(**opt))
    version = opt.get("rsi_version", 4)
    assert sorted(p.name for p in paths) == sorted([f.format(n="layla_rsi") for f in FILES[version]] + ["README.txt"])
    assert check_export(out, emulator_ok=opt.get("emulator", False)) == []
    # element by element: each object's type id and parameters (names, ids, order) as the reference has them
    root = ET.parse(out / r.context_file).getroot()
    if version == 4:
        assert [ch.tag.split("}")[1] for ch in root] == ["RsiObjects", "BlueprintCollections", "Constructs"]
        objs = list(root[0])
        blueprints = {e.get("Name"): e for e in root[1].iter() if e.tag.endswith("}Element")}
    else:
        objs = list(root)
    seen = set()
    for o in objs:
        typ = o.get("ObjType").upper()
        ref = OBJECTS[typ]
        seen.add(typ)
        assert o.get("ObjTypeId" if version == 4 else "ObjTypeID") == str(ref.type_id)
        assert o.get("ObjType") == (ref.name4 if version == 4 else ref.name3)
        want = [
            (p.name, p.id4 if version == 4 else p.id3)
            for p in ref.params
            if not (typ == "DIGIN" and p.name == ("DataSize" if version == 4 else "DataType"))
        ]
        assert _params(o, version) == want, typ
        if version == 4:  # the blueprint of the type names the same parameters at the same indices
            bp = blueprints[ref.name4]
            assert bp.get("Id") == str(ref.type_id)
            assert [
                (p.get("Name"), int(p.get("Index"))) for sect in bp if sect.tag.endswith("Parameters") for p in sect
            ] == want
    assert {"ETHERNET", "AXISCORR", "AXISCORRMON", "STOP"} <= seen
    assert ("MAP2ANOUT" in seen) == opt.get("laser", True)
    if version == 3:  # RSIVisual's model and diagram have the same objects
        model = ET.parse(out / "layla_rsi.rsi").getroot()
        names = [e.get("name") for e in model.iter() if e.tag.endswith("rSIElement")]
        assert sorted(names) == sorted(o.get("ObjID") for o in objs)
        diagram = (out / "layla_rsi.rsi.diagram").read_text()
        assert all(f'name="//{n}"' in diagram for n in names)
    # layla krl check on the directory: structure and cell agree
    cf = write_cell(tmp_path / "cell.toml", **rsi)
    args = ["krl", "check", str(out), "--cell", str(cf)] + (["--emulator"] if opt.get("emulator") else [])
    if opt.get("laser", True):
        assert layla(args) == 0, capsys.readouterr().out
        assert "ok: the controller files and the cell agree" in capsys.readouterr().out
    else:  # exported without the laser: the one difference check reports is the daemon's Laser element
        assert layla(args) == 1
        text = capsys.readouterr().out
        assert text.count("problem:") == 1 and "<Laser> is not in the RECEIVE section" in text, text
    if not opt.get("emulator") and version == 4:  # the same files, checked as if for the emulator: still fine;
        assert check_export(out, emulator_ok=True) == []  # a loopback address without --emulator is not
        assert (
            layla(["krl", "export", "--cell", str(write_cell(tmp_path / "lo.toml")), "--out", str(tmp_path / "lo")])
            == 2
        )
    # the emulator loads the set
    cfg = EmulatorConfig.from_rsi_config(out / r.ethernet_file, start_deg=c.robot.home_deg)
    lo, hi = axiscorr_window(c)
    assert cfg.axiscorr_lower_deg == pytest.approx(lo) and cfg.axiscorr_upper_deg == pytest.approx(hi)
    assert cfg.inputs == tuple(
        ("Di", n, "0") for n, _ in opt.get("digital_inputs", (("ToolReady", 1), ("LaserReady", 2)))
    )
    from rsi_emulator import Controller

    assert Controller(cfg).tick().data.startswith(b'<Rob Type="KUKA">')


@pytest.mark.parametrize(
    "edit, words",
    [
        (("layla_rsi.rsix", "BlueprintCollections", "Blueprints"), "sections"),
        (
            ("layla_rsi.rsix", 'Name="Flag" ParamId="3" ParamValue="1"', 'Name="Flag" ParamId="3" ParamValue="1000"'),
            "parameter Flag=1000 outside -1..999",
        ),
        (
            ("layla_rsi.rsix", 'Name="Precision" ParamId="7"', 'Name="Precision" ParamId="8"'),
            "parameter Precision ParamId='8', expected 7",
        ),
        (("layla_rsi.rsix", 'ObjTypeId="33"', 'ObjTypeId="34"'), "ObjTypeId='34', expected 33"),
        (
            (
                "layla_rsi.rsix",
                '<Input InIdx="5" OutObjId="Ethernet_1" OutIdx="5" />',
                '<Input InIdx="6" OutObjId="Ethernet_1" OutIdx="5" />',
            ),
            "input index 6 outside the object's 6 inputs",
        ),
        (
            (
                "layla_rsi.src",
                "ret = RSI_OFF()\r\nIF (ret <> RSIOK) THEN\r\n  HALT\r\nENDIF\r\n; RSI is off",
                "$ANOUT[1] = 0.0\r\nret = RSI_OFF()\r\nIF (ret <> RSIOK) THEN\r\n  HALT\r\nENDIF\r\n; RSI is off",
            ),
            "$ANOUT written while RSI runs",
        ),
        (("layla_rsi.src", "r = RSI_OFF()\r\n", ""), "$ANOUT written in LAYLA_LINK_LOST before RSI_OFF"),
        (("layla_rsi.src", "RSI_ON(#ABSOLUTE, #IPO_FAST)", "RSI_ON(#RELATIVE)"), "no RSI_ON call"),
        (("layla_rsi.src", '"UpperLimA4", LAYLA_HI[4]', '"UpperLimX", LAYLA_HI[4]'), "does not set UpperLimA4"),
        (("layla_rsi.src", "$FLAG[1] = FALSE", "$FLAG[1000] = FALSE"), "$FLAG[1000] outside 1..999"),
        (
            ("layla_rsi_ethernet.xml", "10.0.0.2", "127.0.0.1"),
            "IP_NUMBER 127.0.0.1 is loopback: a robot cannot reach it",
        ),
    ],
)
def test_check_names_what_differs_from_the_reference(tmp_path, edit, words):
    out = tmp_path / "krl"
    export(cell(listen_host="10.0.0.2"), out)
    name, old, new = edit
    f = out / name
    with open(f, encoding="cp1252", newline="") as fh:
        text = fh.read()
    assert old in text
    with open(f, "w", encoding="cp1252", newline="") as fh:
        fh.write(text.replace(old, new))
    problems = check_export(out)
    assert any(words in p for p in problems), problems


def test_check_rsi3_set_needs_all_three_files(tmp_path):
    out = tmp_path / "krl"
    export(cell(listen_host="10.0.0.2"), out, ExportOptions(rsi_version=3))
    src = out / "layla_rsi.src"
    text = src.read_text(encoding="cp1252")
    src.write_text(text.replace("RSI_ON(#ABSOLUTE)", "RSI_ON(#ABSOLUTE, #IPO_FAST)"), encoding="cp1252")
    assert any("RSI 3 references call RSI_ON(#ABSOLUTE)" in p for p in check_export(out))
    (out / "layla_rsi.rsi.diagram").unlink()
    assert check_export(out) == [
        f"{out}: layla_rsi.rsi.diagram missing (an RSI 3 set has layla_rsi.src, layla_rsi.rsi, "
        f"layla_rsi.rsi.diagram, layla_rsi.rsi.xml, layla_rsi_ethernet.xml)"
    ]


@pytest.mark.parametrize("mode", ["consecutive", "cumulative"])
def test_listen_skip_every_tells_how_the_timeout_counts(tmp_path, mode):
    """Every 4th reply left out, Timeout 100: a consecutive counter never gets near 100 (RSI runs
    on), a cumulative one stops RSI after 100 skipped replies (1.6 s); the listener says which,
    and names the stop reason the emulator published. (Timeout 100: the listener shares this
    process with the emulator; a consecutive Timeout needs a 400 ms stall of it, which a loaded
    2-core host gives a 160 ms one at times.)"""
    c, xml = exported_cell(tmp_path, timeout_packets=100)
    out = Out()
    # the listener needs 100 skipped replies (400 packets) to tell; a starved emulator sent only
    # 262 packets in 2.5 s once (load 13 on 2 cores), so the consecutive run listens for 5 s
    duration = "2.5" if mode == "cumulative" else "5.0"
    t, res = listen(["--cell", str(c), "--duration", duration, "--skip-every", "4", "-q"], out)
    cfg = EmulatorConfig.from_rsi_config(xml, start_deg=HOME, timeout_mode=mode, status_file="auto")
    with Emulator(cfg) as emu:
        t.join(15)
        emu.wait(3)
    text = out.getvalue()
    if mode == "cumulative":
        assert emu.stop_reason.code == "timeout", emu.stop_reason
        assert "the Timeout counts late cycles CUMULATIVELY" in text, text
        assert "stop reason (RSI emulator): RSI stopped with an error: RSI timeout: 100 (cumulative) cycles" in text
        assert res.get("rc") == 1
    else:
        # on a loaded machine a late reply of ours can add a second late cycle in a row, never ten
        assert emu.stop_reason.code == "stop-flag", emu.stop_reason
        assert "the Timeout counts CONSECUTIVE late cycles" in text, text
        assert res.get("rc") == 0
    # the robot held its zero correction through the skipped replies: it did not move
    assert all(np.allclose(r.q_cmd, HOME) for r in emu.log())
    assert sum(r.held for r in emu.log()) >= 99
