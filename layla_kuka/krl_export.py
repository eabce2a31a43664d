"""``layla krl export``: the KR C4 controller files, rendered from the cell configuration.

Three files go onto the controller, and every value in them comes from the cell file
(:class:`layla_planner.cell.CellConfig`), so the robot and the daemon cannot disagree:

* ``<name>.src`` — the KRL program: PTP to ``robot.home_deg``, ``RSI_CREATE``,
  ``RSI_ON(#ABSOLUTE, #IPO_FAST | #IPO)`` (``rsi.cycle_ms`` 4 or 12), ``RSI_MOVECORR()`` until
  the daemon's ``<Stop>1</Stop>``, laser set-point off, ``RSI_OFF``, ``RSI_DELETE``;
* ``<name>_ethernet.xml`` — the RSI Ethernet configuration
  (:func:`layla_kuka.rsi_config.ethernet_config_for_cell`: ``rsi.listen_host`` /
  ``listen_port`` / ``sensor_type``, AK.A1..A6 + Stop + Laser received, RIst, RSol, AIPos,
  ASPos, Delay and digital inputs sent);
* the RSI context — RSI 4.x ``<name>.rsix`` (default) or RSI 3.x ``<name>.rsi.xml``:
  ETHERNET (``Timeout`` = ``rsi.timeout_packets``, ``Flag``, ``Precision``), AXISCORR with the
  window ``rsi.axiscorr_deg`` or, when None, exactly the axis software limits of the robot
  model relative to home, AXISCORRMON at the same size (the controller's default overall
  limit is only 6°), STOP (ExitMoveCorr) on the Stop channel, MAP2ANOUT from the Laser channel
  to ``$ANOUT[laser_anout]``, one DIGIN per digital input;

plus a ``README.txt`` saying where each file goes. Templates: ``layla_kuka/krl/``.
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from .krl_reference import OBJECTS
from .rsi import AXES
from .rsi_config import (
    DEFAULT_DIGITAL_INPUTS,
    LASER_TAG,
    STOP_EXIT_MOVECORR,
    STOP_TAG,
    EthernetConfig,
    RsiConfigError,
    ethernet_config_for_cell,
    write_ethernet_config,
)

__all__ = ["ExportOptions", "ExportError", "Rendered", "render", "export", "axiscorr_window", "TARGETS"]

#: What each context format targets.
TARGETS = {
    4: "KUKA.RobotSensorInterface 4.x (KSS 8.5 / 8.6, KR C4; .rsix context, edited in WorkVisual 6+)",
    3: "KUKA.RobotSensorInterface 3.x (3.1 - 3.3, KSS 8.2 - 8.4, KR C4; .rsi.xml context, edited in RSIVisual)",
}
_KRL_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,23}\Z")
_PLACEHOLDER = re.compile(r"\{\{(\w+)\}\}")
#: AXISCORRMON limits of the external axes (unused on a 6-axis cell; KUKA's default).
_MAX_E = 6.0


class ExportError(ValueError):
    """The cell (or an option) cannot be exported; the message says which value and why."""


@dataclass(frozen=True)
class ExportOptions:
    """Choices that are not in the cell file.

    Attributes:
        name: base name of the files and of the KRL program (a KRL name, ≤ 24 characters).
        rsi_version: 4 (``.rsix``) or 3 (``.rsi.xml``).
        sensor_ip: our address on the RSI network (default: the cell's ``rsi.listen_host``).
        laser_anout: ``$ANOUT`` index the laser power set-point goes to (0..1 → 0..10 V).
        laser: route the daemon's laser set-point to ``$ANOUT[laser_anout]``; False: no Laser
            element and no MAP2ANOUT (the robot ignores the set-point: first runs without the
            laser; the KRL program still holds the output at 0).
        digital_inputs: name → ``$IN`` index, sent to LayLa as ``<Di NAME=".."/>``.
        flag: ``$FLAG`` index the ETHERNET object sets when the link is interrupted (1..999,
            the range of the ETHERNET object's Flag parameter; the program resets it).
        precision: decimals of the positions the robot sends.
        home_velocity: axis speed and acceleration of the PTP moves to home, % (1..100).
        interrupt: KRL interrupt number of the link-lost handler.
        emulator: the files are for the RSI emulator on this machine: a loopback sensor
            address is allowed (a real robot cannot reach it: without this it is an error).
    """

    name: str = "layla_rsi"
    rsi_version: int = 4
    sensor_ip: str | None = None
    laser_anout: int = 1
    laser: bool = True
    digital_inputs: tuple[tuple[str, int], ...] = tuple(DEFAULT_DIGITAL_INPUTS.items())
    flag: int = 1
    precision: int = 4
    home_velocity: int = 10
    interrupt: int = 20
    emulator: bool = False


@dataclass
class Rendered:
    """The rendered files (name → text), the Ethernet configuration and warnings for people."""

    files: dict[str, str]
    ethernet: EthernetConfig
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    warnings: list[str] = field(default_factory=list)

    @property
    def context_file(self) -> str:
        return next(n for n in self.files if n.endswith((".rsix", ".rsi.xml")))

    @property
    def ethernet_file(self) -> str:
        return next(n for n in self.files if n.endswith("_ethernet.xml"))


def _template(name: str) -> str:
    return (resources.files("layla_kuka") / "krl" / name).read_text(encoding="utf-8")


def _fill(text: str, values: dict[str, object]) -> str:
    def sub(m):
        key = m.group(1)
        if key not in values:
            raise KeyError(f"template placeholder {{{{{key}}}}} has no value")
        return str(values[key])

    return _PLACEHOLDER.sub(sub, text)


def _num(v: float) -> str:
    """A limit as written into the context: up to 4 decimals, no trailing zeros, no -0."""
    s = f"{round(float(v), 4) + 0.0:.4f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def axiscorr_window(cell) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """AXISCORR lower/upper correction per axis (deg) relative to home, as exported.

    ``rsi.axiscorr_deg`` None: exactly the robot model's software limits minus home (the whole
    workspace is reachable from home by correction); otherwise ±axiscorr_deg, cut at the
    software limits. Raises :class:`ExportError` when home is outside the limits.
    """
    robot = cell.robot_model()
    lo = np.round(np.degrees(robot.lower), 6)
    hi = np.round(np.degrees(robot.upper), 6)
    home = np.asarray(cell.robot.home_deg, float)
    for ax, h, a, b in zip(AXES, home, lo, hi):
        if not a <= h <= b:
            raise ExportError(f"robot.home_deg {ax}={h:g}° is outside the software limits [{a:g}, {b:g}]°")
    lower, upper = lo - home, hi - home
    if cell.rsi.axiscorr_deg is not None:
        w = float(cell.rsi.axiscorr_deg)
        if not w > 0:
            raise ExportError(f"rsi.axiscorr_deg must be > 0, got {w:g}")
        lower, upper = np.maximum(lower, -w), np.minimum(upper, w)
    return tuple(float(round(v, 4)) for v in lower), tuple(float(round(v, 4)) for v in upper)


def _check(cell, opt: ExportOptions) -> tuple[str, list[str]]:
    """Validate; returns the sensor IP and warnings."""
    warnings = []
    if not _KRL_NAME.match(opt.name):
        raise ExportError(
            f"name {opt.name!r} must be a KRL name: a letter, then letters, digits or _, at most 24 characters"
        )
    if opt.rsi_version not in TARGETS:
        raise ExportError(f"rsi_version must be 3 or 4, got {opt.rsi_version}")
    if cell.rsi.cycle_ms not in (4, 12):
        raise ExportError(f"rsi.cycle_ms must be 4 (#IPO_FAST) or 12 (#IPO), got {cell.rsi.cycle_ms}")
    if cell.rsi.timeout_packets < 1:
        raise ExportError(f"rsi.timeout_packets must be >= 1, got {cell.rsi.timeout_packets}")
    if not 1 <= opt.laser_anout <= 32:
        raise ExportError(f"laser analog output must be 1..32 ($ANOUT), got {opt.laser_anout}")
    if not 1 <= opt.flag <= 999:
        raise ExportError(f"--flag must be a $FLAG index 1..999 (the ETHERNET object's Flag range), got {opt.flag}")
    if opt.rsi_version == 3 and cell.rsi.cycle_ms != 4:
        raise ExportError(
            f"RSI 3 export: rsi.cycle_ms must be 4 (RSI_ON(#ABSOLUTE), as the RSI 3 references run), "
            f"got {cell.rsi.cycle_ms}"
        )
    if not 1 <= opt.precision <= 9:
        raise ExportError(f"precision must be 1..9 decimals, got {opt.precision}")
    if not 1 <= opt.home_velocity <= 100:
        raise ExportError(f"home velocity must be 1..100 %, got {opt.home_velocity}")
    names = [n for n, _ in opt.digital_inputs]
    if len(set(names)) != len(names):
        raise ExportError(f"digital input names must be distinct: {names}")
    for n, i in opt.digital_inputs:
        if not 1 <= i <= 8192:
            raise ExportError(f"digital input {n}: $IN index must be 1..8192, got {i}")
    ip = opt.sensor_ip or cell.rsi.listen_host
    try:
        addr = ipaddress.IPv4Address(ip)
    except ValueError:
        raise ExportError(
            f"the robot needs our IPv4 address on the RSI network, got {ip!r} (rsi.listen_host or --sensor-ip)"
        ) from None
    if addr.is_unspecified:
        raise ExportError(
            f"rsi.listen_host is {ip}: give the daemon's address on the RSI network "
            f"(--sensor-ip, or set rsi.listen_host)"
        )
    if addr.is_loopback and not opt.emulator:
        raise ExportError(
            f"the robot cannot reach {ip} (loopback): give the daemon's address on the RSI network "
            f"with --sensor-ip IP (or set rsi.listen_host); --emulator exports for the RSI emulator "
            f"on this machine"
        )
    if addr.is_loopback:
        warnings.append(f"IP_NUMBER {ip} is loopback: exported for the emulator (--emulator), unreachable for a robot")
    elif addr in ipaddress.IPv4Network("192.168.0.0/24"):
        warnings.append(f"IP_NUMBER {ip}: KUKA reserves 192.168.0.x on the controller; use another subnet")
    return ip, warnings


@dataclass(frozen=True)
class _Obj:
    """One object of the context, version-neutral: type (RSI 3 name), id stem, parameters
    (name, value) in reference order, inputs (input index, source object, source output), from 0."""

    type: str
    stem: str
    params: tuple[tuple[str, object], ...]
    inputs: tuple[tuple[int, "str", int], ...] = ()
    at: tuple[int, int] = (0, 0)


def _context_objects(ctx: dict) -> list[_Obj]:
    """The objects of LayLa's context (RSI 3 type names; ids via :func:`_ids`)."""
    di = ctx["digital_inputs"]
    lo, hi, mx = ctx["lower"], ctx["upper"], ctx["monitor"]
    objs = [
        _Obj(
            "ETHERNET",
            "ETHERNET",
            (
                ("ConfigFile", ctx["ethernet_file"]),
                ("Timeout", ctx["timeout"]),
                ("Flag", ctx["flag"]),
                ("Precision", ctx["precision"]),
            ),
            tuple((k, f"DIGIN{k + 1}", 0) for k in range(len(di))),
            at=(600, 200),
        ),
        _Obj(
            "AXISCORR",
            "AXISCORR",
            tuple((f"LowerLim{a}", _num(lo[i])) for i, a in enumerate(AXES))
            + tuple((f"UpperLim{a}", _num(hi[i])) for i, a in enumerate(AXES)),
            tuple((i, "ETHERNET", i) for i in range(6)),
            at=(930, 200),
        ),
        _Obj(
            "AXISCORRMON",
            "AXISCORRMON",
            tuple((f"Max{a}", _num(mx[i])) for i, a in enumerate(AXES))
            + tuple((f"MaxE{i + 1}", _num(_MAX_E)) for i in range(6)),
            at=(1200, 200),
        ),
        _Obj(
            "STOP",
            "STOP",
            (("Mode", STOP_EXIT_MOVECORR), ("Channel", 0)),
            ((0, "ETHERNET", ctx["stop_channel"] - 1),),
            at=(930, 600),
        ),
    ]
    if ctx["laser_channel"] is not None:
        objs.append(
            _Obj(
                "MAP2ANOUT",
                "MAP2ANOUT",
                (("Index", ctx["laser_anout"]),),
                ((0, "ETHERNET", ctx["laser_channel"] - 1),),
                at=(930, 700),
            )
        )
    for k, (_, index) in enumerate(di):
        objs.append(_Obj("DIGIN", f"DIGIN{k + 1}", (("Index", index), ("DataType", 0)), at=(300, 200 + 100 * k)))
    return objs


def _ids(objs: list[_Obj], version: int) -> dict[str, str]:
    """Stem → object id as written for ``version`` (RSI 4: ``Ethernet_1``, RSI 3: ``ETHERNET1``)."""
    out = {}
    for o in objs:
        ref = OBJECTS[o.type]
        n = o.stem[len(o.type) :] or "1"
        out[o.stem] = f"{ref.name4}_{n}" if version == 4 else f"{o.type}{n}"
    return out


def _param_name3(o: _Obj, name: str) -> str:
    return "DataSize" if (o.type == "DIGIN" and name == "DataType") else name


def _objects_rsi4(ctx: dict) -> tuple[str, str, str]:
    """RsiObjects, BlueprintCollections and Constructs of an RSI 4.x .rsix (indices from 0)."""
    objs = _context_objects(ctx)
    ids = _ids(objs, 4)
    o, c = [], []
    p = "         "
    for ob in objs:
        ref = OBJECTS[ob.type]
        oid = ids[ob.stem]
        o.append(f'      <RsiObject ObjTypeId="{ref.type_id}" ObjType="{ref.name4}" ObjId="{oid}">')
        if ob.inputs:
            o.append(p + "<Inputs>")
            o.extend(f'{p}   <Input InIdx="{i}" OutObjId="{ids[src]}" OutIdx="{out}" />' for i, src, out in ob.inputs)
            o.append(p + "</Inputs>")
        o.append(p + "<Parameters>")
        for name, value in ob.params:
            pr = ref.params_by_name[name]
            extra = 'IsRuntime="false" ' if name == "ConfigFile" else ""
            o.append(f'{p}   <Parameter {extra}Name="{name}" ParamId="{pr.id4}" ParamValue="{value}" />')
        o.append(p + "</Parameters>")
        o.append("      </RsiObject>")
        x, y = ob.at
        c.append(
            f'      <Construct Name="{oid}" BlueprintName="{ref.name4}" BlueprintCollection="RSI" Location="{x},{y}">'
        )
        if ob.inputs:
            port = "Corr{a}" if ob.type == "AXISCORR" else "In{n}"
            c.append(p + "<Inputs>")
            c.extend(
                f'{p}   <Input Name="{port.format(a=AXES[i] if i < 6 else i, n=i + 1)}" SourceObject="{ids[src]}" '
                f'SourcePort="Out{out + 1}" />'
                for i, src, out in ob.inputs
            )
            c.append(p + "</Inputs>")
        shown = [
            (n, v) for n, v in ob.params if not n.startswith("MaxE") and not (ob.type == "STOP") and n != "DataType"
        ]
        if shown:
            c.append(p + "<Parameters>")
            for n, v in shown:
                kind = {"string": "StringParameter", "int": "IntParameter"}.get(
                    ref.params_by_name[n].kind, "DoubleParameter"
                )
                c.append(f'{p}   <{kind} Name="{n}" Value="{v}" />')
            c.append(p + "</Parameters>")
        c.append("      </Construct>")
    return "\n".join(o), _blueprints_rsi4(sorted({ob.type for ob in objs})), "\n".join(c)


#: Blueprint subsets the element types are listed under (WorkVisual's palette).
_SUBSET = {
    "ETHERNET": "Communication",
    "DIGIN": "Communication",
    "MAP2ANOUT": "Communication",
    "AXISCORR": "Motion",
    "AXISCORRMON": "Motion",
    "STOP": "Motion",
}
_IN_PORTS = {"AXISCORR": [f"Corr{a}" for a in AXES], "STOP": ["In1"], "MAP2ANOUT": ["In1"], "ETHERNET": ["In1"]}
_OUT_PORTS = {
    "AXISCORR": ["Stat", *AXES],
    "AXISCORRMON": [*AXES, *(f"E{i}" for i in range(1, 7))],
    "DIGIN": ["Out1"],
    "ETHERNET": ["Out1"],
}


def _blueprints_rsi4(types: list[str]) -> str:
    """The BlueprintCollections section: the editor's blueprint of every element type the
    context uses (ports, parameters with index, range and default), as WorkVisual keeps them."""
    p = "      "
    out = [
        "   <!-- Do not change! Blueprints of the element types this context uses (WorkVisual's editor reads them). -->",
        '   <BlueprintCollections SchemaVersion="2.0.0" xmlns="RsiBlueprint">',
        '      <BlueprintCollection Name="RSI" Version="2.1.0">',
    ]
    for subset in ("Communication", "Motion"):
        members = [t for t in types if _SUBSET[t] == subset]
        if not members:
            continue
        out.append(f'{p}   <Subset Name="{subset}">')
        for t in members:
            ref = OBJECTS[t]
            out.append(f'{p}      <Element Name="{ref.name4}" Id="{ref.type_id}">')
            ins = _IN_PORTS.get(t, [])
            if ins:
                out.append(f"{p}         <Inputs>")
                for i, n in enumerate(ins):
                    dyn = (
                        f' IsMandatory="false" IsDynamic="true" DynamicCopiesCount="{ref.inputs}"'
                        if ref.dynamic_inputs
                        else ""
                    )
                    out.append(f'{p}            <Input Name="{n}" Index="{i}"{dyn} />')
                out.append(f"{p}         </Inputs>")
            outs = _OUT_PORTS.get(t, [])
            if outs:
                out.append(f"{p}         <Outputs>")
                for i, n in enumerate(outs):
                    dyn = f' IsDynamic="true" DynamicCopiesCount="{ref.outputs}"' if t == "ETHERNET" else ""
                    out.append(f'{p}            <Output Name="{n}" Index="{i}"{dyn} />')
                out.append(f"{p}         </Outputs>")
            out.append(f"{p}         <Parameters>")
            for pr in ref.params:
                if t == "DIGIN" and pr.name == "DataSize":
                    continue
                kind = {"string": "StringParameter", "int": "IntParameter"}.get(pr.kind, "DoubleParameter")
                rng = (f' Min="{pr.min:g}"' if pr.min is not None else "") + (
                    f' Max="{pr.max:g}"' if pr.max is not None else ""
                )
                runtime = ' CanBeSetAtRuntime="false"' if pr.name == "ConfigFile" else ""
                default = _BLUEPRINT_DEFAULTS.get((t, pr.name), "0")
                out.append(
                    f'{p}            <{kind} Name="{pr.name}" Index="{pr.id4}"{runtime}{rng} Default="{default}" />'
                )
            out.append(f"{p}         </Parameters>")
            out.append(f"{p}      </Element>")
        out.append(f"{p}   </Subset>")
    out += ["      </BlueprintCollection>", "   </BlueprintCollections>"]
    return "\n".join(out)


_BLUEPRINT_DEFAULTS = {
    ("ETHERNET", "ConfigFile"): "RSIEthernet.xml",
    ("ETHERNET", "Timeout"): "10",
    ("ETHERNET", "Flag"): "-1",
    ("ETHERNET", "Precision"): "1",
    ("STOP", "Mode"): "4",
    ("MAP2ANOUT", "Index"): "1",
    ("DIGIN", "Index"): "1",
    **{("AXISCORR", f"LowerLim{a}"): "-5" for a in AXES},
    **{("AXISCORR", f"UpperLim{a}"): "5" for a in AXES},
    **{("AXISCORRMON", f"Max{a}"): "6" for a in AXES},
    **{("AXISCORRMON", f"MaxE{i}"): "6" for i in range(1, 7)},
}


def _objects_rsi3(ctx: dict) -> tuple[str, str, str]:
    """The RSI 3.x set: RSIObjects of the .rsi.xml (indices from 1), the RSIVisual model
    (.rsi) and its diagram (.rsi.diagram)."""
    objs = _context_objects(ctx)
    ids = _ids(objs, 3)
    o = []
    p = "    "
    for ob in objs:
        ref = OBJECTS[ob.type]
        o.append(f'  <RSIObject ObjType="{ob.type}" ObjTypeID="{ref.type_id}" ObjID="{ids[ob.stem]}">')
        if ob.inputs:
            o.append(p + "<Inputs>")
            o.extend(
                f'{p}  <Input InIdx="{i + 1}" OutObjID="{ids[src]}" OutIdx="{out + 1}" />' for i, src, out in ob.inputs
            )
            o.append(p + "</Inputs>")
        o.append(p + "<Parameters>")
        for name, value in ob.params:
            n3 = _param_name3(ob, name)
            extra = 'IsRuntime="false" ' if name == "ConfigFile" else ""
            o.append(
                f'{p}  <Parameter Name="{n3}" ParamID="{ref.params_by_name[n3].id3}" ParamValue="{value}" {extra}/>'
            )
        o.append(p + "</Parameters>")
        o.append("  </RSIObject>")
    return "\n".join(o), _model_rsi3(objs, ids), _diagram_rsi3(objs, ids)


def _ports3(ob: _Obj, objs: list[_Obj]) -> tuple[list[str], list[str]]:
    if ob.type == "ETHERNET":
        n_out = max(i for o in objs for _, src, i in o.inputs if src == "ETHERNET") + 1
        return [f"In{k + 1}" for k in range(max(1, len(ob.inputs)))], [f"Out{k + 1}" for k in range(n_out)]
    return _IN_PORTS.get(ob.type, []), _OUT_PORTS.get(ob.type, [])


def _model_rsi3(objs: list[_Obj], ids: dict[str, str]) -> str:
    """The RSIVisual model (.rsi): every element with its ports, wiring and parameters."""
    kinds = {"string": "System.FileName", "int": "System.Int32", "double": "System.Double"}
    lines = [
        '<?xml version="1.0" encoding="utf-8"?>',
        '<rSIModel dslVersion="1.0.0.0" name="" xmlns="http://schemas.microsoft.com/dsltools/RSIVisual">',
        "  <rSIObjects>",
    ]
    for ob in objs:
        ref = OBJECTS[ob.type]
        ins, outs = _ports3(ob, objs)
        dyn = ref.inputs if ref.dynamic_inputs else 0
        lines.append(
            f'    <rSIElement name="{ids[ob.stem]}" objType="{ob.type}" objTypeID="{ref.type_id}" '
            f'maxInputs="{dyn}" maxOutputs="{ref.outputs if ob.type == "ETHERNET" else 0}">'
        )
        if ins:
            wired = {i: (src, out) for i, src, out in ob.inputs}
            lines.append("      <rSIInPorts>")
            for i, n in enumerate(ins):
                if i in wired:
                    src, out = wired[i]
                    src_outs = _ports3(next(x for x in objs if x.stem == src), objs)[1]
                    lines += [
                        f'        <rSIInPort name="{n}" mandatory="false">',
                        "          <source>",
                        f'            <rSIOutPortMoniker name="//{ids[src]}/{src_outs[out]}" />',
                        "          </source>",
                        "        </rSIInPort>",
                    ]
                else:
                    lines.append(f'        <rSIInPort name="{n}" mandatory="false" />')
            lines.append("      </rSIInPorts>")
        if outs:
            lines.append("      <rSIOutPorts>")
            lines += [f'        <rSIOutPort name="{n}" />' for n in outs]
            lines.append("      </rSIOutPorts>")
        lines.append("      <rSIParameters>")
        for name, value in ob.params:
            n3 = _param_name3(ob, name)
            pr = ref.params_by_name[n3]
            lo = -2147483648 if pr.min is None else f"{pr.min:g}"
            hi = 2147483647 if pr.max is None else f"{pr.max:g}"
            rt = ' isRuntime="false"' if name == "ConfigFile" else ""
            lines.append(
                f'        <rSIParameter name="{n3}" value="{value}" paramType="{kinds[pr.kind]}" minVal="{lo}" '
                f'maxVal="{hi}" isEnum="false"{rt} index="{pr.id3}" />'
            )
        lines.append("      </rSIParameters>")
        lines.append("    </rSIElement>")
    lines += ["  </rSIObjects>", "</rSIModel>"]
    return "\n".join(lines)


def _diagram_rsi3(objs: list[_Obj], ids: dict[str, str]) -> str:
    """The RSIVisual layout (.rsi.diagram): one shape per element with its port shapes, one
    connector per wire (ids are stable: derived from the element and port names)."""
    import uuid

    def sid(*parts) -> str:
        return str(uuid.uuid5(uuid.NAMESPACE_URL, "layla-rsi/" + "/".join(parts)))

    lines = [
        '<?xml version="1.0" encoding="utf-8"?>',
        '<rSIObjectDiagram dslVersion="1.0.0.0" absoluteBounds="0, 0, 16, 14" name="layla">',
        '  <rSIModelMoniker name="/" />',
        "  <nestedChildShapes>",
    ]
    for ob in objs:
        ins, outs = _ports3(ob, objs)
        x, y = ob.at[0] / 100.0, ob.at[1] / 100.0
        h = 0.5 + 0.4 * max(len(ins), len(outs), 1)
        oid = ids[ob.stem]
        lines.append(
            f'    <rSIElementShape Id="{sid(oid)}" absoluteBounds="{x:g}, {y:g}, 1.5, {h:g}" fillColor="BlanchedAlmond">'
        )
        lines.append(f'      <rSIElementMoniker name="//{oid}" />')
        lines.append("      <relativeChildShapes>")
        for k, n in enumerate(ins):
            lines += [
                f'        <rSIInPortShape Id="{sid(oid, "in", n)}" absoluteBounds="{x - 0.4:g}, {y + 0.25 + 0.4 * k:g}, 0.4, 0.075" fillColor="White">',
                f'          <rSIInPortMoniker name="//{oid}/{n}" />',
                "        </rSIInPortShape>",
            ]
        for k, n in enumerate(outs):
            lines += [
                f'        <rSIOutPortShape Id="{sid(oid, "out", n)}" absoluteBounds="{x + 1.5:g}, {y + 0.25 + 0.4 * k:g}, 0.4, 0.075" fillColor="White">',
                f'          <rSIOutPortMoniker name="//{oid}/{n}" />',
                "        </rSIOutPortShape>",
            ]
        lines += ["      </relativeChildShapes>", "    </rSIElementShape>"]
    for ob in objs:
        ins, _ = _ports3(ob, objs)
        for i, src, out in ob.inputs:
            src_outs = _ports3(next(x for x in objs if x.stem == src), objs)[1]
            lines += [
                "    <rSISignalConnector>",
                "      <nodes>",
                f'        <rSIInPortShapeMoniker Id="{sid(ids[ob.stem], "in", ins[i])}" />',
                f'        <rSIOutPortShapeMoniker Id="{sid(ids[src], "out", src_outs[out])}" />',
                "      </nodes>",
                "    </rSISignalConnector>",
            ]
    lines += ["  </nestedChildShapes>", "</rSIObjectDiagram>"]
    return "\n".join(lines)


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("layla")
    except Exception:  # pragma: no cover - source tree
        return "unknown"


def render(
    cell, options: ExportOptions | None = None, *, cell_source: str | None = None, now: _dt.datetime | None = None
) -> Rendered:
    """Render the controller files for ``cell`` (nothing is written).

    Raises:
        ExportError: a value the controller cannot take (home outside the limits, no usable IP,
            a bad option).
    """
    opt = options or ExportOptions()
    ip, warnings = _check(cell, opt)
    lower, upper = axiscorr_window(cell)
    try:
        eth = ethernet_config_for_cell(cell, sensor_ip=ip, digital_inputs=opt.digital_inputs, laser=opt.laser)
    except RsiConfigError as e:
        raise ExportError(str(e)) from None
    now = now or _dt.datetime.now().replace(microsecond=0)
    generated = (
        f"Generated by 'layla krl export' (LayLa {_version()}) on {now.isoformat(sep=' ')} from "
        f"{cell_source or 'the default cell configuration'}."
    )
    ethernet_file = f"{opt.name}_ethernet.xml"
    context_file = f"{opt.name}.rsix" if opt.rsi_version == 4 else f"{opt.name}.rsi.xml"
    monitor = tuple(max(abs(a), abs(b)) for a, b in zip(lower, upper))
    stop_el, laser_el = eth.receive_element(STOP_TAG), eth.receive_element(LASER_TAG)
    ctx = dict(
        ethernet_file=ethernet_file,
        timeout=cell.rsi.timeout_packets,
        flag=opt.flag,
        precision=opt.precision,
        lower=lower,
        upper=upper,
        monitor=monitor,
        stop_channel=stop_el.indx,
        laser_channel=laser_el.indx if laser_el is not None else None,
        laser_anout=opt.laser_anout,
        digital_inputs=list(opt.digital_inputs),
    )
    ipo_mode = "#IPO_FAST" if cell.rsi.cycle_ms == 4 else "#IPO"
    home = "{" + ", ".join(f"{a} {_num(v)}" for a, v in zip(AXES, cell.robot.home_deg)) + "}"
    values = dict(
        name=opt.name,
        cell=cell.name,
        generated=generated,
        target=TARGETS[opt.rsi_version],
        context_file=context_file,
        ethernet_file=ethernet_file,
        home=home,
        home_vel=opt.home_velocity,
        cycle_ms=cell.rsi.cycle_ms,
        ipo_mode=ipo_mode,
        ip=eth.ip_number,
        port=eth.port,
        sentype=eth.sentype,
        timeout=cell.rsi.timeout_packets,
        flag=opt.flag,
        laser_anout=opt.laser_anout,
        interrupt=opt.interrupt,
        precision=opt.precision,
        create_arg=opt.name if opt.rsi_version == 4 else f"{opt.name}.rsi",
        create_note=(
            "RSI 4.x: the context name without extension (" + context_file + ")"
            if opt.rsi_version == 4
            else "RSI 3.x: the .rsi name; the controller runs " + context_file
        ),
    )
    ac = "AxisCorr_1" if opt.rsi_version == 4 else "AXISCORR1"
    acm = "AxisCorrMon_1" if opt.rsi_version == 4 else "AXISCORRMON1"
    wv = []
    for i, a in enumerate(AXES):
        wv.append(f"LAYLA_HOME[{i + 1}] = {_num(cell.robot.home_deg[i])}")
        wv.append(f"LAYLA_XLO[{i + 1}] = {_num(lower[i])}")
        wv.append(f"LAYLA_XHI[{i + 1}] = {_num(upper[i])}")
    wc = []
    for i, a in enumerate(AXES):
        for obj, par, var in (
            (ac, f"LowerLim{a}", "LAYLA_LO"),
            (ac, f"UpperLim{a}", "LAYLA_HI"),
            (acm, f"Max{a}", "LAYLA_MAX"),
        ):
            wc += [
                f'ret = RSI_SETPUBLICPAR(CONTID, "{obj}", "{par}", {var}[{i + 1}])',
                "IF (ret <> RSIOK) THEN",
                "  HALT",
                "ENDIF",
            ]
    more = [f"{opt.name}.rsi", f"{opt.name}.rsi.diagram"] if opt.rsi_version == 3 else []
    values.update(
        more_files_krl="".join(f";   C:\\KRC\\ROBOTER\\Config\\User\\Common\\SensorInterface\\{m}\n" for m in more)
    )
    values.update(
        window_values="\n".join(wv),
        window_calls="\n".join(wc),
        rsi_on_args="#ABSOLUTE" if opt.rsi_version == 3 else f"#ABSOLUTE, {ipo_mode}",
    )
    files: dict[str, str] = {}
    files[f"{opt.name}.src"] = _fill(_template("layla_rsi.src.in"), values)
    comments = {
        "DEF_Delay": "late cycles counted by the robot (the Timeout counter)",
        "AK.A1": "total axis correction, deg, relative to the position at RSI_ON (home)",
        STOP_TAG: "1: end RSI_MOVECORR() (STOP object, ExitMoveCorr)",
        LASER_TAG: f"laser power fraction 0..1 -> $ANOUT[{opt.laser_anout}]; HOLDON 0: off on a late cycle",
    }
    for n, index in opt.digital_inputs:
        comments[f"Di.{n}"] = f"$IN[{index}] (DIGIN object)"
    files[ethernet_file] = write_ethernet_config(
        eth,
        header=[generated, f"RSI Ethernet configuration of LayLa cell '{cell.name}'. Same format in RSI 3.x and 4.x."],
        comments=comments,
    )
    if opt.rsi_version == 4:
        objects, blueprints, constructs = _objects_rsi4(ctx)
        files[context_file] = _fill(
            _template("context.rsix.in"), dict(values, objects=objects, blueprints=blueprints, constructs=constructs)
        )
    else:
        objects, model, diagram = _objects_rsi3(ctx)
        files[context_file] = _fill(_template("context.rsi.xml.in"), dict(values, objects=objects))
        files[f"{opt.name}.rsi"] = model + "\n"
        files[f"{opt.name}.rsi.diagram"] = diagram + "\n"

    elements = []
    for section, els in (("robot sends", eth.send), ("LayLa replies", eth.receive)):
        for el in els:
            where = "INTERNAL" if el.internal else f"channel {el.indx}"
            hold = "" if el.holdon is None else f", HOLDON {int(el.holdon)}"
            elements.append(f"  {section:<14} {el.tag:<16} {el.type:<7} {where}{hold}")
    wiring = [
        f"  ETHERNET  ConfigFile {ethernet_file}, Timeout {cell.rsi.timeout_packets}, Flag {opt.flag}, "
        f"Precision {opt.precision}",
        "  AXISCORR  CorrA1..CorrA6 <- ETHERNET Out1..Out6, limits below",
        "  AXISCORRMON  MaxA1..MaxA6 = " + " ".join(_num(v) for v in monitor),
        f"  STOP      In1 <- ETHERNET Out{stop_el.indx}, Mode ExitMoveCorr",
    ]
    if laser_el is not None:
        wiring.append(f"  MAP2ANOUT In1 <- ETHERNET Out{laser_el.indx}, Index {opt.laser_anout}")
    else:
        wiring.append("  (no MAP2ANOUT: exported with the laser disabled; the daemon's <Laser> is ignored)")
    for k, (n, index) in enumerate(opt.digital_inputs):
        wiring.append(f"  DIGIN     Index {index}, Bit -> ETHERNET In{k + 1} ({n})")
    window = "\n".join(
        f"  {a}: {_num(lo):>9} .. {_num(hi):<9}  (limits {_num(lo + h)} .. {_num(hi + h)}, home {_num(h)})"
        for a, lo, hi, h in zip(AXES, lower, upper, cell.robot.home_deg)
    )
    width = max(len(f"{opt.name}.src"), len(context_file), len(ethernet_file))
    files["README.txt"] = _fill(
        _template("README.txt.in"),
        dict(
            values,
            elements="\n".join(elements),
            diagram="\n".join(wiring),
            window=window,
            src_pad=" " * (width - len(opt.name) - 4),
            context_pad=" " * (width - len(context_file)),
            ethernet_pad=" " * (width - len(ethernet_file)),
            more_files="".join(
                f"  {m:<{width}} -> C:\\KRC\\ROBOTER\\Config\\User\\Common\\SensorInterface\\  (RSIVisual)\n"
                for m in more
            ),
        ),
    )
    files = {n: t.replace("\r\n", "\n").replace("\n", "\r\n") for n, t in files.items()}  # the controller is Windows
    return Rendered(files, eth, lower, upper, warnings)


def export(
    cell,
    out_dir: str | Path,
    options: ExportOptions | None = None,
    *,
    cell_source: str | None = None,
    overwrite: bool = True,
) -> tuple[Rendered, list[Path]]:
    """Render and write the files into ``out_dir`` (created); returns what was rendered and the
    paths written. ``overwrite=False`` refuses to replace existing files."""
    r = render(cell, options, cell_source=cell_source)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ExportError(f"{out} exists and is not a directory")
    if not overwrite:
        clash = [n for n in r.files if (out / n).exists()]
        if clash:
            raise ExportError(f"{out}: would overwrite {', '.join(clash)} (use --force)")
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for n, text in r.files.items():
        p = out / n
        with open(p, "w", encoding="cp1252", errors="replace", newline="") as f:
            f.write(text)
        paths.append(p)
    return r, paths
