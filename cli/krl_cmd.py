"""``layla krl export`` and ``layla krl check``: the KR C4 controller files of a cell."""

from __future__ import annotations

import argparse

from layla_planner.robot import AXES

from .common import add_cell_option, output_path
from .main import USER_ERRORS

EXPORT_DESCRIPTION = """\
Write the files the KUKA controller needs to run LayLa, rendered from the cell configuration so
the robot and the daemon cannot disagree: the KRL program (<name>.src: PTP home, RSI_CREATE, the
AXISCORR window set at run time from the controller's $SOFTN_END/$SOFTP_END (stopping if they are
tighter than the cell's), RSI_ON(#ABSOLUTE, #IPO_FAST) - RSI 3: RSI_ON(#ABSOLUTE) -, RSI_MOVECORR
until the daemon's Stop flag, RSI_OFF, then the laser output to 0 and the Ethernet flag reset),
the RSI Ethernet configuration (<name>_ethernet.xml: our IP and port, sensor type, exchanged
elements) and the RSI context: RSI 4.x (KSS 8.5/8.6) <name>.rsix with its RsiObjects,
BlueprintCollections and Constructs; RSI 3.x (KSS 8.2-8.4) <name>.rsi.xml, <name>.rsi and
<name>.rsi.diagram (ETHERNET with Timeout, AXISCORR at the software limits relative to home,
AXISCORRMON, STOP, MAP2ANOUT for the laser, DIGIN), plus README.txt saying where each file goes.
Values from the cell: rsi.listen_host/listen_port/sensor_type/cycle_ms/timeout_packets/
axiscorr_deg, robot.home_deg and the robot model's axis limits.

The robot must reach the sensor address: a loopback address (the default rsi.listen_host
127.0.0.1) is an error unless --emulator says the files are for the RSI emulator."""

EXPORT_EPILOG = """\
examples:
  layla krl export --cell /etc/layla/cell.toml --out krl/      # rsi.listen_host = the RSI interface
  layla krl export --out krl-emu/ --emulator                    # loopback, for rsi-emulator --rsi-config
  layla krl export --cell cell.toml --out krl/ --sensor-ip 192.168.10.1 --laser-anout 2
  layla krl export --cell cell.toml --out krl3/ --rsi-version 3
  layla krl export --out krl/ --digital-input ToolReady=17 --digital-input LaserReady=18"""

CHECK_DESCRIPTION = """\
Check controller files. For a directory: the set against the reference structure of KUKA's
files (every file of the RSI 3 / RSI 4 set, the context's sections, every object's type id,
parameter names, ids and ranges and its wiring, the KRL program's RSI calls, $ANOUT written only
with RSI off, flags 1..999 and reset, the run-time correction window), then - as for a single
Ethernet configuration - the Ethernet configuration against the RSI context next to it (wiring,
channel numbers), and both against the cell (IP, port, sensor type, Timeout, AXISCORR window)
and against the reply the daemon builds. Use it on every export and on files copied back from
the controller after someone edited them in WorkVisual. Exit status 1 if anything disagrees."""


def _digital_input(text: str) -> tuple[str, int]:
    name, sep, index = text.partition("=")
    try:
        if not sep or not name:
            raise ValueError
        return name.strip(), int(index)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NAME=INDEX (e.g. ToolReady=17), got {text!r}") from None


def register(subparsers) -> None:
    USER_ERRORS.extend([("layla_kuka.rsi_config", "RsiConfigError"), ("layla_kuka.krl_export", "ExportError")])
    p = subparsers.add_parser(
        "krl",
        help="controller files (KRL program, RSI configuration) for a cell",
        description="KUKA controller-side files of a cell: 'export' writes them, 'check' compares files with the cell.",
    )
    sub = p.add_subparsers(title="commands", metavar="COMMAND", dest="krl_command")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    e = sub.add_parser(
        "export",
        help="write the KRL program and RSI files for the cell",
        description=EXPORT_DESCRIPTION,
        epilog=EXPORT_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_cell_option(e)
    e.add_argument("--out", required=True, metavar="DIR", help="directory to write the files into (created)")
    e.add_argument(
        "--sensor-ip",
        metavar="IP",
        help="the daemon's address on the RSI network (default: the cell's rsi.listen_host)",
    )
    e.add_argument(
        "--rsi-version",
        type=int,
        choices=(3, 4),
        default=4,
        help="4: RSI 4.x .rsix (KSS 8.5/8.6, default); 3: RSI 3.x .rsi.xml (KSS 8.2-8.4)",
    )
    e.add_argument(
        "--name", default="layla_rsi", help="base name of the files and the KRL program (default %(default)s)"
    )
    e.add_argument(
        "--laser-anout",
        type=int,
        default=1,
        metavar="N",
        help="$ANOUT index of the laser power set-point (default %(default)s)",
    )
    e.add_argument(
        "--no-laser",
        action="store_true",
        help="do not route the laser set-point to the analog output (first runs without the laser)",
    )
    e.add_argument(
        "--digital-input",
        type=_digital_input,
        action="append",
        metavar="NAME=INDEX",
        help="a digital input $IN[INDEX] sent to LayLa as <Di NAME=..> (repeat; default ToolReady=1 LaserReady=2)",
    )
    e.add_argument("--no-digital-inputs", action="store_true", help="send no digital inputs")
    e.add_argument(
        "--flag",
        type=int,
        default=1,
        metavar="N",
        help="$FLAG index set when the RSI link is interrupted (default %(default)s)",
    )
    e.add_argument(
        "--precision",
        type=int,
        default=4,
        metavar="N",
        help="decimals of the positions the robot sends (default %(default)s)",
    )
    e.add_argument(
        "--home-velocity",
        type=int,
        default=10,
        metavar="PCT",
        help="axis speed of the PTP moves to home, %% (default %(default)s)",
    )
    e.add_argument(
        "--emulator",
        action="store_true",
        help="files for the RSI emulator on this machine: allow a loopback sensor address",
    )
    e.add_argument("--force", action="store_true", help="overwrite existing files")
    e.set_defaults(func=run_export)

    c = sub.add_parser(
        "check",
        help="compare controller files with the cell configuration",
        description=CHECK_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    c.add_argument("path", metavar="DIR|FILE.xml", help="exported directory, or the Ethernet configuration file")
    add_cell_option(c)
    c.add_argument("--context", metavar="FILE", help="RSI context (.rsix/.rsi.xml; default: found next to the XML)")
    c.add_argument("--emulator", action="store_true", help="the files are for the RSI emulator: loopback is fine")
    c.set_defaults(func=run_check)


def run_export(args) -> int:
    from layla_kuka.krl_export import ExportOptions, export
    from layla_kuka.rsi_config import DEFAULT_DIGITAL_INPUTS
    from .common import load_cell_arg

    output_path(args.out, directory=True)  # the directory is made, not its parents
    cell = load_cell_arg(args)
    if args.no_digital_inputs:
        di: tuple = ()
    elif args.digital_input:
        di = tuple(args.digital_input)
    else:
        di = tuple(DEFAULT_DIGITAL_INPUTS.items())
    opt = ExportOptions(
        name=args.name,
        rsi_version=args.rsi_version,
        sensor_ip=args.sensor_ip,
        laser_anout=args.laser_anout,
        laser=not args.no_laser,
        digital_inputs=di,
        flag=args.flag,
        precision=args.precision,
        home_velocity=args.home_velocity,
        emulator=args.emulator,
    )
    r, paths = export(cell, args.out, opt, cell_source=args.cell, overwrite=args.force)
    e = r.ethernet
    print(f"wrote {len(paths)} files to {args.out}:")
    sensor = r"C:\KRC\ROBOTER\Config\User\Common\SensorInterface"
    dest = {
        ".src": r"KRC:\R1\Program",
        ".rsix": sensor,
        ".xml": sensor,
        ".rsi": sensor,
        ".rsi.diagram": sensor,
        ".txt": "(for you)",
    }
    for p in paths:
        where = next(v for k, v in dest.items() if p.name.endswith(k))
        print(f"  {p.name:<28} -> {where}")
    print(
        f'robot -> {e.ip_number}:{e.port} every {cell.rsi.cycle_ms} ms, replies <Sen Type="{e.sentype}">, '
        f"Timeout {cell.rsi.timeout_packets} late cycles"
    )
    print(
        "AXISCORR window around home, deg: "
        + "  ".join(f"{a} {lo:g}..{hi:g}" for a, lo, hi in zip(AXES, r.lower, r.upper))
    )
    if args.no_laser:
        print(
            "laser disabled: the robot ignores the daemon's laser set-point (export again without --no-laser "
            "to lay tows)"
        )
    for w in r.warnings:
        print(f"warning: {w}")
    return 0


def run_check(args) -> int:
    from pathlib import Path

    import numpy as np

    from layla_kuka.krl_export import axiscorr_window
    from layla_kuka.rsi_config import (
        ReplyFormat,
        RsiConfigError,
        check_consistency,
        check_reply,
        find_context,
        parse_context,
        parse_ethernet_config,
    )
    from .common import load_cell_arg

    from .common import CommandError

    from layla_kuka.krl_reference import check_export

    cell = load_cell_arg(args)
    path = Path(args.path)
    problems: list[str] = []
    if path.is_dir():
        problems += check_export(path, emulator_ok=args.emulator)
        xmls = sorted(path.glob("*_ethernet.xml")) or [
            p for p in sorted(path.glob("*.xml")) if not p.name.endswith(".rsi.xml")
        ]
        if len(xmls) != 1:
            raise CommandError(
                f"{path}: expected one Ethernet configuration (*_ethernet.xml), found "
                f"{', '.join(p.name for p in xmls) or 'none'}"
            )
        path = xmls[0]
    eth = parse_ethernet_config(path)
    ctx_path = Path(args.context) if args.context else find_context(path)
    if ctx_path is None:
        problems.append(f"no RSI context (.rsix / .rsi.xml) next to {path.name} reads it")
        ctx = None
    else:
        ctx = parse_context(ctx_path)
        problems += [f"{ctx_path.name}: {p}" for p in check_consistency(eth, ctx, str(path))]
    rsi = cell.rsi
    if eth.port != rsi.listen_port:
        problems.append(f"PORT {eth.port}, but the daemon listens on rsi.listen_port {rsi.listen_port}")
    if eth.ip_number != rsi.listen_host and rsi.listen_host not in ("0.0.0.0", ""):
        problems.append(f"IP_NUMBER {eth.ip_number}, but the daemon binds rsi.listen_host {rsi.listen_host}")
    if eth.sentype != rsi.sensor_type:
        problems.append(
            f"SENTYPE {eth.sentype!r}, but the daemon replies with Type {rsi.sensor_type!r} "
            f"(rsi.sensor_type): the robot would reject every reply"
        )
    reply = ReplyFormat.for_cell(cell, sensor_ip=eth.ip_number)
    problems += [f"the daemon's reply: {p}" for p in check_reply(reply.format(1, (0.0,) * 6), eth)]
    try:
        ReplyFormat(eth)
    except RsiConfigError as e:
        problems.append(str(e))
    if ctx is not None:
        if ctx.timeout != rsi.timeout_packets:
            problems.append(
                f"{ctx_path.name}: Timeout {ctx.timeout}, the cell says rsi.timeout_packets {rsi.timeout_packets}"
            )
        if ctx.axiscorr_lower is not None:
            lo, hi = axiscorr_window(cell)
            if not (np.allclose(ctx.axiscorr_lower, lo, atol=1e-3) and np.allclose(ctx.axiscorr_upper, hi, atol=1e-3)):
                problems.append(
                    f"{ctx_path.name}: AXISCORR window {list(ctx.axiscorr_lower)}..{list(ctx.axiscorr_upper)}"
                    f" differs from the cell's {list(lo)}..{list(hi)} (home or limits changed? export "
                    f"again)"
                )
    print(
        f"{path}: {eth.ip_number}:{eth.port}, Type {eth.sentype}, {len(eth.send)} SEND / {len(eth.receive)} RECEIVE "
        f"elements" + (f"; context {ctx_path.name} (RSI {ctx.version}.x, Timeout {ctx.timeout})" if ctx else "")
    )
    for p in problems:
        print(f"  problem: {p}")
    if problems:
        print(f"{len(problems)} problem(s): fix the files or the cell, or export again")
        return 1
    print("ok: the controller files and the cell agree")
    return 0
