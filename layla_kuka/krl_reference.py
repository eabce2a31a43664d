"""Reference structure of the KR C4 controller files, and ``layla krl check``'s structural check.

The structure below is written from the public references' layout (KUKA's RSI 4.1 files in
kuka-external-control-sdk, kroshu/kuka_drivers "tested with RSI 4.1.3", ROS-Industrial
kuka_experimental for RSI 3): which files make up a set per RSI version, which sections a
context has, and for each RSI object type we use its type id, parameter names, parameter ids
(RSI 4 counts from 0, RSI 3 from 1), value kinds and legal ranges, its input count. It is data
we wrote, not copied text; :func:`check_export` compares an exported directory with it element
by element and says what is missing or out of range.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

from .rsi import AXES

__all__ = ["ParamRef", "ObjectRef", "OBJECTS", "FILES", "check_export", "find_set"]


@dataclass(frozen=True)
class ParamRef:
    """One parameter: its id in RSI 4 / RSI 3, kind ('int', 'double', 'string') and range."""

    name: str
    id4: int
    id3: int
    kind: str = "double"
    min: float | None = None
    max: float | None = None
    required: bool = True


@dataclass(frozen=True)
class ObjectRef:
    """One RSI object type: names in RSI 4 / RSI 3, type id, parameters, input ports."""

    name4: str
    name3: str
    type_id: int
    params: tuple[ParamRef, ...]
    inputs: int = 0
    dynamic_inputs: bool = False
    outputs: int = 1
    params_by_name: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        self.params_by_name.update({p.name: p for p in self.params})


def _axes_params(prefix: str, first4: int, first3: int, **kw) -> tuple[ParamRef, ...]:
    return tuple(ParamRef(f"{prefix}{a}", first4 + i, first3 + i, **kw) for i, a in enumerate(AXES))


#: The object types LayLa's context uses (keyed by the RSI 3 upper-case name).
OBJECTS: dict[str, ObjectRef] = {
    o.name3: o
    for o in (
        ObjectRef(
            "Ethernet",
            "ETHERNET",
            64,
            (
                ParamRef("ConfigFile", 0, 1, "string"),
                ParamRef("Timeout", 0, 1, "int", 0, None),
                ParamRef("Flag", 3, 4, "int", -1, 999),
                ParamRef("Precision", 7, 8, "int", 1, 32),
            ),
            inputs=64,
            dynamic_inputs=True,
            outputs=64,
        ),
        ObjectRef(
            "AxisCorr",
            "AXISCORR",
            33,
            _axes_params("LowerLim", 0, 1) + _axes_params("UpperLim", 6, 13),
            inputs=6,
            outputs=7,
        ),
        ObjectRef(
            "AxisCorrMon",
            "AXISCORRMON",
            82,
            _axes_params("Max", 0, 1, min=0.0)
            + tuple(ParamRef(f"MaxE{i + 1}", 6 + i, 7 + i, min=0.0) for i in range(6)),
            outputs=12,
        ),
        ObjectRef(
            "Stop",
            "STOP",
            18,
            (ParamRef("Mode", 0, 1, "int", 0, None), ParamRef("Channel", 1, 2, "int", 0, None)),
            inputs=1,
            outputs=0,
        ),
        ObjectRef("Map2AnOut", "MAP2ANOUT", 15, (ParamRef("Index", 0, 1, "int", 1, 32),), inputs=1, outputs=0),
        ObjectRef(
            "DigIn",
            "DIGIN",
            29,
            (
                ParamRef("Index", 0, 1, "int", 1, 8192),
                ParamRef("DataType", 1, 2, "int", 0, 7, required=False),
                ParamRef("DataSize", 1, 2, "int", 0, 7, required=False),
            ),
            outputs=1,
        ),
    )
}
#: Objects every LayLa context must have (RSI 3 names).
REQUIRED_OBJECTS = ("ETHERNET", "AXISCORR", "AXISCORRMON", "STOP")

#: The files of one set, per RSI version (``{n}`` = the base name).
FILES = {
    4: ("{n}.src", "{n}.rsix", "{n}_ethernet.xml"),
    3: ("{n}.src", "{n}.rsi", "{n}.rsi.diagram", "{n}.rsi.xml", "{n}_ethernet.xml"),
}
#: Sections of an RSI 4 .rsix, in order.
RSIX_SECTIONS = ("RsiObjects", "BlueprintCollections", "Constructs")


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def find_set(directory: Path) -> tuple[str, int]:
    """(base name, RSI version) of the set in ``directory`` (from its .src)."""
    srcs = sorted(directory.glob("*.src"))
    if len(srcs) != 1:
        raise ValueError(
            f"{directory}: expected one KRL program (*.src), found {', '.join(p.name for p in srcs) or 'none'}"
        )
    name = srcs[0].stem
    version = 4 if (directory / f"{name}.rsix").exists() else 3
    return name, version


def _number_problems(where: str, p: ParamRef, value: str | None) -> list[str]:
    if value is None:
        return [f"{where}: parameter {p.name} has no value"]
    if p.kind == "string":
        return [] if value.strip() else [f"{where}: parameter {p.name} is empty"]
    try:
        v = int(value) if p.kind == "int" else float(value)
    except ValueError:
        return [f"{where}: parameter {p.name}={value!r} is not {'an integer' if p.kind == 'int' else 'a number'}"]
    if (p.min is not None and v < p.min) or (p.max is not None and v > p.max):
        lo = "" if p.min is None else f"{p.min:g}"
        hi = "" if p.max is None else f"{p.max:g}"
        return [f"{where}: parameter {p.name}={value} outside {lo}..{hi}"]
    return []


def _check_objects(where: str, objs: list[ET.Element], version: int) -> tuple[list[str], dict[str, str]]:
    """Problems of the runtime object list, and ObjId → RSI 3 type name."""
    problems: list[str] = []
    ids: dict[str, str] = {}
    id_attr, type_id_attr, param_id_attr, out_obj_attr = (
        ("ObjId", "ObjTypeId", "ParamId", "OutObjId") if version == 4 else ("ObjID", "ObjTypeID", "ParamID", "OutObjID")
    )
    base = 0 if version == 4 else 1
    for o in objs:
        typ = o.get("ObjType") or ""
        ref = OBJECTS.get(typ.upper())
        oid = o.get(id_attr)
        w = f"{where}: object {oid or '?'} ({typ})"
        if ref is None:
            problems.append(f"{w}: unknown object type")
            continue
        name = ref.name4 if version == 4 else ref.name3
        if typ != name:
            problems.append(f"{w}: RSI {version} writes the type as {name}")
        if o.get(type_id_attr) != str(ref.type_id):
            problems.append(f"{w}: {type_id_attr}={o.get(type_id_attr)!r}, expected {ref.type_id}")
        if not oid:
            problems.append(f"{w}: no {id_attr}")
            continue
        if oid in ids:
            problems.append(f"{w}: {id_attr} used twice")
        ids[oid] = ref.name3
        params = {}
        for sect in o:
            if _local(sect.tag) == "Parameters":
                for p in sect:
                    params[p.get("Name")] = p
        for pr in ref.params:
            el = params.get(pr.name)
            if el is None:
                if pr.required and not (pr.name == "DataType" or pr.name == "DataSize"):
                    problems.append(f"{w}: parameter {pr.name} missing")
                continue
            want = pr.id4 if version == 4 else pr.id3
            if el.get(param_id_attr) != str(want):
                problems.append(f"{w}: parameter {pr.name} {param_id_attr}={el.get(param_id_attr)!r}, expected {want}")
            problems += _number_problems(w, pr, el.get("ParamValue"))
        for n in params:
            if n not in ref.params_by_name:
                problems.append(f"{w}: unknown parameter {n}")
        if ref.name3 == "DIGIN" and not ({"DataType", "DataSize"} & set(params)):
            problems.append(f"{w}: parameter {'DataType' if version == 4 else 'DataSize'} missing")
    for o in objs:  # wiring, once all ids are known
        ref = OBJECTS.get((o.get("ObjType") or "").upper())
        if ref is None:
            continue
        w = f"{where}: object {o.get(id_attr)}"
        seen = set()
        for sect in o:
            if _local(sect.tag) != "Inputs":
                continue
            for i in sect:
                idx = int(i.get("InIdx", "-1")) - base
                src = i.get(out_obj_attr)
                if not 0 <= idx < ref.inputs:
                    problems.append(f"{w}: input index {i.get('InIdx')} outside the object's {ref.inputs} inputs")
                if idx in seen:
                    problems.append(f"{w}: input {i.get('InIdx')} wired twice")
                seen.add(idx)
                if src not in ids:
                    problems.append(f"{w}: input {i.get('InIdx')} reads {src!r}, which is not an object")
                else:
                    out_ref = next(r for r in OBJECTS.values() if r.name3 == ids[src])
                    oi = int(i.get("OutIdx", "-1")) - base
                    if not 0 <= oi < out_ref.outputs:
                        problems.append(
                            f"{w}: input {i.get('InIdx')} reads output {i.get('OutIdx')} of {src}, "
                            f"which has {out_ref.outputs}"
                        )
    have = set(ids.values())
    for req in REQUIRED_OBJECTS:
        if req not in have:
            problems.append(f"{where}: no {req} object")
    return problems, ids


def _check_rsix(path: Path) -> list[str]:
    root = ET.parse(path).getroot()
    if _local(root.tag) != "RsiContext":
        return [f"{path.name}: root is <{_local(root.tag)}>, expected <RsiContext>"]
    problems = []
    sections = [_local(c.tag) for c in root]
    if sections != list(RSIX_SECTIONS):
        problems.append(f"{path.name}: sections {sections}, expected {list(RSIX_SECTIONS)} in that order")
    if root.get("SchemaVersion") != "2.0.0":
        problems.append(f"{path.name}: SchemaVersion {root.get('SchemaVersion')!r}, expected '2.0.0'")
    objs_el = next((c for c in root if _local(c.tag) == "RsiObjects"), None)
    objs = [o for o in objs_el] if objs_el is not None else []
    p, ids = _check_objects(path.name, objs, 4)
    problems += p
    bp = next((c for c in root if _local(c.tag) == "BlueprintCollections"), None)
    if bp is not None:
        coll = [c for c in bp if _local(c.tag) == "BlueprintCollection" and c.get("Name") == "RSI"]
        if not coll:
            problems.append(f"{path.name}: BlueprintCollections has no BlueprintCollection 'RSI'")
        else:
            names = {e.get("Name") for e in coll[0].iter() if _local(e.tag) == "Element"}
            for t in sorted({ids[i] for i in ids}):
                n4 = OBJECTS[t].name4
                if n4 not in names:
                    problems.append(f"{path.name}: no blueprint for {n4} in BlueprintCollections")
    cons = next((c for c in root if _local(c.tag) == "Constructs"), None)
    if cons is not None:
        names = {c.get("Name") for c in cons}
        for oid in ids:
            if oid not in names:
                problems.append(f"{path.name}: object {oid} has no Construct (WorkVisual's diagram)")
    return problems


def _check_rsi3(d: Path, name: str) -> list[str]:
    problems = []
    ctx = d / f"{name}.rsi.xml"
    root = ET.parse(ctx).getroot()
    if _local(root.tag) != "RSIObjects":
        problems.append(f"{ctx.name}: root is <{_local(root.tag)}>, expected <RSIObjects>")
    p, ids = _check_objects(ctx.name, list(root), 3)
    problems += p
    model = d / f"{name}.rsi"
    mroot = ET.parse(model).getroot()
    if _local(mroot.tag) != "rSIModel":
        problems.append(f"{model.name}: root is <{_local(mroot.tag)}>, expected <rSIModel>")
    elements = {e.get("name"): e for e in mroot.iter() if _local(e.tag) == "rSIElement"}
    for oid, typ in ids.items():
        e = elements.get(oid)
        if e is None:
            problems.append(f"{model.name}: no rSIElement for {oid}")
            continue
        if e.get("objType") != typ or e.get("objTypeID") != str(OBJECTS[typ].type_id):
            problems.append(f"{model.name}: {oid} is {e.get('objType')}/{e.get('objTypeID')}, the .rsi.xml says {typ}")
    for oid in elements:
        if oid not in ids:
            problems.append(f"{model.name}: rSIElement {oid} is not in {ctx.name}")
    diag = d / f"{name}.rsi.diagram"
    droot = ET.parse(diag).getroot()
    if _local(droot.tag) != "rSIObjectDiagram":
        problems.append(f"{diag.name}: root is <{_local(droot.tag)}>, expected <rSIObjectDiagram>")
    shapes = {m.get("name", "").lstrip("/") for m in droot.iter() if _local(m.tag) == "rSIElementMoniker"}
    for oid in ids:
        if oid not in shapes:
            problems.append(f"{diag.name}: no shape for {oid}")
    return problems


_KRL_REQUIRED = {
    "RSI_CREATE": re.compile(r"RSI_CREATE\(\"([^\"]+)\",\s*CONTID,\s*TRUE\)", re.I),
    "RSI_ON": re.compile(r"^\s*ret\s*=\s*RSI_ON\((#ABSOLUTE[^)]*)\)", re.I | re.M),
    "RSI_MOVECORR": re.compile(r"^\s*RSI_MOVECORR\(\)", re.I | re.M),
    "RSI_OFF": re.compile(r"^\s*ret\s*=\s*RSI_OFF\(\)", re.I | re.M),
    "RSI_DELETE": re.compile(r"RSI_DELETE\(CONTID\)", re.I),
}


def _check_krl(path: Path, version: int, name: str) -> list[str]:
    text = path.read_text(encoding="cp1252")
    code = "\n".join(l.split(";", 1)[0] for l in text.splitlines())  # comments off
    w = path.name
    problems = []
    found = {k: rx.search(code) for k, rx in _KRL_REQUIRED.items()}
    for k, m in found.items():
        if m is None:
            problems.append(f"{w}: no {k} call")
    m = found["RSI_CREATE"]
    if m and m.group(1) != (name if version == 4 else f"{name}.rsi"):
        problems.append(
            f'{w}: RSI_CREATE("{m.group(1)}"), RSI {version} expects "{name if version == 4 else name + ".rsi"}"'
        )
    m = found["RSI_ON"]
    if m and version == 3 and m.group(1).replace(" ", "").upper() != "#ABSOLUTE":
        problems.append(f"{w}: RSI 3 references call RSI_ON(#ABSOLUTE), found RSI_ON({m.group(1)})")
    if m and version == 4 and not re.fullmatch(r"#ABSOLUTE(,\s*#IPO(_FAST)?)?", m.group(1).strip(), re.I):
        problems.append(f"{w}: RSI_ON({m.group(1)}) is not absolute axis correction")
    # the analog output MAP2ANOUT drives is written only with RSI off
    off_at = found["RSI_OFF"].start() if found["RSI_OFF"] else None
    on_at = found["RSI_ON"].start() if found["RSI_ON"] else None
    for am in re.finditer(r"^\s*\$ANOUT\[\d+\]\s*=", code, re.M):
        routine = code.rfind("\nDEF ", 0, am.start())
        in_main = routine == code.find("\nDEF ")  # the first DEF is the program, later ones its routines
        if in_main and on_at is not None and off_at is not None and on_at < am.start() < off_at:
            problems.append(f"{w}: $ANOUT written while RSI runs (MAP2ANOUT drives it): write it after RSI_OFF")
        if not in_main:
            body = code[routine : am.start()]
            if not re.search(r"RSI_OFF\(\)", body, re.I):
                problems.append(
                    f"{w}: $ANOUT written in {code[routine + 5 : code.find('(', routine)].strip()} before RSI_OFF"
                )
    for fm in re.finditer(r"\$FLAG\[(\d+)\]", code):
        if not 1 <= int(fm.group(1)) <= 999:
            problems.append(f"{w}: $FLAG[{fm.group(1)}] outside 1..999")
    if re.search(r"\$FLAG\[\d+\]", code) and not re.search(r"\$FLAG\[\d+\]\s*=\s*FALSE", code):
        problems.append(f"{w}: the Ethernet flag is never reset ($FLAG[..] = FALSE)")
    for a in AXES:
        for par in (f"LowerLim{a}", f"UpperLim{a}", f"Max{a}"):
            if not re.search(rf"RSI_SETPUBLICPAR\(CONTID,\s*\"[^\"]+\",\s*\"{par}\"", code, re.I):
                problems.append(f"{w}: the run-time correction window does not set {par} (RSI_SETPUBLICPAR)")
    for k in ("$SOFTN_END", "$SOFTP_END"):
        if k not in code.upper():
            problems.append(f"{w}: the correction window is not computed from {k}")
    return problems


def _check_ethernet(path: Path, emulator_ok: bool) -> list[str]:
    from .rsi_config import RsiConfigError, parse_ethernet_config

    try:
        eth = parse_ethernet_config(path)
    except RsiConfigError as e:
        return [str(e)]
    problems = [f"{path.name}: {p}" for p in eth.problems()] if hasattr(eth, "problems") else []
    import ipaddress

    try:
        addr = ipaddress.IPv4Address(eth.ip_number)
        if addr.is_loopback and not emulator_ok:
            problems.append(
                f"{path.name}: IP_NUMBER {eth.ip_number} is loopback: a robot cannot reach it "
                f"(export with --sensor-ip, or --emulator for the emulator)"
            )
        if addr.is_unspecified:
            problems.append(f"{path.name}: IP_NUMBER {eth.ip_number} is no address")
    except ValueError:
        problems.append(f"{path.name}: IP_NUMBER {eth.ip_number!r} is not an IPv4 address")
    if eth.onlysend:
        problems.append(f"{path.name}: ONLYSEND TRUE: the robot would expect no replies")
    return problems


def check_export(directory: str | Path, *, emulator_ok: bool = False) -> list[str]:
    """Compare an exported directory with the reference structure; the problems (empty: ok).

    Checks that every file of the set is there (RSI 4: .src, .rsix, _ethernet.xml; RSI 3:
    .src, .rsi, .rsi.diagram, .rsi.xml, _ethernet.xml), the context's sections (RSI 4:
    RsiObjects, BlueprintCollections, Constructs), every object's type id, parameter names, ids
    and ranges and its wiring, the RSI 3 model and diagram against the runtime list, the KRL
    program's calls (RSI_CREATE argument, RSI_ON mode, $ANOUT only with RSI off, flags 1..999
    and reset, the run-time window from $SOFTN_END/$SOFTP_END), and the Ethernet configuration
    (a robot-reachable IP_NUMBER unless ``emulator_ok``).
    """
    d = Path(directory)
    try:
        name, version = find_set(d)
    except ValueError as e:
        return [str(e)]
    problems = []
    for pattern in FILES[version]:
        f = d / pattern.format(n=name)
        if not f.exists():
            problems.append(
                f"{d}: {f.name} missing (an RSI {version} set has "
                f"{', '.join(p.format(n=name) for p in FILES[version])})"
            )
    if problems:
        return problems
    try:
        problems += _check_rsix(d / f"{name}.rsix") if version == 4 else _check_rsi3(d, name)
    except ET.ParseError as e:
        problems.append(f"{d}: a context file is not well-formed XML ({e})")
    problems += _check_krl(d / f"{name}.src", version, name)
    problems += _check_ethernet(d / f"{name}_ethernet.xml", emulator_ok)
    return problems
