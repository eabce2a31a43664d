"""The 4 ms reply path: an asyncio datagram endpoint answering every ``<Rob>`` packet at once.

``datagram_received`` does only this: parse the packet (IPOC, AIPos, Delay), take the next
precomputed sample from the :class:`~layla_daemon.stream.CommandStream`, format the ``<Sen>``
reply with the packet's IPOC, ``sendto`` the robot's source address, and note the tick in the
recorder. Everything else
— planning, ruckig, SQLite, Zenoh, the Kalman filter — happens elsewhere on the loop, between
packets, or in worker threads.
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Callable

import numpy as np

from .records import TickRecorder
from layla_kuka.rsi import RobPacket, RsiParseError, parse_rob
from .stream import CommandStream

log = logging.getLogger("layla.rsi")

_DEG = np.pi / 180.0


class RsiEndpoint(asyncio.DatagramProtocol):
    """The external-system side of RSI. Create with :meth:`open`."""

    def __init__(
        self,
        cycle_ms: int = 4,
        on_connect: Callable[[object, tuple], None] | None = None,
        timeout_packets: int = 100,
        robot_host: str | None = "127.0.0.1",
        robot_port: int = 0,
        on_impostor: Callable[[tuple, str], None] | None = None,
        rejoin_after_held: int = 2,
    ):
        """``robot_host``/``robot_port``: the only source address accepted as the robot (None /
        0: any); packets from elsewhere are counted (``foreign``) and reported once per sender
        through ``on_impostor`` (called on the loop: keep it short)."""
        self.cycle_ms = cycle_ms
        self.robot_host = robot_host
        self.robot_port = robot_port
        self.on_impostor = on_impostor
        #: this many cycles in a row without a reply the robot took: it stands still; restarting
        #: at full speed would be a velocity step, so the stream holds until a rejoin is spliced
        self.rejoin_after_held = rejoin_after_held
        self._impostors: set[tuple] = set()
        #: no packet for this long (s): the robot's RSI has stopped (its Timeout, plus margin)
        self.silence_s = (timeout_packets + 25) * cycle_ms / 1000.0
        self.cycle_ns = cycle_ms * 1_000_000
        self.on_connect = on_connect
        self.transport: asyncio.DatagramTransport | None = None
        self.stream: CommandStream | None = None
        self.recorder = TickRecorder()
        self.robot_addr: tuple | None = None
        # counters (read by the status task)
        self.packets = 0
        self.malformed = 0
        self.foreign = 0
        self.late = 0
        #: cycles the robot counted late (from its Delay and the IPOC gaps): lateness as the robot saw it
        self.robot_late = 0
        #: packets not newer than the last one (duplicated or reordered): answered by nothing
        self.stale = 0
        self.ipoc_gaps = 0
        self.resent = 0
        self.last_ipoc: int | None = None
        self.last_rx = 0.0
        #: the robot's Delay in its last packet: how many cycles in a row it has held
        self.last_delay = 0
        self.max_delay = 0
        self.first_packet: RobPacket | None = None
        #: the robot's digital inputs in its last packet (``RobPacket.inputs``; None: no <Di>)
        self.inputs: tuple[tuple[str, int], ...] | None = None
        self.lat_window = np.zeros(2048, np.int64)  # ring of recent latencies, ns
        self.lat_i = 0
        #: futures resolved right after the next reply is sent (:meth:`next_reply`)
        self._after_reply: list[asyncio.Future] = []

    @classmethod
    async def open(cls, host: str, port: int, **kw) -> "RsiEndpoint":
        loop = asyncio.get_running_loop()
        _, proto = await loop.create_datagram_endpoint(lambda: cls(**kw), local_addr=(host, port))
        return proto

    def connection_made(self, transport) -> None:
        self.transport = transport

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()

    @property
    def connected(self) -> bool:
        """Packets arrive. Silence longer than the robot's own RSI timeout means RSI stopped."""
        return self.packets > 0 and (time.monotonic() - self.last_rx) < self.silence_s

    # --- the reply path -------------------------------------------------------------------------
    def datagram_received(self, data: bytes, addr) -> None:
        t_rx = time.perf_counter_ns()
        try:
            pkt = parse_rob(data)
        except RsiParseError as e:
            self.malformed += 1
            if self.malformed <= 5:
                log.warning("ignored malformed packet from %s: %s", addr, e)
            return
        if (
            (self.robot_host is not None and addr[0] != self.robot_host)
            or (self.robot_port and addr[1] != self.robot_port)
            or (self.robot_addr is not None and addr != self.robot_addr)
        ):
            self._foreign(addr)
            return
        stream = self.stream
        ipoc = pkt.ipoc
        if stream is None:  # the first packet: the service sets up the stream from it
            if self.robot_addr is None and self.on_connect is not None:
                self.robot_addr = addr
                self.first_packet = pkt
                self.last_ipoc = None
                self.on_connect(pkt, addr)
                stream = self.stream
            if stream is None:
                return
        elif self.last_ipoc is not None and ipoc <= self.last_ipoc:
            self.stale += 1  # a duplicate or a reordered packet: never advances the stream
            return
        self.inputs = pkt.inputs
        d = pkt.delay or 0
        if self.last_ipoc is not None:
            # ``d`` is the robot's count of late cycles in a row up to this one: the cycles it
            # held. Since our last packet, ``g`` cycles ago, only our reply to that packet was at
            # stake, and the robot took it unless all ``g`` cycles were late (a packet of its that
            # never reached us — lost, or not sent by a late controller — makes the next cycle
            # late, so d >= g - 1). Counting from d itself, not from its rises, keeps the count
            # right across such gaps.
            g = (ipoc - self.last_ipoc) // self.cycle_ms
            self.robot_late += min(d, g)
            if d >= g and stream.resend():
                self.resent += 1
            if d >= self.rejoin_after_held and stream.current.n > 1 and not stream.idle():
                stream.freeze()
        msg, seg, i = stream.datagram(ipoc)
        self.transport.sendto(msg, addr)
        t_tx = time.perf_counter_ns()
        lat = t_tx - t_rx
        # --- bookkeeping (after the reply is out) ---
        if self.last_ipoc is not None and ipoc - self.last_ipoc != self.cycle_ms:
            self.ipoc_gaps += 1
        self.last_ipoc = ipoc
        self.packets += 1
        self.last_rx = time.monotonic()
        self.last_delay = d
        if d > self.max_delay:
            self.max_delay = d
        if lat > self.cycle_ns:
            self.late += 1
        self.lat_window[self.lat_i & 2047] = lat
        self.lat_i += 1
        act = pkt.aipos
        self.recorder.add(ipoc, act, seg.q[i], seg.phase[i], seg.id, i, seg.s[i], lat, d, seg.laser[i])
        if self._after_reply:
            waiters, self._after_reply = self._after_reply, []
            for f in waiters:
                if not f.done():
                    f.set_result(None)

    def next_reply(self) -> asyncio.Future:
        """A future resolved right after the next reply has been sent: work awaiting it starts
        with the whole cycle before the next packet ahead of it, so a few milliseconds of work
        on the loop (an abort's stop, the estimator) never hold a reply back."""
        fut = asyncio.get_running_loop().create_future()
        self._after_reply.append(fut)
        return fut

    def _foreign(self, addr) -> None:
        self.foreign += 1
        if addr not in self._impostors and len(self._impostors) < 64:
            self._impostors.add(addr)
            why = (
                f"not the configured robot address {self.robot_host or 'any'}"
                f"{':' + str(self.robot_port) if self.robot_port else ''}"
                if self.robot_addr is None
                else f"the robot is {self.robot_addr[0]}:{self.robot_addr[1]}"
            )
            log.warning("ignored RSI packets from %s:%s (%s)", addr[0], addr[1], why)
            if self.on_impostor is not None:
                self.on_impostor(addr, why)

    def error_received(self, exc) -> None:  # ICMP port unreachable etc.
        log.debug("RSI socket error: %s", exc)

    # --- figures ---------------------------------------------------------------------------------
    def latency_percentiles(self) -> tuple[float, float, float]:
        """p50, p99, max of the recent reply latencies, µs."""
        n = min(self.lat_i, len(self.lat_window))
        if n == 0:
            return 0.0, 0.0, 0.0
        w = self.lat_window[:n] / 1e3
        p50, p99 = np.percentile(w, [50, 99])
        return float(p50), float(p99), float(w.max())

    def actual_rad(self) -> np.ndarray:
        n = self.recorder.n
        return np.radians(self.recorder.act[n - 1]) if n else np.zeros(6)
