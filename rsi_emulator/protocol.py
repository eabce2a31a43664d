"""The emulator's own RSI XML codec: it formats ``<Rob>`` and parses ``<Sen>``.

This codec is deliberately independent of the daemon's (it is the other side of the wire and
must catch the daemon's mistakes). Robot → external system, one line ending in ``\\n``::

    <Rob Type="KUKA"><RIst X=".." Y=".." Z=".." A=".." B=".." C=".."/><RSol .../>
    <AIPos A1=".." ... A6=".."/><ASPos .../><Delay D="0"/><IPOC>762192</IPOC></Rob>

(one line, no spaces between elements, one space between attributes, IPOC last — the layout of
the real KR C4; positions in degrees/mm printed with a fixed number of decimals).

External system → robot::

    <Sen Type="ImFree"><AK A1=".." A2=".." A3=".." A4=".." A5=".." A6=".."/><IPOC>762192</IPOC></Sen>

optionally with ``<Stop>1</Stop>``. :func:`parse_sen` is strict about what the robot needs
(root ``Sen``, the configured ``Type``, one ``AK`` with exactly A1..A6 as plain decimal numbers,
one integer ``IPOC``, ``Stop`` 0/1) and tolerant where XML is (attribute order and spacing,
other elements, trailing whitespace or NUL bytes). :func:`parse_rob` reads real-controller
``<Rob>`` messages (extra elements such as ``Tech``, ``DiL``, ``Digout``; irregular spacing).
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from typing import Iterable, Mapping, Sequence

import msgspec

from .config import AXES, SEND_ELEMENTS

CART = ("X", "Y", "Z", "A", "B", "C")
_AXIS_SET = frozenset(AXES)
#: A plain decimal number, optionally with an exponent (no nan/inf, no spaces, no '_').
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?\Z")
_INTEGER = re.compile(r"\d+\Z")


class SenError(ValueError):
    """A reply the robot cannot use (malformed); ``str(e)`` says why."""


class SenTypeError(SenError):
    """A well-formed reply whose ``Type`` is not the configured sensor type."""


class SenPacket(msgspec.Struct, frozen=True):
    """A parsed ``<Sen>`` reply.

    Attributes:
        type: the ``Type`` attribute.
        ak: total axis correction A1..A6, deg, relative to the RSI start position.
        ipoc: IPOC the reply answers, ms.
        stop: ``<Stop>1</Stop>`` was present.
        laser: the ``<Laser>`` set-point (power fraction), None without the element.
    """

    type: str
    ak: tuple[float, float, float, float, float, float]
    ipoc: int
    stop: bool = False
    laser: float | None = None


class RobPacket(msgspec.Struct, kw_only=True):
    """A ``<Rob>`` message (positions deg, Cartesian X/Y/Z mm and A/B/C deg).

    Elements that are absent are None. ``extra`` keeps other elements as raw attribute dicts
    (``{"Tech": {"C11": "0.0", ...}, "DiL": {"": "0"}}``: element text under the key "").
    """

    type: str = "KUKA"
    rist: tuple[float, ...] | None = None
    rsol: tuple[float, ...] | None = None
    aipos: tuple[float, ...] | None = None
    aspos: tuple[float, ...] | None = None
    delay: int | None = None
    ipoc: int = 0
    extra: dict[str, dict[str, str]] = msgspec.field(default_factory=dict)


def _number(s: str, what: str) -> float:
    if not _NUMBER.match(s):
        raise SenError(f"{what}={s!r} is not a decimal number")
    v = float(s)
    if not math.isfinite(v):
        raise SenError(f"{what}={s!r} is not finite")
    return v


def _xml_root(data: bytes | str, what: str) -> ET.Element:
    if isinstance(data, str):
        data = data.encode("utf-8")
    data = data.rstrip(b"\x00 \t\r\n")
    if not data:
        raise SenError(f"empty {what} datagram")
    try:
        return ET.fromstring(data)
    except ET.ParseError as e:
        raise SenError(f"not well-formed XML ({e})") from None


def parse_sen(data: bytes | str, expected_type: str | None = None) -> SenPacket:
    """Parse one ``<Sen>`` reply.

    Args:
        data: the datagram.
        expected_type: the configured sensor type; a different ``Type`` raises
            :class:`SenTypeError` (None: any type).
    Raises:
        SenError: the reply is malformed (message says what is wrong).
    """
    root = _xml_root(data, "reply")
    if root.tag != "Sen":
        raise SenError(f"root element is <{root.tag}>, expected <Sen>")
    typ = root.get("Type")
    if typ is None:
        raise SenError("<Sen> has no Type attribute")
    ak_el = root.findall("AK")
    if len(ak_el) != 1:
        raise SenError("missing <AK> element" if not ak_el else f"{len(ak_el)} <AK> elements, expected one")
    attrs = ak_el[0].attrib
    missing = [a for a in AXES if a not in attrs]
    if missing:
        raise SenError(f"<AK> lacks attribute(s) {', '.join(missing)}")
    unknown = [a for a in attrs if a not in _AXIS_SET]
    if unknown:
        raise SenError(f"<AK> has unexpected attribute(s) {', '.join(unknown)}")
    ak = tuple(_number(attrs[a], f"AK {a}") for a in AXES)
    ipoc_el = root.findall("IPOC")
    if len(ipoc_el) != 1:
        raise SenError("missing <IPOC> element" if not ipoc_el else f"{len(ipoc_el)} <IPOC> elements, expected one")
    text = (ipoc_el[0].text or "").strip()
    if not _INTEGER.match(text):
        raise SenError(f"IPOC {text!r} is not an unsigned integer")
    stop = False
    stop_el = root.findall("Stop")
    if stop_el:
        s = (stop_el[0].text or "").strip()
        if len(stop_el) > 1 or s not in ("0", "1"):
            raise SenError(f"<Stop> must be a single 0 or 1, got {s!r}")
        stop = s == "1"
    if expected_type is not None and typ != expected_type:
        raise SenTypeError(f'Type="{typ}", expected Type="{expected_type}"')
    las = root.find("Laser")
    laser = _number((las.text or "").strip(), "Laser") if las is not None else None
    return SenPacket(type=typ, ak=ak, ipoc=int(text), stop=stop, laser=laser)  # type: ignore[arg-type]


def parse_rob(data: bytes | str) -> RobPacket:
    """Parse one ``<Rob>`` message (the robot's side; tolerant of real-controller layouts).

    Raises:
        ValueError: not a ``<Rob>`` message or an element has missing/non-numeric values.
    """
    root = _xml_root(data, "robot")
    if root.tag != "Rob":
        raise ValueError(f"root element is <{root.tag}>, expected <Rob>")
    pkt = RobPacket(type=root.get("Type", ""))
    for el in root:
        tag = el.tag
        try:
            if tag in ("RIst", "RSol"):
                setattr(pkt, tag.lower(), tuple(float(el.attrib[k]) for k in CART))
            elif tag in ("AIPos", "ASPos"):
                setattr(pkt, tag.lower(), tuple(float(el.attrib[k]) for k in AXES))
            elif tag == "Delay":
                pkt.delay = int(el.attrib["D"])
            elif tag == "IPOC":
                pkt.ipoc = int((el.text or "").strip())
            else:
                d = dict(el.attrib)
                if el.text is not None:
                    d[""] = el.text
                pkt.extra[tag] = d
        except (KeyError, ValueError) as e:
            raise ValueError(f"<{tag}>: {e!s}") from None
    return pkt


def element_order(data: bytes | str) -> list[str]:
    """Tags of the top-level elements of a message, in order."""
    return [el.tag for el in _xml_root(data, "message")]


def render_inputs(inputs: Iterable[tuple[str, str, str]]) -> dict[str, str]:
    """Element texts of (element, attribute, value) inputs: the attributes of one element
    grouped in order (``<Di ToolReady="0" LaserReady="1"/>``), attribute "" → ``<Tag>v</Tag>``."""
    groups: dict[str, list[tuple[str, str]]] = {}
    for el, at, v in inputs:
        groups.setdefault(el, []).append((at, v))
    out = {}
    for el, items in groups.items():
        text = [v for a, v in items if not a]
        attrs = " ".join(f'{a}="{v}"' for a, v in items if a)
        if text:
            out[el] = f"<{el}{' ' + attrs if attrs else ''}>{text[0]}</{el}>"
        else:
            out[el] = f"<{el} {attrs}/>"
    return out


class RobFormatter:
    """Formats ``<Rob>`` messages with a fixed number of decimals, like the real controller.

    The element strings for positions can be rendered ahead of time (:meth:`axes`,
    :meth:`cart`) and joined at the tick with the Delay and IPOC (:meth:`join`), which keeps
    the work at the send deadline to a string join.
    """

    def __init__(
        self,
        precision: int = 4,
        elements: Sequence[str] = SEND_ELEMENTS,
        robot_type: str = "KUKA",
        inputs: Sequence[tuple[str, str, str]] = (),
    ) -> None:
        self.precision = precision
        #: further SEND elements (e.g. ``<Di ToolReady="0" LaserReady="0"/>``), rendered once: tag → text
        self.inputs: dict[str, str] = render_inputs(inputs)
        self.elements = tuple(e for e in elements if e != "IPOC") + tuple(self.inputs)
        self._head = f'<Rob Type="{robot_type}">'
        self._num = f"{{:.{precision}f}}".format

    def quantise(self, x: float) -> float:
        """``x`` rounded to the printed precision (never -0.0)."""
        return round(x, self.precision) + 0.0

    def number(self, x: float) -> str:
        """``x`` as printed on the wire (fixed decimals, no '-0.0')."""
        return self._num(round(x, self.precision) + 0.0)

    def axes(self, tag: str, values_deg: Iterable[float]) -> str:
        """``<tag A1=".." ... A6=".."/>`` from six axis values (deg)."""
        num = self.number
        return f"<{tag} " + " ".join(f'{a}="{num(v)}"' for a, v in zip(AXES, values_deg)) + "/>"

    def cart(self, tag: str, xyzabc: Iterable[float]) -> str:
        """``<tag X=".." Y=".." Z=".." A=".." B=".." C=".."/>`` (mm, deg)."""
        num = self.number
        return f"<{tag} " + " ".join(f'{k}="{num(v)}"' for k, v in zip(CART, xyzabc)) + "/>"

    def join(self, rendered: Mapping[str, str], delay: int, ipoc: int) -> bytes:
        """The datagram from pre-rendered position elements (keyed by tag), Delay and IPOC."""
        return self._join(self.elements, rendered, delay, ipoc)

    def _join(self, elements: Sequence[str], rendered: Mapping[str, str], delay: int, ipoc: int) -> bytes:
        parts = [self._head]
        for e in elements:
            parts.append(f'<Delay D="{delay}"/>' if e == "Delay" else rendered[e])
        parts.append(f"<IPOC>{ipoc}</IPOC></Rob>\n")
        return "".join(parts).encode("ascii")

    def format(self, pkt: RobPacket) -> bytes:
        """The datagram of a :class:`RobPacket` (elements in this formatter's order; the ones
        that are None in ``pkt`` are left out; ``extra`` is not sent)."""
        rendered: dict[str, str] = {}
        elements = []
        for e in self.elements:
            if e in self.inputs:
                continue
            if e == "Delay":
                if pkt.delay is not None:
                    elements.append(e)
                continue
            v = getattr(pkt, e.lower())
            if v is None:
                continue
            elements.append(e)
            rendered[e] = self.cart(e, v) if e in ("RIst", "RSol") else self.axes(e, v)
        return self._join(elements, rendered, pkt.delay or 0, pkt.ipoc)
