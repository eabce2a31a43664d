"""The emulator's RSI XML codec: strict <Sen> parsing, <Rob> formatting."""

from __future__ import annotations

import re

import pytest

from rsi_emulator.protocol import RobFormatter, RobPacket, SenError, SenTypeError, element_order, parse_rob, parse_sen

AK0 = 'A1="0.0" A2="0.0" A3="0.0" A4="0.0" A5="0.0" A6="0.0"'


def sen(body: str, typ: str = "ImFree") -> bytes:
    return f'<Sen Type="{typ}">{body}</Sen>'.encode()


def test_parse_sen_valid_reply():
    p = parse_sen(sen('<AK A1="1.5" A2="-0.25" A3="0" A4="+2" A5=".5" A6="-1e-3"/><IPOC>762196</IPOC>'), "ImFree")
    assert p.type == "ImFree"
    assert p.ak == (1.5, -0.25, 0.0, 2.0, 0.5, -0.001)
    assert p.ipoc == 762196
    assert p.stop is False


def test_parse_sen_tolerates_xml_level_variations():
    # attribute order and spacing, other elements, trailing newline / NUL, IPOC before AK
    data = (
        b'<Sen Type="ImFree"><IPOC> 8 </IPOC><EStr>hello</EStr>'
        b'<AK  A6="6" A5="5"   A4="4" A3="3" A2="2" A1="1" /><Stop>0</Stop></Sen>\r\n\x00'
    )
    p = parse_sen(data, "ImFree")
    assert p.ak == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    assert p.ipoc == 8 and p.stop is False
    assert parse_sen(sen(f"<AK {AK0}/><IPOC>4</IPOC><Stop>1</Stop>")).stop is True


@pytest.mark.parametrize(
    "data, message",
    [
        (b"", "empty"),
        (b"hello", "not well-formed XML"),
        (b'<Sen Type="ImFree"><AK A1="0"', "not well-formed XML"),
        (f'<Rob Type="ImFree"><AK {AK0}/><IPOC>4</IPOC></Rob>'.encode(), "root element is <Rob>, expected <Sen>"),
        (f"<Sen><AK {AK0}/><IPOC>4</IPOC></Sen>".encode(), "no Type attribute"),
        (sen("<IPOC>4</IPOC>"), "missing <AK>"),
        (sen(f"<AK {AK0}/><AK {AK0}/><IPOC>4</IPOC>"), "2 <AK> elements"),
        (sen('<AK A1="0" A2="0" A3="0" A5="0" A6="0"/><IPOC>4</IPOC>'), "lacks attribute(s) A4"),
        (sen(f'<AK {AK0} A7="0"/><IPOC>4</IPOC>'), "unexpected attribute(s) A7"),
        (sen('<AK A1="0" A2="x" A3="0" A4="0" A5="0" A6="0"/><IPOC>4</IPOC>'), "AK A2='x' is not a decimal number"),
        (sen('<AK A1="0" A2="0" A3="nan" A4="0" A5="0" A6="0"/><IPOC>4</IPOC>'), "AK A3='nan'"),
        (sen('<AK A1="0" A2="0" A3="0" A4="inf" A5="0" A6="0"/><IPOC>4</IPOC>'), "AK A4='inf'"),
        (sen('<AK A1="1,5" A2="0" A3="0" A4="0" A5="0" A6="0"/><IPOC>4</IPOC>'), "AK A1='1,5'"),
        (sen('<AK A1=" 1" A2="0" A3="0" A4="0" A5="0" A6="0"/><IPOC>4</IPOC>'), "AK A1=' 1'"),
        (sen('<AK A1="1_0" A2="0" A3="0" A4="0" A5="0" A6="0"/><IPOC>4</IPOC>'), "AK A1='1_0'"),
        (sen(f"<AK {AK0}/>"), "missing <IPOC>"),
        (sen(f"<AK {AK0}/><IPOC>-4</IPOC>"), "IPOC '-4' is not an unsigned integer"),
        (sen(f"<AK {AK0}/><IPOC>4.0</IPOC>"), "IPOC '4.0'"),
        (sen(f"<AK {AK0}/><IPOC>4</IPOC><Stop>yes</Stop>"), "<Stop> must be a single 0 or 1"),
    ],
)
def test_parse_sen_rejects_format_mistakes(data, message):
    with pytest.raises(SenError) as e:
        parse_sen(data, "ImFree")
    assert not isinstance(e.value, SenTypeError)
    assert message in str(e.value)


def test_parse_sen_wrong_type_is_its_own_error():
    data = sen(f"<AK {AK0}/><IPOC>4</IPOC>", typ="ImFreeX")
    with pytest.raises(SenTypeError, match='Type="ImFreeX", expected Type="ImFree"'):
        parse_sen(data, "ImFree")
    assert parse_sen(data).type == "ImFreeX"  # no expected type: any


def test_formatter_layout_and_numbers():
    f = RobFormatter(precision=4)
    pkt = RobPacket(
        rist=(1550.0, 0.0, 1569.0, 180.0, -0.0, 180.0),
        rsol=(1, 2, 3, 4, 5, 6),
        aipos=(0.0, -90.0, 90.0, -0.00004, 90.123456, 1e-9),
        aspos=(0.0, -90.0, 90.0, 0.0, 90.0, 0.0),
        delay=3,
        ipoc=762192,
    )
    data = f.format(pkt)
    assert data == (
        b'<Rob Type="KUKA"><RIst X="1550.0000" Y="0.0000" Z="1569.0000" A="180.0000" B="0.0000" '
        b'C="180.0000"/><RSol X="1.0000" Y="2.0000" Z="3.0000" A="4.0000" B="5.0000" C="6.0000"/>'
        b'<AIPos A1="0.0000" A2="-90.0000" A3="90.0000" A4="0.0000" A5="90.1235" A6="0.0000"/>'
        b'<ASPos A1="0.0000" A2="-90.0000" A3="90.0000" A4="0.0000" A5="90.0000" A6="0.0000"/>'
        b'<Delay D="3"/><IPOC>762192</IPOC></Rob>\n'
    )
    assert b"-0.0000" not in data  # quantised values never print a negative zero
    assert element_order(data) == ["RIst", "RSol", "AIPos", "ASPos", "Delay", "IPOC"]
    back = parse_rob(data)
    assert back.aipos == (0.0, -90.0, 90.0, 0.0, 90.1235, 0.0) and back.delay == 3 and back.ipoc == 762192


def test_formatter_precision_and_element_subset():
    f = RobFormatter(precision=1, elements=("AIPos", "Delay"))
    data = f.format(RobPacket(aipos=(21.64, -90, 90, 0, 0, 0), aspos=(0,) * 6, delay=0, ipoc=4))
    assert (
        data == b'<Rob Type="KUKA"><AIPos A1="21.6" A2="-90.0" A3="90.0" A4="0.0" A5="0.0" A6="0.0"/>'
        b'<Delay D="0"/><IPOC>4</IPOC></Rob>\n'
    )
    assert re.search(rb'A1="[^"]*" A2', data)  # single space between attributes


def test_parse_rob_rejects_non_rob():
    with pytest.raises(ValueError, match="expected <Rob>"):
        parse_rob(b'<Sen Type="ImFree"/>')
    with pytest.raises(ValueError, match="AIPos"):
        parse_rob(b'<Rob Type="KUKA"><AIPos A1="0"/><IPOC>1</IPOC></Rob>')
