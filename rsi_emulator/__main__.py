"""Command line: ``rsi-emulator`` / ``python -m rsi_emulator``.

Runs the emulated KR C4 until RSI stops (sensor ``<Stop>1</Stop>``: exit 0; an error stop such
as a timeout or a limit: exit 1), ``--duration`` elapses (exit 0) or Ctrl-C / SIGTERM (exit 0).
Prints one status line per second.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time

from .config import AXES, CLOCKS, SEND_ELEMENTS, TIMEOUT_MODES, EmulatorConfig
from .faults import FaultConfig

EXAMPLES = """\
examples:
  rsi-emulator                                  # the reference cell's robot: -> 127.0.0.1:49152, 4 ms, at home
  rsi-emulator --cell cell.toml                 # the robot the daemon of this cell expects
  rsi-emulator --sensor 192.168.1.10:49152 --log run.csv
  rsi-emulator --cycle 12 --no-holdon --timeout 10
  rsi-emulator --drop-in 0.01 --in-jitter 3 --seed 7      # a bad network, reproducibly
  rsi-emulator --estop-at 5                               # emergency stop after 5 s
  rsi-emulator --rsi-config krl/layla_rsi_ethernet.xml    # configured like the real controller
  rsi-emulator --clock stretch --log run.csv              # deterministic on a busy host
  rsi-emulator --timeout-mode cumulative --timeout 10     # Timeout counts every late cycle

defaults: options given > --rsi-config files > the cell file (--cell, $LAYLA_CELL, ./cell.toml, /etc/layla/cell.toml; default the reference cell) > built-in.
The tick log (--log) and the status file are described in rsi_emulator/README.md.

exit status: 0 RSI ended cleanly (Stop flag, --duration, Ctrl-C), 1 RSI error stop, 2 usage error
"""


def _hostport(text: str, default_host: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = "", text
    try:
        p = int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}") from None
    if not 0 <= p <= 65535:
        raise argparse.ArgumentTypeError(f"port {p} out of range")
    return (host or default_host, p)


def _probability(text: str) -> float:
    v = float(text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"probability must be in [0, 1], got {text}")
    return v


def _off_or_float(text: str) -> float | None:
    v = float(text)
    return None if v <= 0 else v


def build_parser() -> argparse.ArgumentParser:
    d = EmulatorConfig()
    p = argparse.ArgumentParser(
        prog="rsi-emulator",
        description="Hardware-free KUKA KR C4 running RSI in absolute joint-correction mode. The robot is "
        "the UDP client: every cycle it sends <Rob> (AIPos/ASPos in deg, RIst/RSol in mm/deg, "
        "Delay, IPOC) to the external system and expects <Sen Type=..><AK A1..A6 (total "
        "correction, deg)/><IPOC>..</IPOC></Sen> back before the next tick.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    g = p.add_argument_group("cell")
    g.add_argument(
        "--cell",
        metavar="CELL.toml",
        default=None,
        help="take the sensor address, cycle, Timeout, sensor type, start pose (robot.home_deg) and "
        "AXISCORR window from this LayLa cell file, as the daemon and 'layla krl export' do "
        "(default: $LAYLA_CELL, else ./cell.toml, else /etc/layla/cell.toml, else the reference cell)",
    )
    g = p.add_argument_group("RSI configuration files (as on the controller)")
    g.add_argument(
        "--rsi-config",
        metavar="FILE.xml",
        default=None,
        help="configure from this RSI Ethernet configuration (layla krl export writes it): sensor "
        "address, sensor type, SEND elements, HOLDON; Timeout, Precision and the AXISCORR window "
        "from the RSI context next to it. Options given explicitly override the files",
    )
    g.add_argument(
        "--rsi-context",
        metavar="FILE",
        default=None,
        help="the RSI context (.rsix or .rsi.xml) to use with --rsi-config (default: the one in the "
        "same directory whose ETHERNET object reads FILE.xml)",
    )
    g = p.add_argument_group("RSI / network")
    g.add_argument(
        "--sensor",
        metavar="HOST:PORT",
        type=lambda s: _hostport(s, "127.0.0.1"),
        default=(d.sensor_host, d.sensor_port),
        help=f"external system address (default {d.sensor_host}:{d.sensor_port})",
    )
    g.add_argument(
        "--bind",
        metavar="HOST:PORT",
        type=lambda s: _hostport(s, "0.0.0.0"),
        default=(d.bind_host, d.bind_port),
        help="robot socket address (default 0.0.0.0:0, ephemeral)",
    )
    g.add_argument("--sensor-type", default=d.sensor_type, help="Type replies must carry (default %(default)s)")
    g.add_argument("--cycle", type=int, choices=(4, 12), default=d.cycle_ms, help="cycle, ms (default %(default)s)")
    g.add_argument(
        "--timeout",
        type=int,
        default=d.timeout,
        metavar="N",
        help="stop with an error after N late cycles (default: the cell's rsi.timeout_packets)",
    )
    g.add_argument(
        "--timeout-mode",
        choices=TIMEOUT_MODES,
        default=d.timeout_mode,
        help="consecutive: N late cycles in a row (Delay reaches N); cumulative: N late cycles since "
        "RSI_ON (default %(default)s; docs/bringup.md says how to tell which the controller does)",
    )
    g.add_argument(
        "--clock",
        choices=CLOCKS,
        default=d.clock,
        help="wall: real time, a tick the host wakes the emulator too late for is skipped (a host "
        "overrun, reported apart); stretch: a late host stretches emulated time, every tick is "
        "sent and IPOC always steps one cycle (deterministic tests; default %(default)s)",
    )
    g.add_argument(
        "--di",
        metavar="NAME=VALUE",
        action="append",
        default=None,
        help="value of a <Di NAME=..> input (repeat); --rsi-config sends the inputs it declares (0)",
    )
    g.add_argument(
        "--holdon",
        action=argparse.BooleanOptionalAction,
        default=d.holdon,
        help="on a late cycle keep the last correction; --no-holdon: fall back to zero (default on)",
    )
    g.add_argument("--ipoc", type=int, default=None, metavar="MS", help="IPOC of the first packet (default arbitrary)")
    g.add_argument(
        "--precision",
        type=int,
        default=d.precision,
        metavar="N",
        help="decimals of positions; feedback is quantised by it (default %(default)s)",
    )
    g.add_argument(
        "--elements",
        default=",".join(d.send_elements),
        metavar="LIST",
        help=f"<Rob> elements in order, from {','.join(SEND_ELEMENTS)} (default all)",
    )
    g.add_argument(
        "--accept-foreign",
        action="store_true",
        help="accept replies from any address (default: only from the sensor address)",
    )
    g = p.add_argument_group("AXISCORR")
    g.add_argument(
        "--axiscorr",
        type=float,
        default=None,
        metavar="DEG",
        help="correction window ±DEG on every axis (default: the cell's, as 'layla krl export' writes it)",
    )
    g.add_argument("--axiscorr-lower", type=float, nargs=6, default=None, metavar=AXES, help="lower bounds, deg")
    g.add_argument("--axiscorr-upper", type=float, nargs=6, default=None, metavar=AXES, help="upper bounds, deg")
    g.add_argument(
        "--axiscorr-monitor",
        action=argparse.BooleanOptionalAction,
        default=d.axiscorr_monitor,
        help="stop with an error when a correction leaves the window (--no-...: only clamp)",
    )
    g = p.add_argument_group("robot")
    g.add_argument("--robot", default=d.robot, help="robot model (default %(default)s)")
    g.add_argument(
        "--start",
        type=float,
        nargs=6,
        default=list(d.start_deg),
        metavar=AXES,
        help="axis position when RSI starts, deg (default: the cell's robot.home_deg)",
    )
    g.add_argument(
        "--servo-lag",
        type=float,
        default=d.servo_lag_s,
        metavar="S",
        help="servo lag time constant, s, on top of one cycle of delay (default %(default)s)",
    )
    g.add_argument("--noise", type=float, default=d.noise_deg, metavar="DEG", help="encoder noise sigma, deg")
    g.add_argument("--seed", type=int, default=d.seed, help="seed of noise, IPOC start and faults")
    g.add_argument(
        "--speed-factor",
        type=float,
        default=d.speed_factor,
        help="speed limit = published vel_max x this (default %(default)s)",
    )
    g.add_argument(
        "--acc-watchdog",
        type=_off_or_float,
        default=d.acc_watchdog_rad_s2,
        metavar="RAD_S2",
        help="commanded acceleration limit, rad/s^2, 0 = off (default %(default)s)",
    )
    g.add_argument(
        "--jerk-watchdog",
        type=_off_or_float,
        default=d.jerk_watchdog_rad_s3,
        metavar="RAD_S3",
        help="commanded jerk limit, rad/s^3, 0 = off (default %(default)s)",
    )
    g.add_argument(
        "--watchdog-cycles",
        type=int,
        choices=(1, 2, 3),
        default=d.watchdog_cycles,
        help="finite-difference baseline of the acceleration/jerk watchdogs, cycles (default %(default)s)",
    )
    g.add_argument(
        "--watchdog-window",
        type=float,
        default=d.watchdog_window_s,
        metavar="S",
        help="finite-difference baseline of the speed monitor, s (default %(default)s)",
    )
    g = p.add_argument_group("fault injection (seeded by --seed)")
    g.add_argument("--drop-out", type=_probability, default=0.0, metavar="P", help="lose outgoing datagrams")
    g.add_argument("--drop-in", type=_probability, default=0.0, metavar="P", help="lose incoming replies")
    g.add_argument("--duplicate-out", type=_probability, default=0.0, metavar="P", help="send datagrams twice")
    g.add_argument("--duplicate-in", type=_probability, default=0.0, metavar="P", help="deliver replies twice")
    g.add_argument(
        "--reorder",
        type=_probability,
        default=0.0,
        metavar="P",
        help="hold a datagram back and send it after the next one",
    )
    g.add_argument("--out-jitter", type=float, default=0.0, metavar="MS", help="random extra send delay, ms")
    g.add_argument("--in-latency", type=float, default=0.0, metavar="MS", help="fixed reply delivery delay, ms")
    g.add_argument("--in-jitter", type=float, default=0.0, metavar="MS", help="random reply delivery delay, ms")
    g.add_argument("--estop-at", type=float, default=None, metavar="S", help="emergency stop at this time, s")
    g.add_argument("--stall-at", type=float, default=None, metavar="S", help="sudden stall at this time, s")
    g.add_argument("--stall-for", type=float, default=None, metavar="S", help="stall duration, s (default: forever)")
    g.add_argument(
        "--stall-after-laser",
        type=float,
        default=None,
        metavar="S",
        help="instead of --stall-at: a stall this long after the sensor first commands "
        "laser power (this far into the first deposit, however long what came before took), s",
    )
    g.add_argument(
        "--stall-at-laser-off",
        action="store_true",
        help="instead of --stall-at: a replies stall from the first reply turning the laser off after "
        "a deposit commanded power (that reply is lost: the robot holds the last deposit command; "
        "with --stall-kind replies)",
    )
    g.add_argument(
        "--stall-kind",
        choices=("axes", "link", "replies"),
        default="axes",
        help="axes: AIPos freezes; link: the network goes silent; replies: the sensor's replies "
        "are lost (the robot holds) (default %(default)s)",
    )
    g = p.add_argument_group("output / run")
    g.add_argument(
        "--log",
        metavar="FILE.csv",
        default=None,
        help="one row per tick: IPOC, commanded and actual joints (deg), Delay, late flag, what became "
        "of the reply (on-time/late/missing), held, cause of a late cycle, host overrun, latency, "
        "the command as received (columns: rsi_emulator/README.md)",
    )
    g.add_argument(
        "--status-file",
        metavar="FILE",
        default="auto",
        help="JSON status (state, stop reason, counters) every second and at the end; 'auto': where "
        "the daemon looks for it (layla_kuka.rsi_stop.emulator_status_path), 'none': off",
    )
    g.add_argument("--duration", type=float, default=None, metavar="S", help="stop after this many seconds")
    g.add_argument("--quiet", "-q", action="store_true", help="no status line every second")
    g.add_argument(
        "--rt",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="try SCHED_FIFO priority for the RSI thread (needs CAP_SYS_NICE; default on)",
    )
    return p


def config_from_args(a: argparse.Namespace) -> EmulatorConfig:
    """The :class:`EmulatorConfig` the command line alone describes (no files)."""
    return EmulatorConfig(**_args_fields(a))


def _args_fields(a: argparse.Namespace) -> dict:
    lo = a.axiscorr_lower or (
        [-a.axiscorr] * 6 if a.axiscorr is not None else list(EmulatorConfig().axiscorr_lower_deg)
    )
    hi = a.axiscorr_upper or ([a.axiscorr] * 6 if a.axiscorr is not None else list(EmulatorConfig().axiscorr_upper_deg))
    faults = FaultConfig(
        seed=a.seed,
        drop_out=a.drop_out,
        drop_in=a.drop_in,
        duplicate_out=a.duplicate_out,
        duplicate_in=a.duplicate_in,
        reorder_out=a.reorder,
        out_jitter_ms=a.out_jitter,
        in_latency_ms=a.in_latency,
        in_jitter_ms=a.in_jitter,
        estop_at_s=a.estop_at,
        stall_at_s=a.stall_at,
        stall_for_s=a.stall_for,
        stall_after_laser_s=a.stall_after_laser,
        stall_at_laser_off=a.stall_at_laser_off,
        stall_kind=a.stall_kind,
    )
    return dict(
        sensor_host=a.sensor[0],
        sensor_port=a.sensor[1],
        bind_host=a.bind[0],
        bind_port=a.bind[1],
        sensor_type=a.sensor_type,
        accept_foreign=a.accept_foreign,
        cycle_ms=a.cycle,
        timeout=a.timeout,
        holdon=a.holdon,
        ipoc_start=a.ipoc,
        precision=a.precision,
        send_elements=tuple(e.strip() for e in a.elements.split(",") if e.strip()),
        axiscorr_lower_deg=tuple(lo),
        axiscorr_upper_deg=tuple(hi),
        axiscorr_monitor=a.axiscorr_monitor,
        robot=a.robot,
        start_deg=tuple(a.start),
        servo_lag_s=a.servo_lag,
        noise_deg=a.noise,
        seed=a.seed,
        speed_factor=a.speed_factor,
        acc_watchdog_rad_s2=a.acc_watchdog,
        jerk_watchdog_rad_s3=a.jerk_watchdog,
        watchdog_window_s=a.watchdog_window,
        watchdog_cycles=a.watchdog_cycles,
        faults=faults,
        log_csv=a.log,
        timeout_mode=a.timeout_mode,
        clock=a.clock,
        inputs=_inputs(a.di),
        status_file=None if a.status_file == "none" else a.status_file,
    )


def _inputs(items: list[str] | None) -> tuple[tuple[str, str, str], ...]:
    out = []
    for it in items or ():
        name, sep, value = it.partition("=")
        if not sep:
            raise ValueError(f"--di {it!r}: expected NAME=VALUE")
        out.append(("Di", name.strip(), value.strip()))
    return tuple(out)


#: Options whose value --cell / --rsi-config take from the files unless given on the command line.
_FROM_RSI_CONFIG = {
    "sensor": ("sensor_host", "sensor_port"),
    "sensor_type": ("sensor_type",),
    "start": ("start_deg",),
    "cycle": ("cycle_ms",),
    "robot": ("robot",),
    "di": ("inputs",),
    "timeout": ("timeout",),
    "holdon": ("holdon",),
    "precision": ("precision",),
    "elements": ("send_elements",),
    "axiscorr": ("axiscorr_lower_deg", "axiscorr_upper_deg"),
    "axiscorr_lower": ("axiscorr_lower_deg",),
    "axiscorr_upper": ("axiscorr_upper_deg",),
    "axiscorr_monitor": ("axiscorr_monitor",),
}


def explicit_options(argv: list[str] | None) -> set[str]:
    """Destinations of the options given on the command line (not defaults)."""
    p = build_parser()
    for action in p._actions:
        action.default = argparse.SUPPRESS
    return set(vars(p.parse_args(argv)))


def config_with_rsi_files(a: argparse.Namespace, argv: list[str] | None) -> tuple[EmulatorConfig, list[str]]:
    """The configuration: the command line; where no option was given, --rsi-config's values,
    then the cell's (--cell, else $LAYLA_CELL, ./cell.toml, /etc/layla/cell.toml, else the reference cell)."""
    from layla_planner.cell import ConfigError, locate_cell

    from .config import cell_fields, rsi_config_fields

    args = _args_fields(a)
    try:
        cell, src = locate_cell(a.cell)
        fields = cell_fields(cell)
    except (ConfigError, OSError) as e:
        raise ValueError(f"--cell: {e}") from None
    notes: list[str] = [f"cell {cell.name!r}: {src.describe()}"]
    if a.rsi_config is not None:
        more, more_notes = rsi_config_fields(a.rsi_config, a.rsi_context if a.rsi_context is not None else "auto")
        fields.update(more)
        notes += more_notes
    given = explicit_options(argv)
    keep = {f for opt, fs in _FROM_RSI_CONFIG.items() if opt in given for f in fs}
    args.update({k: v for k, v in fields.items() if k not in keep})
    return EmulatorConfig(**args), notes


def _sigterm(signum, frame):
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    """Run the emulator from the command line; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.rsi_context is not None and args.rsi_config is None:
        parser.error("--rsi-context needs --rsi-config")
    try:
        cfg, notes = config_with_rsi_files(args, argv)
    except (ValueError, TypeError) as e:
        parser.error(str(e))
    for n in notes:
        print(f"rsi-emulator: note: {n}", flush=True)
    from .runner import HOST_LATE_NS, Emulator

    emu = Emulator(cfg, realtime=args.rt)
    if args.rt:
        # this thread too (below the loop's priority): a normal-priority thread holding the GIL
        # while the OS runs other work would stall the real-time loop thread waiting for it
        try:
            import os

            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        except (AttributeError, PermissionError, OSError):
            pass
    old_term = signal.signal(signal.SIGTERM, _sigterm)
    try:
        emu.start()
    except (OSError, ValueError) as e:
        signal.signal(signal.SIGTERM, old_term)
        print(f"rsi-emulator: cannot start: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        emu.stop(message="interrupted")
        signal.signal(signal.SIGTERM, old_term)
        return 0
    host, port = emu.address
    print(
        f"rsi-emulator: robot {host}:{port} -> sensor {cfg.sensor_host}:{cfg.sensor_port}, "
        f"{cfg.cycle_ms} ms, Type {cfg.sensor_type}, Timeout {cfg.timeout}"
        f"{' (cumulative)' if cfg.timeout_mode == 'cumulative' else ''}, clock {cfg.clock}, "
        f"AXISCORR {' '.join(f'{lo:g}..{hi:g}' for lo, hi in zip(cfg.axiscorr_lower_deg, cfg.axiscorr_upper_deg))}, "
        f"HOLDON {'on' if cfg.holdon else 'off'}, start {' '.join(f'{v:g}' for v in cfg.start_deg)} deg"
        + (f", {emu.thread_notes}" if emu.thread_notes else ""),
        flush=True,
    )
    t0 = time.monotonic()
    next_status = t0 + 1.0
    rejected = 0
    try:
        while True:
            now = time.monotonic()
            wait = next_status - now
            if args.duration is not None:
                wait = min(wait, t0 + args.duration - now)
            if emu.wait(max(0.0, wait)):
                break
            now = time.monotonic()
            if args.duration is not None and now >= t0 + args.duration:
                emu.stop(message=f"--duration {args.duration:g} s elapsed")
                break
            if now >= next_status:
                c = emu.counters()
                if not args.quiet:
                    print(emu.status_line(), flush=True)
                if c.rejected > rejected:  # say why, whatever --quiet: a mismatch must not time out silently
                    print(
                        f"rsi-emulator: {c.rejected - rejected} repl{'y' if c.rejected - rejected == 1 else 'ies'} "
                        f"rejected in the last second, latest: {c.last_reject}",
                        flush=True,
                    )
                    rejected = c.rejected
                next_status += 1.0
    except KeyboardInterrupt:
        emu.stop(message="interrupted")
    finally:
        emu.stop()
        signal.signal(signal.SIGTERM, old_term)
    reason = emu.stop_reason
    j = emu.jitter()
    c = emu.counters()
    print(emu.status_line(), flush=True)
    print(
        f"rsi-emulator: {c.ticks} cycles, {c.on_time} on-time replies, {c.late_cycles} late cycles "
        f"(max Delay {c.max_delay}), {c.rejected} rejected; send jitter p50 {j.p50_us:.0f} us, "
        f"p99 {j.p99_us:.0f} us, max {j.max_us:.0f} us",
        flush=True,
    )
    print(
        f"rsi-emulator: late cycles by cause: sensor {c.late_sensor}, host {c.late_host}, injected faults "
        f"{c.late_fault}; host overruns {c.host_late} (ticks taken > {HOST_LATE_NS / 1e6:g} ms late"
        f"{f', {c.overruns} skipped' if c.overruns else ''}), {c.held} cycles held",
        flush=True,
    )
    if c.rejected:
        print(f"rsi-emulator: latest rejected reply: {c.last_reject}", flush=True)
    if reason is not None and reason.error:
        why = ""
        if reason.code == "timeout" and c.rejected and c.last_reject:
            why = f" -- the replies arrived but were rejected: {c.last_reject}"
        print(f"rsi-emulator: RSI stopped with an error: {reason.message}{why}", file=sys.stderr, flush=True)
        return 1
    print(f"rsi-emulator: RSI stopped: {reason.message if reason else 'not started'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
