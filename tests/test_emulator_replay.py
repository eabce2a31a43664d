"""Replay of a real KR C4 / RSI 3 capture: our <Rob> layout and parser against the real thing.

The capture (one ``<Rob>`` datagram per line) carries elements the emulator does not send
(``Tech``, ``DiL``, ``Digout``, ``Source1``; a double space between two ``Tech`` attributes).
For the elements we do send, the emulator's datagrams must be byte-identical to the real ones.

The shipped excerpt (``rsi_emulator/data``) always runs; the full capture in the shared data
directory (``../shared/data/rsi/`` relative to the repository) runs when it is present.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import rsi_emulator
from rsi_emulator.config import EmulatorConfig
from rsi_emulator.controller import Controller
from rsi_emulator.protocol import RobFormatter, element_order, parse_rob

REPO = Path(__file__).resolve().parents[1]
EXCERPT = Path(rsi_emulator.__file__).parent / "data" / "kr_c4_rsi3_capture_excerpt.xml.txt"
FULL = REPO.parent / "shared" / "data" / "rsi" / "kr_c4_rsi3_capture.xml.txt"
OURS = ("AIPos", "ASPos", "Delay")  # the elements of the capture the emulator also sends
_OTHER = re.compile(r"<(?!(?:AIPos|ASPos|Delay|IPOC)\b)(\w+)\b[^>]*?(?:/>|>[^<]*</\1>)")


def capture_lines(path: Path) -> list[str]:
    return path.read_text().splitlines()


def without_foreign_elements(line: str) -> str:
    """The real datagram with the elements the emulator does not send removed."""
    return _OTHER.sub("", line)


def blocks(lines: list[str]) -> list[list[str]]:
    """Split into runs of consecutive IPOCs (the excerpt is a few contiguous blocks)."""
    out: list[list[str]] = []
    prev = None
    for line in lines:
        ipoc = parse_rob(line).ipoc
        if prev is None or ipoc != prev + 4:
            out.append([])
        out[-1].append(line)
        prev = ipoc
    return out


#: The excerpt always; the full capture as well when the shared data directory is there (no skip).
SOURCES = [pytest.param(EXCERPT, id="excerpt")] + ([pytest.param(FULL, id="full")] if FULL.exists() else [])


def test_excerpt_is_a_faithful_sample():
    lines = capture_lines(EXCERPT)
    assert 200 <= len(lines) <= 400
    assert sum('<Delay D="0"/>' not in l for l in lines) == 11  # every late cycle of the capture
    assert all("  C17=" in l for l in lines)  # the real double space is kept
    if FULL.exists():
        assert set(lines) <= set(capture_lines(FULL))


@pytest.mark.parametrize("path", SOURCES)
def test_parser_reads_every_real_datagram(path):
    lines = capture_lines(path)
    if path == FULL:
        assert len(lines) == 6523
    for line in lines:
        pkt = parse_rob(line)
        assert pkt.type == "KUKA"
        assert pkt.aipos is not None and pkt.aspos is not None and pkt.delay is not None and pkt.ipoc > 0
        assert set(pkt.extra) == {"Tech", "DiL", "Digout", "Source1"}
        assert len(pkt.extra["Tech"]) == 10  # C11..C110, across the double space
        order = element_order(line)
        assert order[-1] == "IPOC"
        assert [e for e in order if e in OURS] == list(OURS)


@pytest.mark.parametrize("path", SOURCES)
def test_formatter_reproduces_real_layout(path):
    """Formatting the parsed values gives the real bytes (minus elements we do not send)."""
    fmt = RobFormatter(precision=1, elements=OURS)
    for line in capture_lines(path):
        assert fmt.format(parse_rob(line)) == (without_foreign_elements(line) + "\n").encode()


def test_default_layout_is_consistent_with_the_real_order():
    """Our default elements appear in the order the real controller uses (RIst/RSol first,
    then AIPos, ASPos, Delay, IPOC last), with the same attribute formatting."""
    ctrl = Controller(EmulatorConfig(ipoc_start=762192))
    data = ctrl.tick().data.decode()
    real = capture_lines(EXCERPT)[0]
    order = element_order(data)
    assert order == ["RIst", "RSol", "AIPos", "ASPos", "Delay", "IPOC"]
    assert [e for e in element_order(real) if e in order] == order[2:]
    for tag in ("AIPos", "ASPos"):
        ours = re.search(rf"<{tag} [^>]*/>", data).group(0)
        theirs = re.search(rf"<{tag} [^>]*/>", real).group(0)
        assert re.sub(r'"[^"]*"', '""', ours) == re.sub(r'"[^"]*"', '""', theirs)


@pytest.mark.parametrize("path", SOURCES)
def test_replayed_exchange_reproduces_the_capture(path):
    """Drive the controller with the replies that reproduce the captured motion (no reply where
    the capture shows a late cycle): IPOC, Delay and ASPos of every datagram, and AIPos wherever
    the motion was not interrupted by a late cycle, come out byte-identical."""
    checked = 0
    for block in blocks(capture_lines(path)):
        pkts = [parse_rob(l) for l in block]
        start = pkts[0].aspos
        # the capture is quantised to 0.1°: no acc/jerk watchdog; speed limits apply to blocks
        # that start at rest (a block starting mid-motion begins with a jump from the start)
        at_rest = pkts[0].aipos == pkts[0].aspos
        cfg = EmulatorConfig(
            precision=1,
            send_elements=OURS,
            start_deg=start,
            ipoc_start=pkts[0].ipoc,
            servo_lag_s=0.0,
            acc_watchdog_rad_s2=None,
            jerk_watchdog_rad_s3=None,
            speed_factor=1.01 if at_rest else 1e6,
        )
        ctrl = Controller(cfg)
        recent_late = 99
        for k, (line, pkt) in enumerate(zip(block, pkts)):
            tick = ctrl.tick()
            expected = (without_foreign_elements(line) + "\n").encode()
            recent_late = 0 if pkt.delay else recent_late + 1
            if k >= 2 and recent_late > 2:  # AIPos is ours to reproduce: compare all bytes
                assert tick.data == expected, f"line {k} of block at IPOC {pkts[0].ipoc}"
                checked += 1
            else:  # the real servo kept moving through the late cycle: all but AIPos
                ours = parse_rob(tick.data)
                assert (ours.ipoc, ours.delay, ours.aspos) == (pkt.ipoc, pkt.delay, pkt.aspos)
            ctrl.sent(tick.ipoc)
            nxt = k + 1
            if nxt < len(pkts) and pkts[nxt].delay == 0:  # the real sensor answered on time
                target = pkts[min(k + 2, len(pkts) - 1)].aipos
                ak = " ".join(f'A{i + 1}="{t - s:.6f}"' for i, (t, s) in enumerate(zip(target, start)))
                assert (
                    ctrl.receive(f'<Sen Type="ImFree"><AK {ak}/><IPOC>{tick.ipoc}</IPOC></Sen>'.encode()) == "on-time"
                )
        assert ctrl.stop_reason is None
    assert checked > 0.9 * len(capture_lines(path)) - 3 * len(blocks(capture_lines(path)))
