"""Seeded, reproducible fault injection for the RSI emulator.

:class:`FaultConfig` says which faults to inject; :class:`FaultInjector` draws the random
decisions. Every kind of fault has its own random stream derived from ``seed`` and the fault's
name, so the same seed gives the same pattern (e.g. the same outgoing packets dropped) and
switching one fault on does not change the pattern of another.

Network faults act in the UDP loop (:mod:`rsi_emulator.runner`): dropping, duplicating,
reordering and delaying datagrams. Robot faults act in the controller
(:mod:`rsi_emulator.controller`): an emergency stop at a given time and a sudden stall.
Times are seconds since RSI started (tick index × cycle time, so they are deterministic).
"""

from __future__ import annotations

import random
from typing import Literal

import msgspec

StallKind = Literal["axes", "link", "replies"]


class FaultConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Faults to inject (all off by default).

    Probabilities are per datagram, in [0, 1]; delays in milliseconds; times in seconds since
    the first packet.
    """

    seed: int = 0
    """Seed of all fault random streams."""
    drop_out: float = 0.0
    """Probability that an outgoing ``<Rob>`` datagram is lost (the robot still expects a reply)."""
    drop_in: float = 0.0
    """Probability that an incoming reply is lost before the robot sees it."""
    duplicate_out: float = 0.0
    """Probability that an outgoing datagram is sent twice."""
    duplicate_in: float = 0.0
    """Probability that an incoming reply is delivered twice."""
    reorder_out: float = 0.0
    """Probability that an outgoing datagram is held back and sent right after the next one."""
    out_jitter_ms: float = 0.0
    """Outgoing datagrams leave up to this much later than the tick (uniform), ms."""
    in_latency_ms: float = 0.0
    """Fixed extra delivery delay of incoming replies, ms."""
    in_jitter_ms: float = 0.0
    """Random extra delivery delay of incoming replies, uniform in [0, this], ms."""
    estop_at_s: float | None = None
    """Emergency stop at this time: RSI stops with an error."""
    stall_at_s: float | None = None
    """A sudden stall starts at this time."""
    stall_for_s: float | None = None
    """Duration of the stall, s (None: until the end)."""
    stall_after_laser_s: float | None = None
    """Instead of ``stall_at_s``: the stall starts this long after the sensor first commands
    laser power (a ``<Laser>`` above 0), i.e. this far into the first deposit whatever came
    before it (planning, transfers, held cycles)."""
    stall_at_laser_off: bool = False
    """Instead of ``stall_at_s``: a 'replies' stall that starts with the first reply turning the
    laser off (``<Laser>`` 0) after one had commanded power — the first sample after a deposit,
    e.g. the first of a stop spliced into it: that reply is lost, and the robot holds the last
    deposit command."""
    stall_kind: StallKind = "axes"
    """'axes': the axes stop following the command (AIPos freezes, as if blocked);
    'link': the network goes silent (nothing is sent or received); 'replies': the sensor's
    replies stop reaching the robot (it holds, counting late cycles, and goes on after)."""

    def __post_init__(self) -> None:
        for name in ("drop_out", "drop_in", "duplicate_out", "duplicate_in", "reorder_out"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"faults.{name} must be a probability in [0, 1], got {p}")
        for name in ("out_jitter_ms", "in_latency_ms", "in_jitter_ms"):
            if getattr(self, name) < 0:
                raise ValueError(f"faults.{name} must be >= 0")
        if self.stall_for_s is not None and self.stall_for_s < 0:
            raise ValueError("faults.stall_for_s must be >= 0")
        if self.stall_kind not in ("axes", "link", "replies"):
            raise ValueError(f"faults.stall_kind must be 'axes', 'link' or 'replies', got {self.stall_kind!r}")
        if self.stall_after_laser_s is not None:
            if self.stall_at_s is not None:
                raise ValueError("faults: give stall_at_s or stall_after_laser_s, not both")
            if self.stall_after_laser_s < 0:
                raise ValueError("faults.stall_after_laser_s must be >= 0")
        if self.stall_at_laser_off:
            if self.stall_at_s is not None or self.stall_after_laser_s is not None:
                raise ValueError("faults: give one of stall_at_s, stall_after_laser_s, stall_at_laser_off")
            if self.stall_kind != "replies":
                raise ValueError("faults.stall_at_laser_off is for a 'replies' stall")

    @property
    def any_network(self) -> bool:
        """True when a network fault (in the UDP loop) is configured."""
        return bool(
            self.drop_out
            or self.drop_in
            or self.duplicate_out
            or self.duplicate_in
            or self.reorder_out
            or self.out_jitter_ms
            or self.in_latency_ms
            or self.in_jitter_ms
            or (self.stall_at_s is not None and self.stall_kind in ("link", "replies"))
            or (self.stall_after_laser_s is not None and self.stall_kind in ("link", "replies"))
            or self.stall_at_laser_off
        )


class FaultInjector:
    """Random decisions for one run of the emulator, reproducible from ``config.seed``."""

    def __init__(self, config: FaultConfig) -> None:
        self.config = config
        #: when the sensor first commanded laser power, s since start (None: not yet)
        self.laser_on_at: float | None = None
        #: when a reply first turned the laser off after power, s since start (``stall_at_laser_off``)
        self.laser_off_at: float | None = None
        self._laser_seen = False
        seed = config.seed
        # string seeds are hashed with SHA-512 by random.Random: stable across runs and hosts
        self._rng = {
            name: random.Random(f"{seed}:{name}")
            for name in (
                "drop_out",
                "drop_in",
                "duplicate_out",
                "duplicate_in",
                "reorder_out",
                "out_jitter",
                "in_jitter",
            )
        }

    def _chance(self, name: str) -> bool:
        p = getattr(self.config, name)
        return p > 0.0 and self._rng[name].random() < p

    # --- network faults (runner) -------------------------------------------------------
    def drop_outgoing(self) -> bool:
        """Whether to lose this outgoing datagram."""
        return self._chance("drop_out")

    def duplicate_outgoing(self) -> bool:
        """Whether to send this outgoing datagram twice."""
        return self._chance("duplicate_out")

    def reorder_outgoing(self) -> bool:
        """Whether to hold this outgoing datagram back until after the next one."""
        return self._chance("reorder_out")

    def out_delay_ns(self) -> int:
        """Extra delay before sending this datagram, ns."""
        j = self.config.out_jitter_ms
        return int(self._rng["out_jitter"].uniform(0.0, j) * 1e6) if j > 0 else 0

    def drop_incoming(self) -> bool:
        """Whether to lose this incoming datagram."""
        return self._chance("drop_in")

    def duplicate_incoming(self) -> bool:
        """Whether to deliver this incoming datagram twice."""
        return self._chance("duplicate_in")

    def in_delay_ns(self) -> int:
        """Delivery delay of this incoming datagram, ns."""
        c = self.config
        d = c.in_latency_ms
        if c.in_jitter_ms > 0:
            d += self._rng["in_jitter"].uniform(0.0, c.in_jitter_ms)
        return int(d * 1e6)

    # --- time-based faults ----------------------------------------------------------------
    def estop(self, t_s: float) -> bool:
        """Whether the emergency stop has been pressed at time ``t_s`` (s since start)."""
        at = self.config.estop_at_s
        return at is not None and t_s >= at - 1e-9

    def laser_on(self, t_s: float) -> None:
        """The sensor commanded laser power at time ``t_s`` (s since start): the first call
        places a stall given as ``stall_after_laser_s``."""
        if self.laser_on_at is None:
            self.laser_on_at = t_s

    def reply_laser(self, t_s: float, laser: float | None) -> None:
        """A reply commanding laser power ``laser`` (None: no ``<Laser>``) came in at time ``t_s``
        (s since start), before any fault acts on it: the first one turning the laser off after
        power places a stall given as ``stall_at_laser_off``."""
        if laser is not None and laser > 0.0:
            self._laser_seen = True
        elif self._laser_seen and self.laser_off_at is None:
            self.laser_off_at = t_s

    def stalled(self, t_s: float, kind: StallKind) -> bool:
        """Whether a stall of ``kind`` is in effect at time ``t_s`` (s since start)."""
        c = self.config
        at = c.stall_at_s
        if c.stall_after_laser_s is not None:
            at = None if self.laser_on_at is None else self.laser_on_at + c.stall_after_laser_s
        elif c.stall_at_laser_off:
            at = self.laser_off_at
        if at is None or c.stall_kind != kind or t_s < at - 1e-9:
            return False
        return c.stall_for_s is None or t_s < at + c.stall_for_s - 1e-9
