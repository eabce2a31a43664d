"""The KUKA RSI configuration files as data: the Ethernet configuration and the RSI context.

Two files on the controller describe the RSI link, and both sides of LayLa read them:

* the **Ethernet configuration** (``C:\\KRC\\ROBOTER\\Config\\User\\Common\\SensorInterface\\
  <name>_ethernet.xml``), read by the ETHERNET object: the external system's IP and port, the
  sensor type the replies must carry (``<Sen Type="…">``), and the exchanged elements::

      <ROOT>
        <CONFIG><IP_NUMBER>192.168.10.1</IP_NUMBER><PORT>49152</PORT>
                <SENTYPE>ImFree</SENTYPE><ONLYSEND>FALSE</ONLYSEND></CONFIG>
        <SEND><ELEMENTS>                                   robot → us
          <ELEMENT TAG="DEF_AIPos" TYPE="DOUBLE" INDX="INTERNAL"/> …   system values, no channel
          <ELEMENT TAG="Di.ToolReady" TYPE="LONG" INDX="1"/>            ETHERNET input 1
        </ELEMENTS></SEND>
        <RECEIVE><ELEMENTS>                                us → robot
          <ELEMENT TAG="AK.A1" TYPE="DOUBLE" INDX="1" HOLDON="1"/> …    ETHERNET output 1
          <ELEMENT TAG="Stop" TYPE="BOOL" INDX="7" HOLDON="0"/>
        </ELEMENTS></RECEIVE>
      </ROOT>

  A dotted ``TAG`` is an attribute of a shared element (``AK.A1`` → ``<AK A1="…"/>``), a plain
  one an element with text (``Stop`` → ``<Stop>1</Stop>``). ``INDX`` is the ETHERNET object's
  channel (1..64), ``INTERNAL`` for the ``DEF_…`` system values; ``HOLDON="1"`` keeps a
  received value on a late cycle (``0``: it falls back to zero). → :class:`EthernetConfig`,
  :func:`parse_ethernet_config`, :func:`write_ethernet_config`.

* the **RSI context** (the object diagram, RSI 4.x ``<name>.rsix`` / RSI 3.x ``<name>.rsi.xml``):
  which objects exist and how they are wired — ETHERNET (``ConfigFile``, ``Timeout`` = late
  cycles tolerated, ``Flag``, ``Precision`` = decimals the robot sends), AXISCORR (correction
  window), AXISCORRMON (overall limit), STOP, MAP2ANOUT, DIGIN. → :class:`RsiContext`,
  :func:`parse_context`, :func:`find_context`, :func:`check_consistency`.

For the daemon, :class:`ReplyFormat` builds ``<Sen>`` replies carrying exactly the configured
receive elements (with :func:`layla_kuka.rsi.format_sen`) and :func:`check_reply` says what
is wrong with a reply against a configuration (the wrong Type, a missing or unconfigured
element). :func:`ethernet_config_for_cell` is the configuration ``layla krl export`` writes for
a cell, so the daemon can build its replies from the very same description.
"""

from __future__ import annotations

import ipaddress
import math
import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import msgspec

from .rsi import AXES, RsiFormatError, format_sen

__all__ = [
    "Element",
    "EthernetConfig",
    "RsiContext",
    "RsiConfigError",
    "ReplyFormat",
    "parse_ethernet_config",
    "write_ethernet_config",
    "parse_context",
    "find_context",
    "check_consistency",
    "check_reply",
    "ethernet_config_for_cell",
    "DEFAULT_DIGITAL_INPUTS",
    "LASER_TAG",
    "STOP_TAG",
    "MAX_CHANNELS",
]

TYPES = ("BOOL", "LONG", "DOUBLE", "STRING")
#: Channels of the ETHERNET object (inputs and outputs each).
MAX_CHANNELS = 64
#: System values the robot can send without a channel (``INDX="INTERNAL"``), tag → meaning.
INTERNAL_TAGS = {
    "DEF_RIst": "actual Cartesian flange pose (X Y Z mm, A B C deg)",
    "DEF_RSol": "setpoint Cartesian pose",
    "DEF_AIPos": "actual axis positions A1..A6 (deg)",
    "DEF_ASPos": "setpoint axis positions A1..A6 (deg)",
    "DEF_EIPos": "actual external axis positions E1..E6",
    "DEF_ESPos": "setpoint external axis positions E1..E6",
    "DEF_MACur": "motor currents A1..A6",
    "DEF_MECur": "motor currents E1..E6",
    "DEF_Delay": "late/missing replies counted by the robot",
    "DEF_EStr": "message text to the controller",
}
_TECH = re.compile(r"DEF_Tech\.[CT][1-6]\Z")
#: Receive tags with a fixed meaning for LayLa.
STOP_TAG = "Stop"
LASER_TAG = "Laser"
#: Digital inputs the exported configuration sends by default (name → ``$IN`` index). They are
#: examples of what an AFP head reports; map them to your cell's I/O (``layla krl export
#: --digital-input NAME=INDEX``).
DEFAULT_DIGITAL_INPUTS: dict[str, int] = {"ToolReady": 1, "LaserReady": 2}
DIGITAL_INPUT_GROUP = "Di"
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


class RsiConfigError(ValueError):
    """An RSI configuration that cannot be used; the message names the file and the element."""


# ================================================================================ Ethernet XML
class Element(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """One ``<ELEMENT TAG=.. TYPE=.. INDX=.. [HOLDON=..]/>``.

    Attributes:
        tag: ``DEF_AIPos`` (internal), ``AK.A1`` (attribute A1 of ``<AK>``) or ``Stop``.
        type: BOOL, LONG, DOUBLE or STRING.
        indx: ETHERNET channel 1..64; None for ``INTERNAL``.
        holdon: receive elements: keep the last value on a late cycle (False: fall back to 0).
    """

    tag: str
    type: str = "DOUBLE"
    indx: int | None = None
    holdon: bool | None = None

    @property
    def internal(self) -> bool:
        return self.indx is None

    @property
    def element(self) -> str:
        """The element name on the wire (``AK`` for ``AK.A1``, ``AIPos`` for ``DEF_AIPos``)."""
        tag = self.tag[4:] if self.internal and self.tag.startswith("DEF_") else self.tag
        return tag.split(".", 1)[0]

    @property
    def attribute(self) -> str | None:
        """The attribute name on the wire (``A1`` for ``AK.A1``), None for a text element."""
        if self.internal:
            return None
        return self.tag.split(".", 1)[1] if "." in self.tag else None


def _bool(text: str) -> bool:
    return text.strip().upper() in ("1", "TRUE")


class EthernetConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The RSI Ethernet configuration file (the ETHERNET object's ``ConfigFile``).

    Attributes:
        ip_number: the external system's (our) IP address, which the robot sends to.
        port: our UDP port.
        sentype: the sensor type: replies are ``<Sen Type="…">``.
        onlysend: TRUE: the robot does not expect replies (LayLa always replies).
        send: elements the robot sends, in order.
        receive: elements the robot reads from our replies.
    """

    ip_number: str
    port: int
    sentype: str = "ImFree"
    onlysend: bool = False
    send: tuple[Element, ...] = ()
    receive: tuple[Element, ...] = ()

    def __post_init__(self) -> None:
        problems = self.problems()
        if problems:
            raise RsiConfigError("; ".join(problems))

    def problems(self) -> list[str]:
        """What makes this configuration unusable (empty: fine)."""
        out = []
        try:
            ipaddress.IPv4Address(self.ip_number)
        except ValueError:
            out.append(f"IP_NUMBER {self.ip_number!r} is not an IPv4 address")
        if not 1 <= self.port <= 65535:
            out.append(f"PORT {self.port} is not in 1..65535")
        if not _NAME.match(self.sentype):
            out.append(f"SENTYPE {self.sentype!r} is not a valid XML name")
        for section, elements in (("SEND", self.send), ("RECEIVE", self.receive)):
            tags: set[str] = set()
            channels: dict[int, str] = {}
            for e in elements:
                where = f"{section} element {e.tag!r}"
                if e.type not in TYPES:
                    out.append(f"{where}: TYPE {e.type!r} is not one of {', '.join(TYPES)}")
                if e.tag in tags:
                    out.append(f"{where} appears twice")
                tags.add(e.tag)
                if e.internal:
                    if section == "RECEIVE" and not e.tag == "DEF_EStr":
                        out.append(f"{where}: INDX INTERNAL is for values the robot sends")
                    elif section == "SEND" and e.tag not in INTERNAL_TAGS and not _TECH.match(e.tag):
                        out.append(
                            f"{where}: unknown INTERNAL value (known: {', '.join(INTERNAL_TAGS)}, DEF_Tech.C1..T6)"
                        )
                else:
                    if not 1 <= e.indx <= MAX_CHANNELS:
                        out.append(f"{where}: INDX {e.indx} is not in 1..{MAX_CHANNELS}")
                    elif e.indx in channels:
                        out.append(f"{where}: INDX {e.indx} is already used by {channels[e.indx]!r}")
                    channels[e.indx] = e.tag
                    parts = e.tag.split(".")
                    # (KUKA's own examples use attribute names such as Out.01)
                    if (
                        len(parts) > 2
                        or not _NAME.match(parts[0])
                        or e.tag.startswith("DEF_")
                        or (len(parts) == 2 and not re.fullmatch(r"\w+", parts[1]))
                    ):
                        out.append(f"{where}: TAG must be NAME or NAME.ATTRIBUTE")
                if section == "SEND" and e.holdon is not None:
                    out.append(f"{where}: HOLDON only applies to RECEIVE elements")
        return out

    # --- lookups ------------------------------------------------------------------------------
    def receive_element(self, tag: str) -> Element | None:
        return next((e for e in self.receive if e.tag == tag), None)

    def send_element(self, tag: str) -> Element | None:
        return next((e for e in self.send if e.tag == tag), None)

    def ak(self) -> tuple[Element, ...]:
        """The six AK.A1..AK.A6 receive elements (absolute joint corrections)."""
        missing = [a for a in AXES if self.receive_element(f"AK.{a}") is None]
        if missing:
            raise RsiConfigError(
                f"the RECEIVE section lacks {', '.join('AK.' + a for a in missing)}: absolute "
                f"joint correction (AXISCORR) needs all six axes"
            )
        return tuple(self.receive_element(f"AK.{a}") for a in AXES)

    def replace(self, **changes) -> "EthernetConfig":
        return msgspec.structs.replace(self, **changes)


def _read_xml(source: str | Path | bytes, what: str) -> tuple[ET.Element, str]:
    name = "<string>"
    if isinstance(source, Path) or (isinstance(source, str) and not source.lstrip().startswith("<")):
        path = Path(source)
        name = str(path)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise RsiConfigError(f"{path}: {what} not found") from None
    else:
        data = source.encode() if isinstance(source, str) else source
    try:
        return ET.fromstring(data), name
    except ET.ParseError as e:
        raise RsiConfigError(f"{name}: not well-formed XML ({e})") from None


def parse_ethernet_config(source: str | Path | bytes) -> EthernetConfig:
    """Read an RSI Ethernet configuration (a path, or the XML text).

    Raises:
        RsiConfigError: the file is missing, not XML, or not a usable configuration (the
            message names the file and the element).
    """
    root, name = _read_xml(source, "RSI Ethernet configuration")
    if root.tag != "ROOT":
        raise RsiConfigError(f"{name}: root element is <{root.tag}>, expected <ROOT> (an RSI Ethernet configuration)")
    cfg = root.find("CONFIG")
    if cfg is None:
        raise RsiConfigError(f"{name}: no <CONFIG> section")

    def text(tag: str, default: str | None = None) -> str:
        el = cfg.find(tag)
        if el is None or not (el.text or "").strip():
            if default is not None:
                return default
            raise RsiConfigError(f"{name}: <CONFIG> has no <{tag}>")
        return el.text.strip()

    try:
        port = int(text("PORT"))
    except ValueError:
        raise RsiConfigError(f"{name}: <PORT> {text('PORT')!r} is not a number") from None

    def elements(section: str) -> tuple[Element, ...]:
        out = []
        for el in root.findall(f"{section}/ELEMENTS/ELEMENT"):
            tag = el.get("TAG")
            if not tag:
                raise RsiConfigError(f"{name}: a {section} <ELEMENT> has no TAG")
            indx_s = (el.get("INDX") or "").strip()
            if indx_s.upper() == "INTERNAL":
                indx = None
            else:
                try:
                    indx = int(indx_s)
                except ValueError:
                    raise RsiConfigError(
                        f"{name}: {section} element {tag!r}: INDX {indx_s!r} is neither a channel number nor INTERNAL"
                    ) from None
            h = el.get("HOLDON")
            holdon = None if h is None else _bool(h)
            if section == "RECEIVE" and holdon is None:
                holdon = False
            out.append(Element(tag=tag, type=(el.get("TYPE") or "").strip().upper(), indx=indx, holdon=holdon))
        return tuple(out)

    try:
        return EthernetConfig(
            ip_number=text("IP_NUMBER"),
            port=port,
            sentype=text("SENTYPE"),
            onlysend=_bool(text("ONLYSEND", "FALSE")),
            send=elements("SEND"),
            receive=elements("RECEIVE"),
        )
    except RsiConfigError as e:
        if str(e).startswith(name):
            raise
        raise RsiConfigError(f"{name}: {e}") from None


def _attr(v: str) -> str:
    return v.replace("&", "&amp;").replace('"', "&quot;").replace("<", "&lt;")


def write_ethernet_config(
    cfg: EthernetConfig, header: Sequence[str] = (), comments: Mapping[str, str] | None = None
) -> str:
    """The Ethernet configuration file text (``header``: comment lines at the top;
    ``comments``: a comment per TAG written after its element)."""
    comments = comments or {}
    lines = ["<ROOT>"]
    lines += [f"   <!-- {h} -->" for h in header]
    lines += [
        "   <CONFIG>",
        f"      <IP_NUMBER>{cfg.ip_number}</IP_NUMBER>  <!-- the external system (LayLa daemon) -->",
        f"      <PORT>{cfg.port}</PORT>  <!-- its UDP port -->",
        f'      <SENTYPE>{cfg.sentype}</SENTYPE>  <!-- replies must be <Sen Type="{cfg.sentype}"> -->',
        f"      <ONLYSEND>{'TRUE' if cfg.onlysend else 'FALSE'}</ONLYSEND>  <!-- FALSE: a reply is expected "
        f"every cycle -->",
        "   </CONFIG>",
        "   <!-- TYPE: BOOL, LONG, DOUBLE, STRING. INDX: channel of the ETHERNET object (1..64), INTERNAL for",
        '        the DEF_ system values. HOLDON="1": keep the last received value on a late cycle,',
        '        "0": fall back to 0. A dotted TAG is an attribute: AK.A1 is <AK A1=".."/>. -->',
    ]
    for section, elements in (("SEND", cfg.send), ("RECEIVE", cfg.receive)):
        lines += [f"   <{section}>", "      <ELEMENTS>"]
        for e in elements:
            s = f'         <ELEMENT TAG="{_attr(e.tag)}" TYPE="{e.type}" INDX="{"INTERNAL" if e.internal else e.indx}"'
            if e.holdon is not None:
                s += f' HOLDON="{int(e.holdon)}"'
            s += " />"
            if e.tag in comments:
                s += f"  <!-- {comments[e.tag]} -->"
            lines.append(s)
        lines += ["      </ELEMENTS>", f"   </{section}>"]
    lines.append("</ROOT>")
    return "\n".join(lines) + "\n"


# ================================================================================ RSI context
class RsiContext(msgspec.Struct, frozen=True, kw_only=True):
    """What LayLa needs to know of an RSI context (object diagram), RSI 3.x or 4.x.

    Channels are 1-based as in the Ethernet configuration's ``INDX`` (RSI 4.x files count from 0;
    they are converted). Limits in degrees, relative to the position at ``RSI_ON``.

    Attributes:
        version: 4 (``.rsix``) or 3 (``.rsi.xml``).
        config_file: the ETHERNET object's Ethernet configuration file name.
        timeout: late cycles tolerated before RSI stops with an error.
        flag: index of the ``$FLAG`` set when the connection is interrupted (-1: none).
        precision: decimals of the values the robot sends.
        axiscorr_lower, axiscorr_upper: AXISCORR window per axis (None: no AXISCORR object).
        axiscorr_inputs: ETHERNET output channel wired to CorrA1..CorrA6 (None where unwired).
        axiscorrmon_max: AXISCORRMON overall correction limit per axis (None: no monitor, the
            controller's default of 6° applies).
        stop_channels: ETHERNET output channels wired to STOP objects, with the STOP mode.
        anout: ETHERNET output channel → ``$ANOUT`` index (MAP2ANOUT objects).
        digin: ETHERNET input channel → ``$IN`` index (DIGIN objects).
    """

    version: int
    config_file: str
    timeout: int = 10
    flag: int = -1
    precision: int = 1
    axiscorr_lower: tuple[float, ...] | None = None
    axiscorr_upper: tuple[float, ...] | None = None
    axiscorr_inputs: tuple[int | None, ...] = (None,) * 6
    axiscorrmon_max: tuple[float, ...] | None = None
    stop_channels: dict[int, int] = msgspec.field(default_factory=dict)
    anout: dict[int, int] = msgspec.field(default_factory=dict)
    digin: dict[int, int] = msgspec.field(default_factory=dict)


#: STOP object mode that ends RSI_MOVECORR() (the default of the STOP object).
STOP_EXIT_MOVECORR = 4
#: ETHERNET object defaults (when a parameter is absent from the file).
_ETH_DEFAULTS = {"Timeout": 10, "Flag": -1, "Precision": 1}


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def parse_context(source: str | Path | bytes) -> RsiContext:
    """Read an RSI context: RSI 4.x ``.rsix`` (``<RsiContext><RsiObjects>``) or RSI 3.x
    ``.rsi.xml`` (``<RSIObjects>``).

    Raises:
        RsiConfigError: missing file, not XML, no ETHERNET object, or unusable values.
    """
    root, name = _read_xml(source, "RSI context")
    top = _local(root.tag)
    if top == "RsiContext":
        version, base = 4, 0
        objs = next((c for c in root if _local(c.tag) == "RsiObjects"), None)
        if objs is None:
            raise RsiConfigError(f"{name}: <RsiContext> has no <RsiObjects>")
    elif top == "RSIObjects":
        version, base, objs = 3, 1, root
    else:
        raise RsiConfigError(
            f"{name}: root element is <{top}>, expected <RsiContext> (RSI 4.x .rsix) or <RSIObjects> (RSI 3.x .rsi.xml)"
        )

    def attr(el, *names):
        for n in names:
            if el.get(n) is not None:
                return el.get(n)
        return None

    objects = []
    for o in objs:
        if _local(o.tag) not in ("RsiObject", "RSIObject"):
            continue
        typ = (attr(o, "ObjType") or "").upper()
        oid = attr(o, "ObjId", "ObjID") or ""
        params = {}
        inputs = []
        for sub in o:
            kind = _local(sub.tag)
            if kind == "Parameters":
                for p in sub:
                    params[p.get("Name")] = p.get("ParamValue")
            elif kind == "Inputs":
                for i in sub:
                    inputs.append(
                        (
                            int(i.get("InIdx")) - base + 1,
                            attr(i, "OutObjId", "OutObjID"),
                            int(i.get("OutIdx")) - base + 1,
                        )
                    )
        objects.append((typ, oid, params, inputs))

    eth = [o for o in objects if o[0] == "ETHERNET"]
    if len(eth) != 1:
        raise RsiConfigError(f"{name}: expected one ETHERNET object, found {len(eth)}")
    _, eth_id, eth_params, eth_inputs = eth[0]

    def num(params, key, conv, default=None):
        v = params.get(key)
        if v is None:
            return default
        try:
            return conv(v)
        except ValueError:
            raise RsiConfigError(f"{name}: parameter {key}={v!r} is not a number") from None

    kw: dict = dict(
        version=version,
        config_file=eth_params.get("ConfigFile") or "",
        timeout=num(eth_params, "Timeout", int, _ETH_DEFAULTS["Timeout"]),
        flag=num(eth_params, "Flag", int, _ETH_DEFAULTS["Flag"]),
        precision=num(eth_params, "Precision", int, _ETH_DEFAULTS["Precision"]),
    )
    by_id = {o[1]: o for o in objects}
    for typ, oid, params, inputs in objects:
        if typ == "AXISCORR":
            kw["axiscorr_lower"] = tuple(num(params, f"LowerLim{a}", float, -5.0) for a in AXES)
            kw["axiscorr_upper"] = tuple(num(params, f"UpperLim{a}", float, 5.0) for a in AXES)
            ins: list[int | None] = [None] * 6
            for in_idx, src, out_idx in inputs:
                if 1 <= in_idx <= 6 and src == eth_id:
                    ins[in_idx - 1] = out_idx
            kw["axiscorr_inputs"] = tuple(ins)
        elif typ == "AXISCORRMON":
            kw["axiscorrmon_max"] = tuple(num(params, f"Max{a}", float, 6.0) for a in AXES)
        elif typ == "STOP":
            for in_idx, src, out_idx in inputs:
                if src == eth_id:
                    kw.setdefault("stop_channels", {})[out_idx] = num(params, "Mode", int, STOP_EXIT_MOVECORR)
        elif typ == "MAP2ANOUT":
            for in_idx, src, out_idx in inputs:
                if src == eth_id:
                    kw.setdefault("anout", {})[out_idx] = num(params, "Index", int, 1)
    for in_idx, src, out_idx in eth_inputs:
        obj = by_id.get(src)
        if obj is not None and obj[0] == "DIGIN":
            kw.setdefault("digin", {})[in_idx] = num(obj[2], "Index", int, 1)
    try:
        return RsiContext(**kw)
    except (TypeError, ValueError) as e:  # pragma: no cover - defensive
        raise RsiConfigError(f"{name}: {e}") from None


def find_context(ethernet_xml: str | Path) -> Path | None:
    """The RSI context next to an Ethernet configuration whose ETHERNET object names it
    (``ConfigFile``, compared case-insensitively as on the controller's file system); RSI 4.x
    ``.rsix`` preferred over RSI 3.x ``.rsi.xml``. None if there is none."""
    p = Path(ethernet_xml)
    want = p.name.lower()
    candidates = sorted(p.parent.glob("*.rsix")) + sorted(p.parent.glob("*.rsi.xml"))
    for c in candidates:
        try:
            ctx = parse_context(c)
        except RsiConfigError:
            continue
        if ctx.config_file.lower() == want:
            return c
    return None


def check_consistency(eth: EthernetConfig, ctx: RsiContext, ethernet_file: str | None = None) -> list[str]:
    """Where the Ethernet configuration and the context disagree (empty: they fit together)."""
    out = []
    if ethernet_file is not None and ctx.config_file.lower() != Path(ethernet_file).name.lower():
        out.append(f"the ETHERNET object reads {ctx.config_file!r}, not {Path(ethernet_file).name!r}")
    try:
        ak = eth.ak()
    except RsiConfigError as e:
        out.append(str(e))
    else:
        if ctx.axiscorr_lower is None:
            out.append("the context has no AXISCORR object: the AK corrections move nothing")
        for a, el, wired in zip(AXES, ak, ctx.axiscorr_inputs):
            if wired != el.indx:
                out.append(
                    f"AK.{a} arrives on ETHERNET output {el.indx} but AXISCORR Corr{a} is wired to "
                    f"{'nothing' if wired is None else f'output {wired}'}"
                )
    stop = eth.receive_element(STOP_TAG)
    if stop is not None and stop.indx not in ctx.stop_channels:
        out.append(
            f"'{STOP_TAG}' arrives on ETHERNET output {stop.indx}, which no STOP object reads: "
            f"<Stop>1</Stop> would not end RSI_MOVECORR()"
        )
    elif stop is not None and ctx.stop_channels[stop.indx] != STOP_EXIT_MOVECORR:
        out.append(
            f"the STOP object on output {stop.indx} has Mode {ctx.stop_channels[stop.indx]}, "
            f"expected {STOP_EXIT_MOVECORR} (ExitMoveCorr)"
        )
    laser = eth.receive_element(LASER_TAG)
    if laser is not None and laser.indx not in ctx.anout:
        out.append(f"'{LASER_TAG}' arrives on ETHERNET output {laser.indx}, which no MAP2ANOUT object reads")
    used = {e.indx for e in eth.receive if not e.internal}
    for ch in sorted(set(ctx.stop_channels) | set(ctx.anout) | {c for c in ctx.axiscorr_inputs if c}):
        if ch not in used:
            out.append(f"the context reads ETHERNET output {ch}, which the RECEIVE section does not declare")
    declared_in = {e.indx: e.tag for e in eth.send if not e.internal}
    for ch, tag in declared_in.items():
        if ch not in ctx.digin:
            out.append(f"SEND element {tag!r} (ETHERNET input {ch}) has no object wired to it")
    for ch in ctx.digin:
        if ch not in declared_in:
            out.append(f"a DIGIN object feeds ETHERNET input {ch}, which the SEND section does not declare")
    return out


# ================================================================================ replies
def _number_ok(type_: str, text: str) -> bool:
    t = text.strip()
    if type_ == "BOOL":
        return t in ("0", "1") or t.upper() in ("TRUE", "FALSE")
    if type_ == "LONG":
        return re.fullmatch(r"[-+]?\d+", t) is not None
    if type_ == "DOUBLE":
        try:
            return math.isfinite(float(t)) and re.fullmatch(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?", t) is not None
        except ValueError:
            return False
    return True


def check_reply(datagram: bytes | str, cfg: EthernetConfig) -> list[str]:
    """Why the controller would not use ``datagram`` as configured by ``cfg`` (empty: fine).

    Checks the root, the ``Type`` against ``SENTYPE``, every RECEIVE element (present, value of
    its TYPE) and that the reply carries no element the configuration does not declare (the
    controller would ignore it: e.g. a laser set-point that never reaches the output).
    """
    try:
        root = ET.fromstring(datagram.rstrip(b"\x00 \r\n") if isinstance(datagram, bytes) else datagram)
    except ET.ParseError as e:
        return [f"not well-formed XML ({e})"]
    if root.tag != "Sen":
        return [f"root element is <{root.tag}>, expected <Sen>"]
    out = []
    typ = root.get("Type")
    if typ != cfg.sentype:
        out.append(f'Type="{typ}", but the configuration expects SENTYPE "{cfg.sentype}"')
    declared: dict[str, set[str]] = {}
    for r in cfg.receive:
        declared.setdefault(r.element, set())
        if r.attribute:
            declared[r.element].add(r.attribute)
        el = root.find(r.element)
        if el is None:
            out.append(f"<{r.element}> is missing (RECEIVE element {r.tag})")
            continue
        raw = el.get(r.attribute) if r.attribute else (el.text or "")
        if raw is None:
            out.append(f"<{r.element}> lacks attribute {r.attribute} (RECEIVE element {r.tag})")
        elif not _number_ok(r.type, raw):
            out.append(f"{r.tag}={raw!r} is not a {r.type}")
    for el in root:
        if el.tag == "IPOC":
            continue
        if el.tag not in declared:
            out.append(f"<{el.tag}> is not in the RECEIVE section: the controller ignores it")
        else:
            extra = sorted(set(el.attrib) - declared[el.tag])
            if extra:
                out.append(f"<{el.tag}> attribute(s) {', '.join(extra)} are not in the RECEIVE section")
    ipoc = root.find("IPOC")
    if ipoc is None or not (ipoc.text or "").strip().isdigit():
        out.append("no valid <IPOC>")
    return out


class ReplyFormat:
    """Builds ``<Sen>`` replies with exactly the receive elements of an Ethernet configuration.

    ``AK.A1..A6`` carry the corrections; ``Stop`` (if configured) is always sent, 0 or 1 (so a
    reply never lacks a configured element); ``Laser`` (if configured) the laser power
    fraction; any other plain element a constant (default 0). Built with
    :func:`layla_kuka.rsi.format_sen`; the constructor formats one reply and checks it with
    :func:`check_reply`, so a configuration the daemon cannot answer fails at start-up, not on
    the robot.

    Raises:
        RsiConfigError: AK incomplete, ONLYSEND, or a receive element the daemon cannot fill
            (an attribute group other than AK).
    """

    def __init__(self, cfg: EthernetConfig, constants: Mapping[str, str] | None = None):
        if cfg.onlysend:
            raise RsiConfigError("ONLYSEND is TRUE: the robot would ignore every reply (LayLa needs FALSE)")
        cfg.ak()
        self.config = cfg
        self.sensor_type = cfg.sentype
        self.has_stop = cfg.receive_element(STOP_TAG) is not None
        self.has_laser = cfg.receive_element(LASER_TAG) is not None
        consts = dict(constants or {})
        self._constants: dict[str, str] = {}
        for e in cfg.receive:
            if e.element in ("AK", STOP_TAG, LASER_TAG):
                if e.element in (STOP_TAG, LASER_TAG) and e.attribute is not None:
                    raise RsiConfigError(f"RECEIVE element {e.tag!r}: '{e.element}' must be a plain element")
                continue
            if e.attribute is not None:
                raise RsiConfigError(f"RECEIVE element {e.tag!r}: the daemon can only fill plain elements besides AK")
            self._constants[e.tag] = consts.pop(e.tag, "" if e.type == "STRING" else "0")
        if consts:
            raise RsiConfigError(f"constants for element(s) not in the RECEIVE section: {', '.join(consts)}")
        self._compile()
        problems = check_reply(self.format(1, (0.0,) * 6, stop=False, laser=0.0), cfg)
        if problems:
            raise RsiConfigError("the daemon's reply would not fit the configuration: " + "; ".join(problems))
        probe = (0.123456789, -1.5, 2.25, -3.0, 4.0000005, 350.0)
        for stop in (False, True):  # the fast template is format_sen's text, exactly
            want = format_sen(
                7, probe, self.sensor_type, stop=stop, extra=self.extra(0.5) or None, explicit_stop=self.has_stop
            )
            if self.format(7, probe, stop=stop, laser=0.5) != want:  # pragma: no cover - defensive
                raise RsiConfigError("internal: the compiled reply differs from format_sen")

    def _compile(self) -> None:
        """Pre-build the reply text around the numbers (the reply path formats one per packet):
        the layout of :func:`format_sen` — AK, Stop, the extra elements sorted by name, IPOC."""
        format_sen(0, (0.0,) * 6, self.sensor_type, extra=self.extra(0.0) or None)  # validates the names
        head = '<Sen Type="' + self.sensor_type + '"><AK A1="%.6f" A2="%.6f" A3="%.6f" A4="%.6f" A5="%.6f" A6="%.6f"/>'
        tail = ""
        for k in sorted(self.extra(0.0)):
            if k == LASER_TAG and self.has_laser:
                tail += "<Laser>%.4f</Laser>"
            else:
                v = self._constants[k].replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
                tail += f"<{k}>{v.replace('%', '%%')}</{k}>"
        tail += "<IPOC>%d</IPOC></Sen>"
        self._tmpl = {
            False: head + ("<Stop>0</Stop>" if self.has_stop else "") + tail,
            True: head + "<Stop>1</Stop>" + tail,
        }

    def extra(self, laser: float = 0.0) -> dict[str, str]:
        """The plain elements besides AK and Stop, as :func:`format_sen` takes them."""
        out = dict(self._constants)
        if self.has_laser:
            out[LASER_TAG] = f"{laser:.4f}"
        return out

    def format(self, ipoc: int, ak_deg: Sequence[float], *, stop: bool = False, laser: float = 0.0) -> bytes:
        """The reply for ``ipoc``: corrections ``ak_deg`` (deg), the Stop flag, the laser fraction.

        The same bytes as :func:`format_sen` with this configuration's elements (checked at
        construction), from a pre-built template: about half the cost of ``format_sen`` with
        extra elements, as it runs on the reply path once per packet. Raises :class:`RsiFormatError` for a
        non-finite value or a Stop the configuration cannot carry.
        """
        a1, a2, a3, a4, a5, a6 = ak_deg
        if not math.isfinite(a1 + a2 + a3 + a4 + a5 + a6 + laser):
            raise RsiFormatError(
                f"non-finite axis correction or laser value {list(ak_deg)!r}, {laser!r} for IPOC {ipoc}"
            )
        if stop and not self.has_stop:
            raise RsiFormatError("the configuration has no Stop element: RSI cannot be ended from here")
        if self.has_laser:
            return (self._tmpl[stop] % (a1, a2, a3, a4, a5, a6, laser, ipoc)).encode("ascii")
        return (self._tmpl[stop] % (a1, a2, a3, a4, a5, a6, ipoc)).encode("ascii")

    @classmethod
    def for_cell(cls, cell, **kw) -> "ReplyFormat":
        """The reply format of the configuration ``layla krl export`` writes for ``cell``."""
        return cls(ethernet_config_for_cell(cell, **kw))


# ================================================================================ for a cell
def ethernet_config_for_cell(
    cell,
    *,
    sensor_ip: str | None = None,
    digital_inputs: Mapping[str, int] | Iterable[tuple[str, int]] | None = None,
    laser: bool = True,
) -> EthernetConfig:
    """The Ethernet configuration LayLa uses for ``cell`` (``layla_planner.cell.CellConfig``).

    Robot → us: RIst, RSol, AIPos, ASPos, Delay, then the digital inputs as ``<Di NAME="0|1" …/>``
    (channels 1..n). Us → robot: ``AK.A1..A6`` on channels 1..6 with HOLDON=1 (a late cycle
    keeps the correction: the robot holds still instead of jumping back to the RSI start),
    ``Stop`` on 7 (HOLDON 0), ``Laser`` on 8 with HOLDON=0: on a late cycle, when the robot
    holds still, the laser set-point drops to 0 instead of heating one spot.

    Args:
        sensor_ip: our address on the RSI network (default ``cell.rsi.listen_host``).
        digital_inputs: name → ``$IN`` index (default :data:`DEFAULT_DIGITAL_INPUTS`).
        laser: send the laser set-point.
    """
    rsi = cell.rsi
    send = [Element(tag=t, type="DOUBLE") for t in ("DEF_RIst", "DEF_RSol", "DEF_AIPos", "DEF_ASPos")]
    send.append(Element(tag="DEF_Delay", type="LONG"))
    di = dict(DEFAULT_DIGITAL_INPUTS if digital_inputs is None else digital_inputs)
    for ch, name in enumerate(di, start=1):
        if not _NAME.match(name):
            raise RsiConfigError(f"digital input name {name!r} is not a valid XML name")
        send.append(Element(tag=f"{DIGITAL_INPUT_GROUP}.{name}", type="LONG", indx=ch))
    receive = [Element(tag=f"AK.{a}", type="DOUBLE", indx=i, holdon=True) for i, a in enumerate(AXES, start=1)]
    receive.append(Element(tag=STOP_TAG, type="BOOL", indx=7, holdon=False))
    if laser:
        receive.append(Element(tag=LASER_TAG, type="DOUBLE", indx=8, holdon=False))
    return EthernetConfig(
        ip_number=sensor_ip or rsi.listen_host,
        port=rsi.listen_port,
        sentype=rsi.sensor_type,
        onlysend=False,
        send=tuple(send),
        receive=tuple(receive),
    )
