"""The daemon's KUKA RSI XML codec: parse ``<Rob>`` datagrams, format ``<Sen>`` replies.

This sits on the 4 ms reply path, so it avoids a general XML parser: elements are located with
``bytes.find`` and attributes are read with one precompiled regular expression. It is deliberately
independent of the emulator's codec (``rsi_emulator``): the two sides check each other, and the
real KR C4 capture in ``shared/data/rsi/`` checks both.

What a ``<Rob>`` packet from a KR C4 (RSI 3) looks like::

    <Rob Type="KUKA"><AIPos A1="0.0" A2="-90.0" A3="90.0" A4="0.0" A5="0.0" A6="0.0"/>
    <ASPos A1="0.0" .../><Delay D="0"/><Tech C11="0.0" ... C110="0.0"/><DiL>0</DiL>
    <Digout o1="0" o2="0" o3="0"/><Source1>-19.8</Source1><IPOC>762192</IPOC></Rob>

(one line on the wire). :func:`parse_rob` reads ``IPOC``, ``AIPos`` (required), ``ASPos``,
``RIst`` and ``Delay D`` (optional) and ignores every other element; attribute order and
whitespace between attributes may vary. Angles stay in degrees here, as on the wire.

:func:`format_sen` builds the reply::

    <Sen Type="ImFree"><AK A1="0.000000" ... A6="0.000000"/><IPOC>762192</IPOC></Sen>

with ``<Stop>1</Stop>`` when asked and any extra simple elements (e.g. ``<Laser>0.5</Laser>``)
before ``<IPOC>``. Six decimals resolve 1e-6° (the controller works to 1e-4°).

Cost on the 2-core reference machine (CPython 3.11): parse ≈ 7 µs for the KR C4 layout
(``AIPos``, ``ASPos``, ``Delay`` in that order, read by one regex and one msgspec decode; other
layouts take a generic path, ≈ 13 µs), format ≈ 3 µs. ``RobPacket`` is a ``gc=False`` Struct so
per-packet objects do not feed the cyclic garbage collector.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence

import msgspec

from layla_planner.robot import AXES

__all__ = ["RobPacket", "RsiParseError", "RsiFormatError", "parse_rob", "format_sen", "AXES"]

_CART = ("X", "Y", "Z", "A", "B", "C")


class RsiParseError(ValueError):
    """A datagram that is not a usable ``<Rob>`` packet (the message says what is wrong)."""


class RsiFormatError(ValueError):
    """A reply that must not be sent (non-finite correction, bad element name)."""


class RobPacket(msgspec.Struct, frozen=True, gc=False):
    """One ``<Rob>`` datagram. Angles in degrees, positions in mm (as on the wire)."""

    ipoc: int
    aipos: tuple[float, float, float, float, float, float]
    """Actual axis positions A1..A6, degrees."""
    aspos: tuple[float, float, float, float, float, float] | None = None
    """Setpoint axis positions A1..A6 at RSI start, degrees (``None`` when not sent)."""
    rist: tuple[float, float, float, float, float, float] | None = None
    """Actual Cartesian pose X, Y, Z (mm), A, B, C (deg) (``None`` when not sent)."""
    delay: int | None = None
    """``Delay D``: number of late/missing answers the controller counted (``None`` if absent)."""
    inputs: tuple[tuple[str, int], ...] | None = None
    """The digital inputs the RSI configuration sends as ``<Di NAME="0|1" …/>`` (LayLa's KRL
    export wires ``ToolReady`` and ``LaserReady``), in packet order (``None``: no ``<Di>``)."""


# name="value" pairs; tolerant of extra whitespace around '='.
_ATTR = re.compile(rb'([A-Za-z_][\w.-]*)\s*=\s*"([^"]*)"')
# a decimal number as KUKA writes it (no inf/nan/underscores, which float() would accept)
_NUMBER = re.compile(rb"\s*[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?\s*\Z")
_WS = b" \t\r\n"


def _fast_six(names: tuple[str, ...]) -> re.Pattern[bytes]:
    """Canonical `` N1="v" N2="v" ... N6="v"/>`` (any whitespace between attributes)."""
    return re.compile(rb"\s+".join(rb'%s="([-+.\deE]+)"' % n.encode() for n in names).join((rb"\s+", rb"\s*/?>")))


_DELAY = re.compile(rb'\s+D\s*=\s*"\s*(\d+)\s*"\s*/?>')
_Q = rb'="([^"]*)"'
_FAST_ROB = re.compile(
    rb"<AIPos\s+" + rb"\s+".join(b"%s%s" % (a.encode(), _Q) for a in AXES) + rb"\s*/>\s*"
    rb"<ASPos\s+" + rb"\s+".join(b"%s%s" % (a.encode(), _Q) for a in AXES) + rb"\s*/>\s*"
    rb'<Delay\s+D="(\d+)"\s*/>'
)
_decode13 = msgspec.json.Decoder(
    tuple[float, float, float, float, float, float, float, float, float, float, float, float, int]
).decode
_AX_KEYS = tuple(a.encode() for a in AXES)
_CART_KEYS = tuple(a.encode() for a in _CART)
_FAST_AX = _fast_six(AXES)
_FAST_CART = _fast_six(_CART)


def _excerpt(data: bytes, n: int = 80) -> str:
    s = data[:n].decode("ascii", "replace")
    return s + ("…" if len(data) > n else "")


def _slow_six(data: bytes, tag: bytes, keys: tuple[bytes, ...]):
    """Generic reading of ``<tag k="v" .../>``: any attribute order, precise error messages."""
    name = tag[1:].decode()
    start = 0
    while True:
        i = data.find(tag, start)
        if i < 0:
            return None
        j = i + len(tag)
        if j < len(data) and data[j] in _WS:  # the whole tag name: <AIPos, not <AIPosX
            break
        if j < len(data) and data[j] in b"/>":
            raise RsiParseError(f"<{name}> has no attributes")
        start = j
    end = data.find(b">", j)
    if end < 0:
        raise RsiParseError(f"<{name}> element is not closed (truncated packet?)")
    attrs = dict(_ATTR.findall(data, j, end))
    out = []
    for k in keys:
        raw = attrs.get(k)
        if raw is None:
            raise RsiParseError(f"<{name}> lacks attribute {k.decode()}: {_excerpt(data[i : end + 1])!r}")
        if not _NUMBER.match(raw):
            raise RsiParseError(f'<{name} {k.decode()}="{raw.decode("ascii", "replace")}"> is not a number')
        v = float(raw)
        if not math.isfinite(v):
            raise RsiParseError(f'<{name} {k.decode()}="{raw.decode("ascii", "replace")}"> is out of range')
        out.append(v)
    return tuple(out)


def _six(data: bytes, tag: bytes, fast: re.Pattern[bytes], keys: tuple[bytes, ...]):
    """Six numbers of element ``tag`` (``None`` if absent): canonical fast path, else generic."""
    i = data.find(tag)
    if i < 0:
        return None
    m = fast.match(data, i + len(tag))
    if m is not None:
        try:
            v = tuple(map(float, m.groups()))
        except ValueError:  # e.g. "1.2.3": let the generic reader say what is wrong
            return _slow_six(data, tag, keys)
        if math.isfinite(v[0] + v[1] + v[2] + v[3] + v[4] + v[5]):
            return v
    return _slow_six(data, tag, keys)


def _inputs(data: bytes) -> tuple[tuple[str, int], ...] | None:
    """``<Di NAME="v" …/>`` as ((name, v), …): integers (a DIGIN is 0 or 1), else refused."""
    i = data.find(b"<Di")
    while i >= 0 and data[i + 3 : i + 4] not in (b" ", b"\t", b"\r", b"\n", b"/", b">"):
        i = data.find(b"<Di", i + 3)  # <DiL> and the like are other elements
    if i < 0:
        return None
    end = data.find(b">", i)
    if end < 0:
        raise RsiParseError("<Di> element is not closed (truncated packet?)")
    out = []
    for k, v in _ATTR.findall(data, i + 3, end):
        if not v.strip().isdigit():
            raise RsiParseError(f'<Di {k.decode()}="{v.decode("ascii", "replace")}"> is not a digital input value')
        out.append((k.decode(), int(v)))
    return tuple(out)


def parse_rob(data: bytes) -> RobPacket:
    """Parse one ``<Rob>`` datagram. Raises :class:`RsiParseError` when it is not usable.

    Requires ``<IPOC>`` and ``<AIPos A1..A6>``; reads ``<ASPos>``, ``<RIst>``, ``<Delay D>``
    and ``<Di …>`` when present; ignores everything else.
    """
    if type(data) is not bytes:
        if not isinstance(data, (bytearray, memoryview)):
            raise RsiParseError(f"expected bytes, got {type(data).__name__}")
        data = bytes(data)
    if not data.startswith(b"<Rob") or (len(data) > 4 and data[4] not in b" \t\r\n>"):
        data = data.strip()
        if not data.startswith(b"<Rob") or (len(data) > 4 and data[4] not in b" \t\r\n>"):
            raise RsiParseError(f"not a <Rob> packet: {_excerpt(data)!r}")
    if not data.endswith(b"</Rob>"):
        data = data.rstrip()
        if not data.endswith(b"</Rob>"):
            raise RsiParseError(f"<Rob> packet is not closed by </Rob> (truncated?): {_excerpt(data)!r}")

    i = data.find(b"<IPOC>")
    if i < 0:
        raise RsiParseError(f"no <IPOC> in packet: {_excerpt(data)!r}")
    j = data.find(b"</IPOC>", i)
    if j < 0:
        raise RsiParseError("<IPOC> is not closed")
    raw = data[i + 6 : j]
    if not raw.isdigit():
        raw = raw.strip()
        if not raw.isdigit():
            raise RsiParseError(f"<IPOC> is not a non-negative integer: {raw.decode('ascii', 'replace')!r}")

    ipoc = int(raw)

    # Fast path: the KR C4 layout <AIPos .../><ASPos .../><Delay D=".."/>, numbers decoded
    # in one go by msgspec's JSON reader (anything it refuses goes to the generic reader).
    m = _FAST_ROB.search(data)
    if m is not None:
        try:
            v = _decode13(b"[" + b",".join(m.groups()) + b"]")
        except msgspec.DecodeError:
            v = None
        if v is not None and math.isfinite(
            v[0] + v[1] + v[2] + v[3] + v[4] + v[5] + v[6] + v[7] + v[8] + v[9] + v[10] + v[11]
        ):
            rist = _six(data, b"<RIst", _FAST_CART, _CART_KEYS) if b"<RIst" in data else None
            di = _inputs(data) if b"<Di" in data else None
            return RobPacket(ipoc, v[0:6], v[6:12], rist, v[12], di)

    aipos = _six(data, b"<AIPos", _FAST_AX, _AX_KEYS)
    if aipos is None:
        raise RsiParseError(f"no <AIPos> element in packet: {_excerpt(data)!r}")
    aspos = _six(data, b"<ASPos", _FAST_AX, _AX_KEYS)
    rist = _six(data, b"<RIst", _FAST_CART, _CART_KEYS) if b"<RIst" in data else None
    delay = None
    k = data.find(b"<Delay")
    if k >= 0:
        e = data.find(b">", k)
        m = _DELAY.match(data, k + 6, e + 1 if e >= 0 else len(data))
        if m is None:
            raise RsiParseError(f"<Delay D=...> is not a non-negative integer: {_excerpt(data[k : e + 1])!r}")
        delay = int(m.group(1))
    di = _inputs(data) if b"<Di" in data else None
    return RobPacket(ipoc, aipos, aspos, rist, delay, di)


# ---------------------------------------------------------------------------------------------
_NAME = re.compile(r"[A-Za-z_][\w.-]*\Z")
_checked_names: set[str] = set()
_sen_head_cache: dict[str, str] = {}


def _xml_escape(s: str) -> str:
    return s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def _check_name(name: str) -> None:
    if name in _checked_names:
        return
    if (
        not isinstance(name, str)
        or not _NAME.match(name)
        or name.lower().startswith("xml")
        or name in ("AK", "IPOC", "Stop")
    ):
        raise RsiFormatError(f"{name!r} cannot be an extra <Sen> element name")
    _checked_names.add(name)


def format_sen(
    ipoc: int,
    ak_deg: Sequence[float],
    sensor_type: str = "ImFree",
    stop: bool = False,
    extra: Mapping[str, str] | None = None,
    explicit_stop: bool = False,
) -> bytes:
    """The ``<Sen>`` reply for ``ipoc`` with axis corrections ``ak_deg`` (A1..A6, degrees).

    ``stop`` adds ``<Stop>1</Stop>`` (``explicit_stop``: ``<Stop>0</Stop>`` otherwise, for a
    configuration that declares the Stop element); ``extra`` adds ``<name>value</name>`` elements sorted by
    name (a stable order whatever the caller's dict order). Raises :class:`RsiFormatError` for
    a non-finite correction or an unusable element name: such a packet never reaches the robot.
    """
    a1, a2, a3, a4, a5, a6 = ak_deg
    # one finite check for all six: a sum is finite only if every term is (and none overflows)
    if not math.isfinite(a1 + a2 + a3 + a4 + a5 + a6):
        raise RsiFormatError(f"non-finite axis correction {list(ak_deg)!r} for IPOC {ipoc}")
    head = _sen_head_cache.get(sensor_type)
    if head is None:
        if not _NAME.match(sensor_type):
            raise RsiFormatError(f"{sensor_type!r} is not a valid sensor type")
        head = _sen_head_cache[sensor_type] = (
            '<Sen Type="' + sensor_type + '"><AK A1="%.6f" A2="%.6f" A3="%.6f" A4="%.6f" A5="%.6f" A6="%.6f"/>'
        )
    s = head % (a1, a2, a3, a4, a5, a6)
    if stop:
        s += "<Stop>1</Stop>"
    elif explicit_stop:
        s += "<Stop>0</Stop>"
    if extra:
        for k in sorted(extra):
            _check_name(k)
            s += f"<{k}>{_xml_escape(str(extra[k]))}</{k}>"
    return (s + "<IPOC>%d</IPOC></Sen>" % ipoc).encode("ascii", "xmlcharrefreplace")
