"""The daemon's RSI codec against the real KR C4 capture, xml.etree, and malformed input."""

from __future__ import annotations

import math
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from layla_kuka.rsi import AXES, RobPacket, RsiFormatError, RsiParseError, format_sen, parse_rob

import rsi_emulator

#: The full real capture (6,523 datagrams) in the shared data directory beside the repository,
#: and the excerpt of it that ships with the emulator (230 datagrams in contiguous blocks: the
#: start, the onset of motion, every late cycle with its neighbours, the extremes, the end).
CAPTURE = Path(__file__).resolve().parents[1].parent / "shared/data/rsi/kr_c4_rsi3_capture.xml.txt"
EXCERPT = Path(rsi_emulator.__file__).parent / "data" / "kr_c4_rsi3_capture_excerpt.xml.txt"
#: Both when the full capture is there, else the excerpt alone (never a skip).
CAPTURES = [pytest.param(EXCERPT, id="excerpt")] + ([pytest.param(CAPTURE, id="full")] if CAPTURE.is_file() else [])

SAMPLE = (
    b'<Rob Type="KUKA"><AIPos A1="1.5" A2="-90.0" A3="90.25" A4="-0.0001" A5="12.0" A6="-179.9"/>'
    b'<ASPos A1="0.0" A2="-90.0" A3="90.0" A4="0.0" A5="0.0" A6="0.0"/><Delay D="3"/>'
    b'<Tech C11="0.0" C12="0.0"  C13="0.0"/><DiL>0</DiL><Digout o1="0" o2="0" o3="0"/>'
    b"<Source1>-19.8</Source1><IPOC>762192</IPOC></Rob>"
)
SAMPLE_AIPOS = (1.5, -90.0, 90.25, -0.0001, 12.0, -179.9)


def capture_lines(path: Path) -> list[bytes]:
    lines = [ln for ln in path.read_bytes().splitlines(keepends=True) if ln.strip()]
    assert len(lines) == 230 if path == EXCERPT else len(lines) > 1000
    return lines


def etree_values(line: bytes):
    root = ET.fromstring(line)
    assert root.tag == "Rob"
    ai = tuple(float(root.find("AIPos").get(a)) for a in AXES)
    asp = root.find("ASPos")
    asp = None if asp is None else tuple(float(asp.get(a)) for a in AXES)
    d = root.find("Delay")
    return int(root.findtext("IPOC")), ai, asp, (None if d is None else int(d.get("D")))


# --- the real capture --------------------------------------------------------------------
@pytest.mark.parametrize("path", CAPTURES)
def test_every_capture_line_parses_and_matches_etree(path):
    lines = capture_lines(path)
    prev = None
    for n, line in enumerate(lines):
        p = parse_rob(line)  # lines keep their trailing newline
        ipoc, ai, asp, d = etree_values(line)
        assert p.ipoc == ipoc, n
        assert p.aipos == ai, n
        assert p.aspos == asp, n
        assert p.delay == d, n
        assert p.rist is None
        if prev is not None:  # one cycle on (the excerpt's blocks: a whole number of cycles on)
            step = p.ipoc - prev
            assert step == 4 or (path == EXCERPT and step > 0 and step % 4 == 0), (
                f"line {n + 1}: IPOC {p.ipoc} after {prev}"
            )
        prev = p.ipoc
    # the capture is not trivially constant: A1 moves through a real range
    a1 = np.array([parse_rob(ln).aipos[0] for ln in lines])
    assert a1.max() - a1.min() > 10.0


@pytest.mark.parametrize("path", CAPTURES)
def test_capture_delay_sequence_recovered(path):
    lines = capture_lines(path)
    delays = [parse_rob(ln).delay for ln in lines]
    ref = [etree_values(ln)[3] for ln in lines]
    assert delays == ref
    first = next(i for i, d in enumerate(delays) if d)
    # the controller counted two consecutive late answers, then recovered
    assert delays[first : first + 3] == [1, 2, 0]
    assert parse_rob(lines[first + 1]).ipoc == parse_rob(lines[first]).ipoc + 4
    assert max(delays) == 2
    assert sum(1 for d in delays if d) >= 5


# --- tolerated variations ----------------------------------------------------------------
@pytest.mark.parametrize(
    "variant",
    [
        SAMPLE,
        SAMPLE + b"\n",
        SAMPLE + b"\r\n",
        b"  " + SAMPLE + b"\n\n",
        SAMPLE.replace(b'" A', b'"  A'),  # double spaces between attributes
        SAMPLE.replace(b'<AIPos A1="1.5" A2="-90.0"', b'<AIPos A2="-90.0"   A1="1.5"'),  # order
        SAMPLE.replace(
            b'<AIPos A1="1.5" A2="-90.0" A3="90.25" A4="-0.0001" A5="12.0" A6="-179.9"/>',
            b'<AIPos A6="-179.9" A5="12.0" A4="-0.0001" A3="90.25" A2="-90.0" A1="1.5" />',
        ),
        SAMPLE.replace(b"<ASPos", b"<DiL>1</DiL><ASPos"),  # elements in other places
        SAMPLE.replace(b'<AIPos A1="1.5"', b'<AIPos\tA1 = "1.5"'),  # tab, spaces around '='
        SAMPLE.replace(b'A1="1.5"', b'A1="1.5e0"'),
        SAMPLE.replace(b'A1="1.5"', b'A1="+1.50"'),
        SAMPLE.replace(b'A6="-179.9"/>', b'A6="-179.9"></AIPos>'),  # non-self-closing element
    ],
)
def test_variants_parse_to_same_values(variant):
    p = parse_rob(variant)
    assert p.ipoc == 762192
    assert p.aipos == SAMPLE_AIPOS
    assert p.aspos == (0.0, -90.0, 90.0, 0.0, 0.0, 0.0)
    assert p.delay == 3


def test_bytearray_and_memoryview():
    assert parse_rob(bytearray(SAMPLE)).aipos == SAMPLE_AIPOS
    assert parse_rob(memoryview(SAMPLE)).ipoc == 762192


def test_optional_elements_absent_and_rist_present():
    minimal = b'<Rob Type="KUKA"><AIPos A1="1" A2="2" A3="3" A4="4" A5="5" A6="6"/><IPOC>4</IPOC></Rob>'
    p = parse_rob(minimal)
    assert p == RobPacket(ipoc=4, aipos=(1.0, 2.0, 3.0, 4.0, 5.0, 6.0))
    assert p.aspos is None and p.rist is None and p.delay is None
    with_rist = SAMPLE.replace(b"<Delay", b'<RIst X="1200.5" Y="-3.25" Z="900.0" A="180.0" B="0.5" C="-179.75"/><Delay')
    p = parse_rob(with_rist)
    assert p.rist == (1200.5, -3.25, 900.0, 180.0, 0.5, -179.75)
    assert p.aipos == SAMPLE_AIPOS and p.delay == 3
    shuffled = with_rist.replace(b'X="1200.5" Y="-3.25"', b'Y="-3.25"  X="1200.5"')
    assert parse_rob(shuffled).rist == (1200.5, -3.25, 900.0, 180.0, 0.5, -179.75)


def test_digital_inputs_read_and_other_di_elements_ignored():
    """``<Di ToolReady=".." LaserReady="..">`` (LayLa's KRL export) is read on both paths; the
    capture's ``<DiL>`` and ``<Digout>`` are other elements."""
    assert parse_rob(SAMPLE).inputs is None  # the real capture has <DiL> and <Digout>, no <Di>
    di = SAMPLE.replace(b"<IPOC>", b'<Di ToolReady="1" LaserReady="0"/><IPOC>')
    assert parse_rob(di).inputs == (("ToolReady", 1), ("LaserReady", 0))
    slow = di.replace(b'A1="1.5" A2', b'A2="-90.0" A1="1.5" A3').replace(b' A3="90.25"', b"", 1)  # attribute order
    p = parse_rob(slow)
    assert p.aipos[0] == 1.5 and p.inputs == (("ToolReady", 1), ("LaserReady", 0))
    with pytest.raises(RsiParseError, match="not a digital input value"):
        parse_rob(di.replace(b'LaserReady="0"', b'LaserReady="on"'))


# --- malformed input ---------------------------------------------------------------------
@pytest.mark.parametrize(
    "bad, words",
    [
        (b"", "not a <Rob>"),
        (b"hello", "not a <Rob>"),
        (SAMPLE.replace(b"<Rob", b"<Sen").replace(b"</Rob>", b"</Sen>"), "not a <Rob>"),
        (SAMPLE.replace(b"<Rob ", b"<Robot "), "not a <Rob>"),
        (SAMPLE[:-3], "not closed"),
        (SAMPLE[:200], "not closed"),
        (SAMPLE.replace(b"<IPOC>762192</IPOC>", b""), "no <IPOC>"),
        (SAMPLE.replace(b"762192", b"-4"), "IPOC"),
        (SAMPLE.replace(b"762192", b"12a"), "IPOC"),
        (SAMPLE.replace(b"762192", b""), "IPOC"),
        (SAMPLE.replace(b"</IPOC>", b""), "IPOC"),
        (
            SAMPLE.replace(b'<AIPos A1="1.5" A2="-90.0" A3="90.25" A4="-0.0001" A5="12.0" A6="-179.9"/>', b""),
            "no <AIPos>",
        ),
        (SAMPLE.replace(b' A3="90.25"', b""), "lacks attribute A3"),
        (SAMPLE.replace(b'A1="1.5"', b'A1="abc"'), "not a number"),
        (SAMPLE.replace(b'A1="1.5"', b'A1=""'), "not a number"),
        (SAMPLE.replace(b'A1="1.5"', b'A1="1.2.3"'), "not a number"),
        (SAMPLE.replace(b'A1="1.5"', b'A1="nan"'), "not a number"),
        (SAMPLE.replace(b'A1="1.5"', b'A1="inf"'), "not a number"),
        (SAMPLE.replace(b'A1="1.5"', b'A1="1_5"'), "not a number"),
        (SAMPLE.replace(b'A1="1.5"', b'A1="1e999"'), "out of range"),
        (SAMPLE.replace(b'<ASPos A1="0.0"', b'<ASPos A1="x"'), "<ASPos A1"),
        (SAMPLE.replace(b'D="3"', b'D="-1"'), "Delay"),
        (SAMPLE.replace(b'D="3"', b'D="soon"'), "Delay"),
        (SAMPLE.replace(b"<AIPos A1", b"<AIPosX A1"), "no <AIPos>"),
    ],
)
def test_malformed_raises_with_clear_message(bad, words):
    with pytest.raises(RsiParseError, match=words.replace("<", "<").replace("(", r"\(")):
        parse_rob(bad)


def test_non_bytes_rejected():
    with pytest.raises(RsiParseError, match="expected bytes"):
        parse_rob(SAMPLE.decode())  # type: ignore[arg-type]


def test_every_truncation_raises_parse_error():
    for k in range(len(SAMPLE) - 1):
        with pytest.raises(RsiParseError):
            parse_rob(SAMPLE[:k])


@settings(max_examples=300, deadline=None)
@given(st.integers(0, len(SAMPLE) - 1), st.binary(min_size=0, max_size=3))
def test_mutations_raise_only_parse_error(pos, junk):
    mutated = SAMPLE[:pos] + junk + SAMPLE[pos + 1 :]
    try:
        p = parse_rob(mutated)
    except RsiParseError:
        return
    # when it parses and the mutation left well-formed XML, it must agree with a real XML parser
    # (damage in elements the codec ignores is tolerated, so etree may refuse what we accept)
    try:
        ipoc, ai, asp, d = etree_values(mutated)
    except (ET.ParseError, AttributeError, TypeError, ValueError):
        return
    assert (p.ipoc, p.aipos, p.aspos, p.delay) == (ipoc, ai, asp, d)


# --- format_sen --------------------------------------------------------------------------
def test_format_sen_exact_text():
    out = format_sen(762192, [0.0, -0.5, 1.25, 0.0001, -12.345678, 180.0])
    assert out == (
        b'<Sen Type="ImFree"><AK A1="0.000000" A2="-0.500000" A3="1.250000" A4="0.000100" '
        b'A5="-12.345678" A6="180.000000"/><IPOC>762192</IPOC></Sen>'
    )


@settings(max_examples=200, deadline=None)
@given(
    st.integers(0, 2**40), st.lists(st.floats(-360.0, 360.0, allow_nan=False), min_size=6, max_size=6), st.booleans()
)
def test_format_sen_round_trips_through_etree(ipoc, ak, stop):
    out = format_sen(ipoc, ak, stop=stop, extra={"Laser": "0.5"})
    root = ET.fromstring(out)
    assert root.tag == "Sen" and root.get("Type") == "ImFree"
    got = [float(root.find("AK").get(a)) for a in AXES]
    assert np.allclose(got, ak, rtol=0, atol=5.1e-7)  # %.6f: well below 0.0001°
    assert int(root.findtext("IPOC")) == ipoc
    assert (root.findtext("Stop") == "1") is stop
    assert root.findtext("Laser") == "0.5"
    assert [c.tag for c in root][-1] == "IPOC"


def test_format_sen_resolution_numpy_input_and_type():
    ak = np.array([12.3456, -0.0001, 0.00005, 1e-7, 90.0, -90.0])
    root = ET.fromstring(format_sen(8, ak, sensor_type="MyType"))
    assert root.get("Type") == "MyType"
    vals = [float(root.find("AK").get(a)) for a in AXES]
    assert vals[0] == 12.3456 and vals[1] == -0.0001 and vals[2] == 0.00005
    assert vals[3] == 0.0  # below resolution


def test_format_sen_extra_stable_order_and_escaping():
    a = format_sen(1, [0] * 6, stop=True, extra={"Laser": "0.5", "Beam": "a<b&c"})
    b = format_sen(1, [0] * 6, stop=True, extra={"Beam": "a<b&c", "Laser": "0.5"})
    assert a == b
    root = ET.fromstring(a)
    assert [c.tag for c in root] == ["AK", "Stop", "Beam", "Laser", "IPOC"]
    assert root.findtext("Beam") == "a<b&c"
    assert b"<Stop>1</Stop>" in a


@pytest.mark.parametrize("ak", [[math.nan, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, math.inf], [0, 0, 0, 0, -math.inf, 0]])
def test_format_sen_refuses_non_finite(ak):
    with pytest.raises(RsiFormatError, match="non-finite"):
        format_sen(4, ak)


@pytest.mark.parametrize("name", ["1abc", "a b", "<x>", "", "IPOC", "AK", "xmlfoo"])
def test_format_sen_refuses_bad_extra_names(name):
    with pytest.raises(RsiFormatError):
        format_sen(4, [0] * 6, extra={name: "1"})


def test_format_sen_wrong_length():
    with pytest.raises(ValueError):
        format_sen(4, [0] * 5)


def test_parse_and_format_are_fast():
    line = SAMPLE + b"\n"
    ak = (0.1, -0.2, 0.3, 0.0001, 12.5, -180.0)
    n = 5000
    t0 = time.perf_counter()
    for _ in range(n):
        p = parse_rob(line)
        format_sen(p.ipoc, ak)
    per = (time.perf_counter() - t0) / n * 1e6
    # ~10 µs on the 2-core reference machine; a generous bound catches pathological regressions
    assert per < 150.0, f"parse+format {per:.1f} µs per packet"
