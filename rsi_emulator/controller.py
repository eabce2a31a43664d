"""The emulated robot: an RSI state machine stepped one cycle at a time (no sockets, no clock).

One RSI cycle, as the real KR C4 runs it in absolute joint-correction mode (``AXISCORR``):

1. :meth:`Controller.tick` — the start of cycle *k*. The reply received during cycle *k−1*
   (if any was on time) gives the total correction; a missing one is a *late* cycle: ``Delay``
   counts up (HOLDON keeps the last correction, without HOLDON it falls back to zero) and RSI
   stops with an error when ``Delay`` reaches ``timeout``. The correction is clamped to the
   AXISCORR window (the monitor stops RSI when it leaves it), the commanded position
   ``start + correction`` is checked (software limits, axis speed, acceleration and jerk
   watchdog) and the ``<Rob>`` datagram of cycle *k* is formatted. A stop (error, or
   ``<Stop>1</Stop>`` in the reply) ends RSI: no datagram is sent from then on.
2. :meth:`Controller.sent` — the datagram of cycle *k* is out; replies must now carry its IPOC.
3. :meth:`Controller.receive` — each datagram that arrives during cycle *k*: the first valid
   reply with the current IPOC is *on time*; others are ignored and counted.
4. :meth:`Controller.advance` — the servo moves one cycle towards the command of cycle *k*
   (called after sending; also done implicitly by the next :meth:`tick`). The actual position
   reported in cycle *k+1* is therefore the response to the command of cycle *k*: a correction
   answering packet *n* shows in ``AIPos`` of packet *n+2* (exactly, with ``servo_lag_s=0``).

Positions in degrees (KUKA axis values); ``ASPos``/``RSol`` are the robot's own setpoint
without the RSI correction (constant: the program stands still while RSI corrects it, as in a
real capture); ``AIPos``/``RIst`` are the actual (servo) position, quantised, with optional
encoder noise; ``RIst``/``RSol`` are the flange pose (mm, KUKA A/B/C deg) from the robot model.

The monitors (all on the commanded position, finite differences over ``watchdog_window_s``):

* software limit switches: the model's ``lower``/``upper``;
* axis speed: the model's published ``vel_max`` × ``speed_factor``;
* "command gear torque" watchdog: commanded acceleration > ``acc_watchdog_rad_s2`` or
  jerk > ``jerk_watchdog_rad_s3`` (defaults 50 rad/s² and 5000 rad/s³ over 12 ms: a trajectory
  planned at 2 rad/s² / 20 rad/s³ never trips, a 1° step in one cycle gives ≈120 rad/s² and
  ≈10⁴ rad/s³, a single late reply while moving at up to ≈0.7 rad/s with HOLDON does not trip).
"""

from __future__ import annotations

import math
import random
from collections import deque
from typing import NamedTuple, Sequence

import msgspec
import numpy as np

from .config import AXES, EmulatorConfig
from .faults import FaultInjector
from .protocol import RobFormatter, SenError, SenPacket, SenTypeError, parse_sen, render_inputs

# Verdicts of Controller.receive()
ON_TIME = "on-time"
DUPLICATE = "duplicate"
STALE = "stale"
WRONG_IPOC = "wrong-ipoc"
MALFORMED = "malformed"
WRONG_TYPE = "wrong-type"
AFTER_STOP = "after-stop"


class StopReason(msgspec.Struct, frozen=True, kw_only=True):
    """Why RSI ended.

    Attributes:
        code: 'stop-flag', 'user', 'timeout', 'axiscorr', 'position-limit', 'speed-limit',
            'acceleration', 'jerk', 'estop' or 'internal'.
        error: True for an error stop (the real controller would show a fault).
        message: human-readable message naming axis, value and limit where there is one.
        ipoc: IPOC of the cycle in which RSI stopped.
        tick: index of that cycle (0 = first packet).
        axis: 'A1'..'A6' for axis-specific stops.
        value, limit: offending value and its limit (units as in the message).
    """

    code: str
    error: bool
    message: str
    ipoc: int = 0
    tick: int = 0
    axis: str | None = None
    value: float | None = None
    limit: float | None = None


class Counters(msgspec.Struct, kw_only=True):
    """Event counters of one run (datagrams, cycles)."""

    ticks: int = 0
    """Cycles run (including one in which RSI stopped)."""
    on_time: int = 0
    """Replies accepted (right IPOC, before the next tick)."""
    late_cycles: int = 0
    """Cycles without an on-time reply."""
    max_delay: int = 0
    """Largest Delay D reached."""
    stale: int = 0
    """Valid replies carrying the IPOC of an older packet (arrived too late), ignored."""
    wrong_ipoc: int = 0
    """Valid replies with an IPOC the robot never sent (or not yet), ignored."""
    duplicates: int = 0
    """Further valid replies to a packet already answered, ignored."""
    malformed: int = 0
    """Replies that are not a usable ``<Sen>`` (bad XML, wrong root, missing AK/IPOC...), ignored."""
    wrong_type: int = 0
    """Replies whose Type is not the configured sensor type, ignored."""
    clamped: int = 0
    """Cycles in which the correction was clamped to the AXISCORR window."""
    rx_datagrams: int = 0
    """Datagrams received by the socket (before fault injection)."""
    rx_foreign: int = 0
    """Datagrams from an address other than the sensor's, ignored."""
    rx_dropped: int = 0
    """Incoming datagrams lost by fault injection."""
    tx_packets: int = 0
    """Datagrams sent (duplicates included)."""
    tx_dropped: int = 0
    """Outgoing datagrams lost by fault injection (or a link stall)."""
    tx_duplicated: int = 0
    tx_reordered: int = 0
    overruns: int = 0
    """Ticks skipped because the emulator woke more than half a cycle late (``clock='wall'``)."""
    host_late: int = 0
    """Ticks the emulator's own thread took more than ``HOST_LATE_NS`` after their deadline
    (host overruns, not the sensor's doing; with ``clock='stretch'`` they stretched time)."""
    late_host: int = 0
    """Late cycles caused by the host: the packet they answer was skipped or sent more than
    half a cycle late by the emulator itself."""
    late_fault: int = 0
    """Late cycles caused by injected faults (the packet or its reply dropped or delayed)."""
    held: int = 0
    """Cycles the robot held its last correction (HOLDON, late cycle)."""
    last_reject: str = ""
    """Why the latest ignored datagram was ignored."""

    @property
    def late_sensor(self) -> int:
        """Late cycles that are the external system's (neither the host's nor injected faults)."""
        return self.late_cycles - self.late_host - self.late_fault

    @property
    def rejected(self) -> int:
        """All ignored replies."""
        return self.stale + self.wrong_ipoc + self.duplicates + self.malformed + self.wrong_type + self.rx_foreign


class Tick(NamedTuple):
    """One cycle's outcome.

    ``data`` is the datagram to send (None once RSI stopped); ``q_cmd`` the commanded axis
    position (start + correction) and ``q_act`` the actual position reported in this packet,
    deg; ``late``: no on-time reply to the previous packet; ``held``: the robot kept its last
    correction (HOLDON) because of that; ``rx``: start + AK of the on-time reply as received
    (before the AXISCORR clamp), deg, None when there was none.
    """

    k: int
    ipoc: int
    t_s: float
    data: bytes | None
    delay: int
    late: bool
    q_cmd: tuple[float, ...]
    q_act: tuple[float, ...]
    stop: StopReason | None
    held: bool = False
    rx: tuple[float, ...] | None = None


class Controller:
    """The robot side of RSI, deterministic: same config and inputs → same outputs.

    Args:
        config: emulator configuration.
        robot: robot model (default ``load_robot(config.robot)``).
    """

    def __init__(self, config: EmulatorConfig, robot=None) -> None:
        from layla_planner.kinematics import fk
        from layla_planner.robot import load_robot
        from layla_planner.transforms import kuka_abc_from_matrix

        self.config = config
        self.robot = robot if robot is not None else load_robot(config.robot)
        self._fk = fk
        self._abc = kuka_abc_from_matrix
        self.faults = FaultInjector(config.faults)
        self.dt = config.dt
        self.fmt = RobFormatter(config.precision, config.send_elements, inputs=config.inputs)
        #: current values of the further SEND elements, (element, attribute) → value (set_inputs)
        self._input_values = {(el, at): v for el, at, v in config.inputs}
        self.counters = Counters()
        self.stop_reason: StopReason | None = None

        # hot-path state is plain Python floats (6 axes): cheaper than numpy for six values
        self.start: tuple[float, ...] = tuple(float(v) for v in config.start_deg)
        # software limits, deg (rounded: the published limits are whole degrees, not -119.99999999999999)
        self.lower: tuple[float, ...] = tuple(round(v, 9) for v in np.degrees(self.robot.lower).tolist())
        self.upper: tuple[float, ...] = tuple(round(v, 9) for v in np.degrees(self.robot.upper).tolist())
        for i, ax in enumerate(AXES):
            if not self.lower[i] <= self.start[i] <= self.upper[i]:
                raise ValueError(
                    f"start position {ax}={self.start[i]}° is outside the software limits "
                    f"[{self.lower[i]:.1f}, {self.upper[i]:.1f}]°"
                )
        self.corr_lo: tuple[float, ...] = tuple(float(v) for v in config.axiscorr_lower_deg)
        self.corr_hi: tuple[float, ...] = tuple(float(v) for v in config.axiscorr_upper_deg)
        #: axis speed limits, deg/s
        self.speed_limit: tuple[float, ...] = tuple((np.degrees(self.robot.vel_max) * config.speed_factor).tolist())
        self._acc_lim = float(np.degrees(config.acc_watchdog_rad_s2)) if config.acc_watchdog_rad_s2 else None  # deg/s²
        self._jerk_lim = float(np.degrees(config.jerk_watchdog_rad_s3)) if config.jerk_watchdog_rad_s3 else None
        self._n = max(1, round(config.watchdog_window_s / self.dt))  # speed monitor baseline, cycles
        self._nw = config.watchdog_cycles  # acceleration / jerk baseline, cycles
        # every commanded position (speed monitor: the axes' real motion, holds included)
        self._hist_all: deque[tuple[float, ...]] = deque([self.start] * (self._n + 1), maxlen=self._n + 1)
        # commands as the sensor sent them (acceleration / jerk watchdog): a cycle the robot held
        # (HOLDON) is not in it, so they judge the stream the external system sent, not the
        # controller's own hold
        H = 3 * self._nw + 1
        self._hist: deque[tuple[float, ...]] = deque([self.start] * H, maxlen=H)
        # held cycles in a row: from the second on the axes stand still, and what the sensor
        # sends next must start from that rest (a restart at full speed is a velocity step)
        self._held_run = 0
        lag = config.servo_lag_s
        self._alpha = 1.0 if lag <= 0 else float(1.0 - np.exp(-self.dt / lag))

        self.cycle_ms = config.cycle_ms
        if config.ipoc_start is not None:
            self.ipoc = int(config.ipoc_start)
        else:
            self.ipoc = (
                random.Random(f"{config.seed}:ipoc").randrange(100_000, 1_000_000_000) // self.cycle_ms * self.cycle_ms
            )
        self.ipoc0 = self.ipoc
        self.k = 0
        self.delay = 0
        self.corr: tuple[float, ...] = (0.0,) * 6
        self.q_cmd: tuple[float, ...] = self.start
        self.q_act: tuple[float, ...] = self.start
        self._noise = random.Random(f"{config.seed}:noise") if config.noise_deg > 0 else None
        self._awaiting: int | None = None
        self.last_rx_ipoc: int | None = None
        """IPOC of the latest well-formed reply :meth:`receive` classified."""
        self._answered = False
        self._reply: SenPacket | None = None
        self._need_advance = False

        self._rendered: dict[str, str] = {"ASPos": self.fmt.axes("ASPos", self.start), **self.fmt.inputs}
        if "RSol" in self.fmt.elements:
            self._rendered["RSol"] = self.fmt.cart("RSol", self.flange_pose(self.start))
        self._rist_cache: tuple[tuple[float, ...], str] | None = None
        self._render_feedback()

    # ------------------------------------------------------------------ helpers

    def set_inputs(self, inputs: Sequence[tuple[str, str, str]]) -> None:
        """Change the values of further SEND elements (``("Di", "LaserReady", "0")``, the others
        of the element keep theirs); the next packet carries them. Only configured inputs."""
        values = self._input_values
        unknown = [f"{el}.{at}" for el, at, _ in inputs if (el, at) not in values]
        if unknown:
            raise ValueError(f"inputs {unknown} are not among the configured SEND elements {sorted(values)}")
        values.update({(el, at): v for el, at, v in inputs})
        rendered = render_inputs([(el, at, v) for (el, at), v in values.items()])
        self.fmt.inputs.update(rendered)
        self._rendered.update(rendered)  # one dict update: the loop thread sees old or new

    def flange_pose(self, q_deg) -> tuple[float, ...]:
        """Flange pose X, Y, Z (mm), A, B, C (deg) for axis values ``q_deg`` (deg)."""
        T = self._fk(self.robot, np.radians(np.asarray(q_deg, float)))
        abc = np.degrees(self._abc(T[:3, :3]))
        return (*(T[:3, 3] * 1000.0).tolist(), *abc.tolist())

    def _render_feedback(self) -> None:
        q = self.q_act
        if self._noise is not None:
            s, g = self.config.noise_deg, self._noise.gauss
            q = tuple(v + g(0.0, s) for v in q)
        quant = tuple(self.fmt.quantise(v) for v in q)
        self.aipos = quant
        self._rendered["AIPos"] = self.fmt.axes("AIPos", quant)
        if "RIst" in self.fmt.elements:
            if self._rist_cache is None or self._rist_cache[0] != quant:
                self._rist_cache = (quant, self.fmt.cart("RIst", self.flange_pose(q)))
            self._rendered["RIst"] = self._rist_cache[1]

    @property
    def awaiting_ipoc(self) -> int | None:
        """IPOC replies must carry now (that of the latest packet sent)."""
        return self._awaiting

    @property
    def t_s(self) -> float:
        """Time of the next tick since the first one, s."""
        return self.k * self.dt

    # ------------------------------------------------------------------ cycle
    def receive(self, data: bytes) -> str:
        """Classify one incoming datagram (from the sensor address) and keep it if on time.

        Returns one of the verdict strings ``on-time``, ``duplicate``, ``stale``, ``wrong-ipoc``,
        ``malformed``, ``wrong-type``, ``after-stop``.
        """
        c = self.counters
        if self.stop_reason is not None:
            return AFTER_STOP
        try:
            sen = parse_sen(data, self.config.sensor_type)
        except SenTypeError as e:
            c.wrong_type += 1
            c.last_reject = f"wrong type: {e}"
            return WRONG_TYPE
        except SenError as e:
            c.malformed += 1
            c.last_reject = f"malformed: {e}"
            return MALFORMED
        self.last_rx_ipoc = sen.ipoc
        aw = self._awaiting
        if aw is not None and sen.ipoc == aw:
            if self._answered:
                c.duplicates += 1
                c.last_reject = f"duplicate reply to IPOC {aw}"
                return DUPLICATE
            self._answered = True
            self._reply = sen
            c.on_time += 1
            if sen.laser and sen.laser > 0.0:
                self.faults.laser_on(self.k * self.dt)
            return ON_TIME
        if aw is not None and self.ipoc0 <= sen.ipoc < aw and (aw - sen.ipoc) % self.cycle_ms == 0:
            c.stale += 1
            c.last_reject = f"late reply: IPOC {sen.ipoc} is {(aw - sen.ipoc) // self.cycle_ms} cycle(s) old"
            return STALE
        c.wrong_ipoc += 1
        c.last_reject = f"IPOC {sen.ipoc} was never sent (latest {aw})"
        return WRONG_IPOC

    def sent(self, ipoc: int) -> None:
        """The datagram with ``ipoc`` went out (or was meant to): replies must now carry it."""
        self._awaiting = ipoc
        self._answered = False

    def tick(self) -> Tick:
        """Run the start of the next cycle (see module doc); returns its :class:`Tick`."""
        if self.stop_reason is not None:
            raise RuntimeError(f"RSI has stopped: {self.stop_reason.message}")
        if self._need_advance:
            self.advance()
        cfg = self.config
        c = self.counters
        k, ipoc = self.k, self.ipoc
        t = k * self.dt
        reply, self._reply = self._reply, None
        late = k > 0 and reply is None
        c.ticks += 1
        if late:
            self.delay += 1
            c.late_cycles += 1
            if self.delay > c.max_delay:
                c.max_delay = self.delay
        else:
            self.delay = 0
        count = self.delay if cfg.timeout_mode == "consecutive" else c.late_cycles
        held = False
        rx: tuple[float, ...] | None = None
        q_act = self.q_act
        stop: StopReason | None = None
        if self.faults.estop(t):
            stop = StopReason(
                code="estop",
                error=True,
                ipoc=ipoc,
                tick=k,
                message=f"Emergency stop (injected at {cfg.faults.estop_at_s:.3f} s)",
            )
        elif count >= cfg.timeout:
            what = "consecutive" if cfg.timeout_mode == "consecutive" else "(cumulative)"
            stop = StopReason(
                code="timeout",
                error=True,
                ipoc=ipoc,
                tick=k,
                value=count,
                limit=cfg.timeout,
                message=f"RSI timeout: {count} {what} cycles without an on-time reply (Timeout {cfg.timeout})",
            )
        else:
            target: tuple[float, ...]
            if reply is not None:
                target = reply.ak
                st = self.start
                rx = tuple(st[i] + target[i] for i in range(6))
            elif cfg.holdon:
                target = self.corr
                held = k > 0
                c.held += held
            else:
                target = (0.0,) * 6
            lo, hi = self.corr_lo, self.corr_hi
            corr = tuple(lo[i] if x < lo[i] else hi[i] if x > hi[i] else x for i, x in enumerate(target))
            if corr != target:
                c.clamped += 1
                if cfg.axiscorr_monitor:
                    i = max(range(6), key=lambda i: abs(corr[i] - target[i]))
                    x = target[i]
                    lim = hi[i] if x > hi[i] else lo[i]
                    stop = StopReason(
                        code="axiscorr",
                        error=True,
                        ipoc=ipoc,
                        tick=k,
                        axis=AXES[i],
                        value=x,
                        limit=lim,
                        message=f"AXISCORR monitor: {AXES[i]} correction {x:.4f}° outside [{lo[i]:.4f}, {hi[i]:.4f}]°",
                    )
            self.corr = corr
            st = self.start
            self.q_cmd = tuple(st[i] + corr[i] for i in range(6))
            if stop is None:
                stop = self._monitor(self.q_cmd, ipoc, k, held)
            if stop is None and reply is not None and reply.stop:
                stop = StopReason(
                    code="stop-flag",
                    error=False,
                    ipoc=ipoc,
                    tick=k,
                    message=f"RSI ended by the sensor (<Stop>1</Stop> answering IPOC {reply.ipoc})",
                )
        data = None if stop is not None else self.fmt.join(self._rendered, self.delay, ipoc)
        self.k += 1
        self.ipoc += self.cycle_ms
        if stop is not None:
            self.stop_reason = stop
        else:
            self._need_advance = True
        return Tick(k, ipoc, t, data, self.delay, late, self.q_cmd, q_act, stop, held, rx)

    def advance(self) -> None:
        """Move the servo one cycle towards the latest command and render the feedback of the
        next packet (no-op if already done for this cycle)."""
        if not self._need_advance:
            return
        self._need_advance = False
        if not self.faults.stalled(self.k * self.dt, "axes"):
            a, qa = self._alpha, self.q_act
            self.q_act = tuple(x + a * (u - x) for x, u in zip(qa, self.q_cmd))
        self._render_feedback()

    def stop(self, code: str = "user", message: str = "stopped by the user", error: bool = False) -> StopReason:
        """End RSI from outside (e.g. the user); returns the (first) stop reason."""
        if self.stop_reason is None:
            self.stop_reason = StopReason(code=code, error=error, message=message, ipoc=self.ipoc, tick=self.k)
        return self.stop_reason

    # ------------------------------------------------------------------ monitors
    def _monitor(self, q: tuple[float, ...], ipoc: int, k: int, held: bool = False) -> StopReason | None:
        """Limit monitors on the commanded position ``q`` (deg); None if all is well.

        ``held``: the robot held its last correction this cycle (HOLDON): ``q`` is the previous
        command again, checked against the software limits; a single held cycle is not added to
        the history of the acceleration / jerk monitors (they judge the commands the sensor sent,
        which a resend continues smoothly), but from the second held cycle in a row on the axes
        stand still and the history records that rest: the sensor must restart from it."""
        h = self._hist
        lower, upper = self.lower, self.upper
        for i in range(6):
            if q[i] > upper[i] or q[i] < lower[i]:
                hi = q[i] > upper[i]
                lim = upper[i] if hi else lower[i]
                return StopReason(
                    code="position-limit",
                    error=True,
                    ipoc=ipoc,
                    tick=k,
                    axis=AXES[i],
                    value=q[i],
                    limit=lim,
                    message=f"Software limit switch {'+' if hi else '-'}{AXES[i]}: commanded "
                    f"{q[i]:.4f}° beyond {lim:.4f}°",
                )
        ha = self._hist_all
        ha.append(q)
        self._held_run = self._held_run + 1 if held else 0
        if not held:
            h.append(q)
        elif self._held_run >= 2:  # standing still: what comes next is judged as a start from rest
            h.extend([q] * len(h))
        n = self._n
        span = n * self.dt
        q1 = ha[0]
        if q1 == q and h[0] == q and h[-2] == q and h[-1 - 2 * self._nw] == q:  # standing still
            return None
        vlim = self.speed_limit
        v = [abs(q[i] - q1[i]) / span for i in range(6)]
        i = max(range(6), key=lambda i: v[i] / vlim[i])
        if v[i] > vlim[i]:
            return StopReason(
                code="speed-limit",
                error=True,
                ipoc=ipoc,
                tick=k,
                axis=AXES[i],
                value=v[i],
                limit=vlim[i],
                message=f"{AXES[i]} commanded speed {v[i]:.2f} °/s exceeds the limit {vlim[i]:.2f} °/s",
            )
        if held:
            return None
        n = self._nw
        span = n * self.dt
        q1, q2, q3 = h[-1 - n], h[-1 - 2 * n], h[-1 - 3 * n]
        if self._acc_lim is not None:
            s2 = span * span
            a = [abs(q[i] - 2.0 * q1[i] + q2[i]) / s2 for i in range(6)]
            i = max(range(6), key=a.__getitem__)
            if a[i] > self._acc_lim:
                va, lim = math.radians(a[i]), self.config.acc_watchdog_rad_s2
                return StopReason(
                    code="acceleration",
                    error=True,
                    ipoc=ipoc,
                    tick=k,
                    axis=AXES[i],
                    value=va,
                    limit=lim,
                    message=f"{AXES[i]} command gear torque: commanded acceleration "
                    f"{va:.1f} rad/s² exceeds the watchdog limit {lim:.1f} rad/s²",
                )
        if self._jerk_lim is not None:
            s3 = span * span * span
            j = [abs(q[i] - 3.0 * q1[i] + 3.0 * q2[i] - q3[i]) / s3 for i in range(6)]
            i = max(range(6), key=j.__getitem__)
            if j[i] > self._jerk_lim:
                vj, lim = math.radians(j[i]), self.config.jerk_watchdog_rad_s3
                return StopReason(
                    code="jerk",
                    error=True,
                    ipoc=ipoc,
                    tick=k,
                    axis=AXES[i],
                    value=vj,
                    limit=lim,
                    message=f"{AXES[i]} command gear torque: commanded jerk "
                    f"{vj:.0f} rad/s³ exceeds the watchdog limit {lim:.0f} rad/s³",
                )
        return None
