"""Configuration of the emulated KR C4 / RSI, in one Struct.

Everything the emulator can be told lives in :class:`EmulatorConfig` (network, RSI objects,
servo, monitors, fault injection, logging), so that it can later be filled from the RSI
Ethernet XML configuration shipped for the real controller (``msgspec.convert(dict, EmulatorConfig)``
validates types; :meth:`EmulatorConfig.__post_init__` validates values) —
:meth:`EmulatorConfig.from_rsi_config` does that.

Units: joint values in degrees (KUKA axis values, as on the wire), times in seconds unless the
name says ``_ms``, watchdog limits in rad/s² and rad/s³ (the units the planner uses).
"""

from __future__ import annotations

import re

import msgspec

from layla_planner.robot import AXES

from .faults import FaultConfig


#: Elements the robot can send, in the order the real controller sends them (IPOC always last).
SEND_ELEMENTS = ("RIst", "RSol", "AIPos", "ASPos", "Delay")
#: How the RSI timeout counter counts late cycles (see ``EmulatorConfig.timeout_mode``).
TIMEOUT_MODES = ("consecutive", "cumulative")
#: Emulated clocks (see ``EmulatorConfig.clock``).
CLOCKS = ("wall", "stretch")

#: Acceleration each axis of the KR 210 R2700 extra reaches, rad/s²: the published axis speed
#: (``vel_max``) reached in an assumed 0.3 s ramp (see rsi_emulator/README.md, "Watchdogs").
RAMP_TIME_S = 0.3
#: The watchdog trips at this multiple of the axis's own acceleration / jerk capability.
WATCHDOG_MARGIN = 3.0
#: Default acceleration watchdog, rad/s²: 3 × A6's 3.82 rad/s / 0.3 s ≈ 38 rad/s², rounded.
ACC_WATCHDOG_RAD_S2 = 40.0
#: Default jerk watchdog, rad/s³: the acceleration ramp assumed to take ≥ 0.05 s (≈ 12 IPO
#: cycles), 3 × 12.7 rad/s² / 0.05 s ≈ 760 rad/s³, rounded.
JERK_WATCHDOG_RAD_S3 = 800.0


def _six(name: str, v: tuple[float, ...]) -> None:
    if len(v) != 6:
        raise ValueError(f"{name} needs 6 values (A1..A6), got {len(v)}")


class EmulatorConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The emulated controller's configuration (defaults: a KR C4 with RSI at 4 ms)."""

    # --- network (ETHERNET object) ---------------------------------------------------------
    sensor_host: str = "127.0.0.1"
    """External system ("sensor") address the robot sends to."""
    sensor_port: int = 49152
    """External system UDP port."""
    bind_host: str = "0.0.0.0"
    """Local address of the robot's socket."""
    bind_port: int = 0
    """Local port of the robot's socket (0: ephemeral, as the real robot's client socket)."""
    sensor_type: str = "ImFree"
    """The ``Type`` attribute replies must carry (``<Sen Type="ImFree">``)."""
    accept_foreign: bool = False
    """Accept replies from any source; by default only datagrams from the sensor address count
    (others are ignored and counted as ``rx_foreign``)."""
    cycle_ms: int = 4
    """RSI cycle: 4 ms (IPO_FAST) or 12 ms (IPO)."""
    timeout: int = 100
    """RSI stops with an error when this many late cycles were counted (``timeout_mode``)."""
    timeout_mode: str = "consecutive"
    """How the Timeout counter counts: 'consecutive' (``Delay``, reset by an on-time reply) or
    'cumulative' (every late cycle since RSI_ON). KUKA's documentation only says "a counter is
    incremented"; ``Delay`` in ``<Rob>`` is consecutive in both modes, as in the real capture."""
    clock: str = "wall"
    """'wall': ticks on the host's clock; a tick the emulator's thread wakes for more than half a
    cycle late is skipped (IPOC +2 cycles) and counted as a host overrun. 'stretch': a late host
    stretches emulated time instead — every tick is sent, IPOC always + one cycle, replies are
    judged against the moment the tick was actually taken (deterministic tests on a busy host)."""
    holdon: bool = True
    """HOLDON: on a late cycle keep the last correction (False: correction falls back to zero)."""
    ipoc_start: int | None = None
    """IPOC of the first packet, ms (None: an arbitrary value derived from ``seed``)."""
    send_elements: tuple[str, ...] = SEND_ELEMENTS
    """Elements of ``<Rob>`` in send order (subset of RIst, RSol, AIPos, ASPos, Delay); IPOC is
    always appended last."""
    precision: int = 4
    """Decimals printed for positions (4: 0.0001° resolution). Feedback is quantised by it."""
    inputs: tuple[tuple[str, str, str], ...] = ()
    """Further SEND elements the configuration declares on ETHERNET input channels, as
    (element, attribute, value) — ``("Di", "ToolReady", "0")`` → ``<Di ToolReady="0" …/>``
    (attributes of one element grouped, in order); attribute "" → ``<Tag>value</Tag>``. Sent
    after ``Delay``, before ``IPOC``."""
    status_file: str | None = None
    """Write the emulator's status (JSON: state, stop reason, counters) to this file every
    second and when RSI stops ("auto": :func:`layla_kuka.rsi_stop.emulator_status_path` of
    the sensor port, where the daemon looks for it)."""

    # --- AXISCORR object -----------------------------------------------------------------------
    axiscorr_lower_deg: tuple[float, ...] = (-90.0,) * 6
    """Lower bound of the total correction per axis, deg, relative to the RSI start position."""
    axiscorr_upper_deg: tuple[float, ...] = (90.0,) * 6
    """Upper bound of the total correction per axis, deg."""
    axiscorr_monitor: bool = True
    """Stop RSI with an error when a commanded correction leaves the window (False: clamp only)."""

    # --- robot ---------------------------------------------------------------------------------
    robot: str = "kr210_r2700_extra"
    """Robot model (``layla_planner.robot.load_robot`` name or URDF path)."""
    start_deg: tuple[float, ...] = (0.0, -90.0, 90.0, 0.0, 90.0, 0.0)
    """Axis position when RSI starts, deg."""
    servo_lag_s: float = 0.02
    """Time constant of the first-order lag of the axes behind the command, s (0: none; the
    one-cycle delay is always there)."""
    noise_deg: float = 0.0
    """Standard deviation of encoder noise added to AIPos/RIst, deg."""
    seed: int = 0
    """Seed of the encoder noise and of the arbitrary IPOC start."""

    # --- monitors -------------------------------------------------------------------------------
    speed_factor: float = 1.01
    """Axis speed limit = published ``vel_max`` × this (1 % margin for quantised commands)."""
    acc_watchdog_rad_s2: float | None = ACC_WATCHDOG_RAD_S2
    """Trip when the commanded acceleration (finite differences over ``watchdog_cycles``)
    exceeds this, rad/s² (None: off). See README "Watchdogs": 3× what the KR 210's fastest axis
    can do; a double step at laydown speed (≈v/dt) trips from 0.16 rad/s on."""
    jerk_watchdog_rad_s3: float | None = JERK_WATCHDOG_RAD_S3
    """Trip when the commanded jerk (over ``watchdog_cycles``) exceeds this, rad/s³ (None:
    off). A double step (2·v/dt² at 4 ms) trips from 0.0064 rad/s (0.37 °/s) on."""
    watchdog_cycles: int = 1
    """Baseline of the acceleration/jerk finite differences, cycles (1–3)."""
    watchdog_window_s: float = 0.012
    """Baseline of the finite differences of the speed monitor, s (rounded to whole cycles, at
    least one)."""

    # --- fault injection, logging -----------------------------------------------------------------
    faults: FaultConfig = FaultConfig()
    """Faults to inject (none by default)."""
    log_csv: str | None = None
    """Write one CSV row per tick to this file."""
    log_capacity: int = 200_000
    """Ticks kept in memory for :meth:`Emulator.log` (oldest dropped first)."""

    def __post_init__(self) -> None:
        if self.cycle_ms not in (4, 12):
            raise ValueError(f"cycle_ms must be 4 or 12, got {self.cycle_ms}")
        if self.timeout_mode not in TIMEOUT_MODES:
            raise ValueError(f"timeout_mode must be one of {TIMEOUT_MODES}, got {self.timeout_mode!r}")
        if self.clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {self.clock!r}")
        if not 1 <= self.watchdog_cycles <= 3:
            raise ValueError(f"watchdog_cycles must be 1..3, got {self.watchdog_cycles}")
        for el, at, v in self.inputs:
            if (
                not re.fullmatch(r"[A-Za-z_][\w]*", el)
                or (at and not re.fullmatch(r"[A-Za-z_][\w]*", at))
                or el in SEND_ELEMENTS
                or el == "IPOC"
                or not re.fullmatch(r"[-+\w.]*", v)
            ):
                raise ValueError(f"input element {el}.{at}={v!r}: not an XML name / plain value, or a standard element")
        if self.timeout < 1:
            raise ValueError(f"timeout must be >= 1 packet, got {self.timeout}")
        if not 0 <= self.precision <= 9:
            raise ValueError(f"precision must be 0..9 decimals, got {self.precision}")
        if not 0 <= self.sensor_port <= 65535 or not 0 <= self.bind_port <= 65535:
            raise ValueError("ports must be 0..65535")
        for name in ("start_deg", "axiscorr_lower_deg", "axiscorr_upper_deg"):
            _six(name, getattr(self, name))
        for ax, lo, hi in zip(AXES, self.axiscorr_lower_deg, self.axiscorr_upper_deg):
            if not lo <= 0.0 <= hi:
                raise ValueError(f"AXISCORR window of {ax} [{lo}, {hi}] must contain 0")
        bad = [e for e in self.send_elements if e not in SEND_ELEMENTS]
        if bad or len(set(self.send_elements)) != len(self.send_elements):
            raise ValueError(f"send_elements must be distinct names from {SEND_ELEMENTS}, got {self.send_elements}")
        if self.servo_lag_s < 0 or self.noise_deg < 0:
            raise ValueError("servo_lag_s and noise_deg must be >= 0")
        if self.speed_factor <= 0 or self.watchdog_window_s < 0:
            raise ValueError("speed_factor must be > 0 and watchdog_window_s >= 0")
        for name in ("acc_watchdog_rad_s2", "jerk_watchdog_rad_s3"):
            v = getattr(self, name)
            if v is not None and v <= 0:
                raise ValueError(f"{name} must be > 0 or None (off)")
        if self.faults.out_jitter_ms >= self.cycle_ms / 2:
            raise ValueError("faults.out_jitter_ms must be below half the cycle")
        if self.log_capacity < 0:
            raise ValueError("log_capacity must be >= 0")

    @property
    def dt(self) -> float:
        """Cycle time, s."""
        return self.cycle_ms / 1000.0

    @property
    def sensor(self) -> tuple[str, int]:
        """(host, port) of the external system."""
        return (self.sensor_host, self.sensor_port)

    def replace(self, **changes) -> "EmulatorConfig":
        """A copy with some fields changed (validated)."""
        return msgspec.structs.replace(self, **changes)

    @classmethod
    def from_rsi_config(cls, path, *, context="auto", **overrides) -> "EmulatorConfig":
        """The emulated controller configured from the RSI Ethernet configuration ``path`` that
        goes onto the real controller (``layla krl export`` writes it), and from the RSI
        context next to it (``context``: a path, ``"auto"`` = the ``.rsix``/``.rsi.xml`` in the
        same directory whose ETHERNET object reads ``path``, None = none); ``overrides`` are
        fields set on top (e.g. ``start_deg``, ``cycle_ms``, ``faults``).

        See :func:`rsi_config_fields` for what is taken from where. Raises ``ValueError``
        (``layla_kuka.rsi_config.RsiConfigError``) for a configuration the emulator cannot
        run as the controller would.
        """
        fields, _ = rsi_config_fields(path, context)
        fields.update(overrides)
        return cls(**fields)


#: The controller's overall correction limit when the context has no AXISCORRMON object, deg.
DEFAULT_AXISCORRMON_DEG = 6.0


def rsi_config_fields(path, context="auto") -> tuple[dict, list[str]]:
    """:class:`EmulatorConfig` fields from an RSI Ethernet configuration (and its context),
    plus notes on what the emulator does not reproduce.

    From the Ethernet configuration: ``sensor_host``/``sensor_port`` (IP_NUMBER/PORT — the
    robot sends there), ``sensor_type`` (SENTYPE), ``send_elements`` (the ``DEF_RIst``,
    ``DEF_RSol``, ``DEF_AIPos``, ``DEF_ASPos``, ``DEF_Delay`` SEND elements, in their order),
    ``holdon`` (the HOLDON of AK.A1..AK.A6, which must agree). From the context: ``timeout``,
    ``precision`` and the AXISCORR window (its limits, cut at the AXISCORRMON maximum — the
    controller's 6° default when there is no monitor); ``axiscorr_monitor`` stays on, so a
    correction outside the window is an error stop (the real AXISCORR only clamps within an
    AXISCORRMON that is wider: the emulator is stricter). The RSI cycle is not in these files
    (it is the KRL program's ``RSI_ON`` sensor mode): pass ``cycle_ms``.
    """
    from pathlib import Path

    from layla_kuka.rsi_config import (
        LASER_TAG,
        STOP_TAG,
        RsiConfigError,
        check_consistency,
        find_context,
        parse_context,
        parse_ethernet_config,
    )

    path = Path(path)
    eth = parse_ethernet_config(path)
    notes: list[str] = []
    if eth.onlysend:
        raise RsiConfigError(f"{path}: ONLYSEND is TRUE: the robot would expect no replies (LayLa needs FALSE)")
    ak = eth.ak()
    holdons = {bool(e.holdon) for e in ak}
    if len(holdons) != 1:
        raise RsiConfigError(
            f"{path}: HOLDON differs between AK.A1..AK.A6 "
            f"({', '.join(f'{e.tag}={int(bool(e.holdon))}' for e in ak)}); the emulator applies "
            f"one HOLDON to all axes"
        )
    send = []
    inputs = []
    for e in eth.send:
        name = e.element
        if e.internal and name in SEND_ELEMENTS:
            send.append(name)
        elif not e.internal and name not in SEND_ELEMENTS:
            inputs.append((name, e.attribute or "", "0"))  # an input channel (e.g. a DIGIN): sent, value 0
        else:
            notes.append(f"SEND element {e.tag} is not emulated (not sent)")
    for e in eth.receive:
        if e.element not in ("AK", STOP_TAG):
            notes.append(
                f"RECEIVE element {e.tag} is accepted but has no effect in the emulator"
                + (" (HOLDON not emulated)" if e.holdon else "")
            )
    stop = eth.receive_element(STOP_TAG)
    if stop is None:
        notes.append(
            "no Stop element: the real controller cannot be ended from outside; the emulator still ends "
            "on <Stop>1</Stop>"
        )
    elif stop.type != "BOOL":
        notes.append(f"Stop is {stop.type}, expected BOOL")
    if eth.receive_element(LASER_TAG) is None:
        notes.append("no Laser element: the laser set-point does not reach the robot")
    fields: dict = dict(
        sensor_host=eth.ip_number,
        sensor_port=eth.port,
        sensor_type=eth.sentype,
        holdon=holdons.pop(),
        send_elements=tuple(send),
        inputs=tuple(inputs),
    )
    ctx_path = find_context(path) if context == "auto" else (Path(context) if context is not None else None)
    if ctx_path is None:
        notes.append(
            f"no RSI context names {path.name}: Timeout, Precision and the AXISCORR window keep the emulator's defaults"
        )
        return fields, notes
    ctx = parse_context(ctx_path)
    for problem in check_consistency(eth, ctx, str(path)):
        notes.append(f"{ctx_path.name}: {problem}")
    fields.update(timeout=max(1, ctx.timeout), precision=ctx.precision)
    if ctx.axiscorr_lower is not None:
        mon = ctx.axiscorrmon_max
        if mon is None:
            mon = (DEFAULT_AXISCORRMON_DEG,) * 6
            notes.append(
                f"{ctx_path.name}: no AXISCORRMON object: the overall correction is limited to "
                f"±{DEFAULT_AXISCORRMON_DEG:g}°"
            )
        fields.update(
            axiscorr_lower_deg=tuple(max(lo, -m) for lo, m in zip(ctx.axiscorr_lower, mon)),
            axiscorr_upper_deg=tuple(min(hi, m) for hi, m in zip(ctx.axiscorr_upper, mon)),
            axiscorr_monitor=True,
        )
    else:
        notes.append(f"{ctx_path.name}: no AXISCORR object: corrections would move nothing")
    return fields, notes


def cell_fields(cell) -> dict:
    """:class:`EmulatorConfig` fields from a LayLa cell configuration
    (:class:`layla_planner.cell.CellConfig`), so that the emulated robot is the one the daemon
    expects: sends to ``rsi.listen_host``:``rsi.listen_port`` (127.0.0.1 for a wildcard),
    ``rsi.cycle_ms``, Timeout ``rsi.timeout_packets``, Type ``rsi.sensor_type``, starts RSI at
    ``robot.home_deg`` (where the exported KRL program runs RSI_ON) with the AXISCORR window of
    the export (``layla_kuka.krl_export.axiscorr_window``) and the cell's robot model."""
    from layla_kuka.krl_export import axiscorr_window

    rsi = cell.rsi
    lower, upper = axiscorr_window(cell)
    host = rsi.listen_host if rsi.listen_host not in ("", "0.0.0.0") else "127.0.0.1"
    return dict(
        sensor_host=host,
        sensor_port=rsi.listen_port,
        cycle_ms=rsi.cycle_ms,
        timeout=max(1, rsi.timeout_packets),
        sensor_type=rsi.sensor_type,
        start_deg=tuple(float(v) for v in cell.robot.home_deg),
        axiscorr_lower_deg=tuple(lower),
        axiscorr_upper_deg=tuple(upper),
        robot=cell.robot.model,
    )
