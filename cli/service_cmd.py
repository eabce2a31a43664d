"""``layla daemon``, ``layla planner`` and ``layla router``: the long-running cell processes."""

from __future__ import annotations

import argparse

from .common import add_cell_option

DAEMON_DESCRIPTION = """\
Run the cell daemon: the service that owns the RSI link to the robot controller (UDP, one reply
per 4 ms <Rob> packet), the persistent course queue (SQLite) and execution. It asks the planner
processes ('layla planner', one course at a time to each) to plan queued courses a few ahead
([commands] lookahead), moves the robot between courses
with jerk-limited ruckig transfers, streams each course, and writes a record of what the robot
did (CSV per course + JSON summary). Operators talk to it with 'layla enqueue/queue/pause/
resume/abort/status' over Zenoh (peer mode on loopback by default)."""

PLANNER_DESCRIPTION = """\
Run the planner process: it answers plan requests from the daemon over Zenoh
(layla/<cell>/plan), publishes each trajectory on layla/<cell>/trajectory/<job>, and keeps
nothing on disk. It can run on another machine when the cell's Zenoh configuration points both
at a router ('layla router'; docs/network.md). Run several (on one host or many) to plan
several courses at once: the daemon sends one course at a time to each planner it sees
(named <host>-<pid>; 'layla status' lists them), and a planner that stops or dies costs only
a re-plan by another."""

ROUTER_DESCRIPTION = """\
Run a Zenoh router for cells on a network: the daemons, planners and operator clients of any
number of cells connect to it ([zenoh] mode = "client", connect = ["tls/ROUTER-HOST:7447"] in
their cell files) and it routes their key spaces (layla/<cell>/...). It keeps no state: after a
restart every process reconnects, and a robot laying a course is not affected.

Off loopback it runs only with mutual TLS: the certificates come from the [zenoh] section of
--cell (tls_ca: the authority whose certificates are admitted; tls_cert/tls_key: the router's
own, naming its host) or from a zenoh JSON5 --config file (e.g. with access control); plain TCP
off loopback needs --insecure. Every connection is logged with the certificate's common name.

examples:
  layla router --listen tls/0.0.0.0:7447 --cell /etc/layla/router.toml
  layla router --listen tcp/127.0.0.1:7447          (one host, no TLS needed)"""

INSECURE_HELP = (
    "allow plain TCP (or TLS without the cell's authority) off loopback: anyone on the network "
    "could then watch and command the cell — only on a network you trust"
)


def _logging(level: str) -> None:
    import logging

    logging.basicConfig(
        level=getattr(logging, level.upper()),
        format="%(asctime)s %(name)s %(levelname)s: %(message)s",
        datefmt="%H:%M:%S",
    )


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "daemon",
        help="run the cell daemon (RSI, queue, execution)",
        description=DAEMON_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_cell_option(p)
    p.add_argument("--records", metavar="DIR", help="where course records go (default: the cell's records_dir)")
    p.add_argument("--queue", metavar="DB", help="queue database file (default: the cell's queue_db)")
    p.add_argument(
        "--rsi-port", type=int, metavar="PORT", help="UDP port the robot sends to (default: cell rsi.listen_port)"
    )
    p.add_argument(
        "--realtime",
        type=int,
        metavar="PRIO",
        help="run at SCHED_FIFO priority PRIO (1–99; needs CAP_SYS_NICE or root; the systemd unit sets it instead)",
    )
    p.add_argument("--insecure", action="store_true", help=INSECURE_HELP)
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning"])
    p.set_defaults(func=run_daemon)

    q = subparsers.add_parser(
        "planner",
        help="run the planner process (plans courses for the daemon)",
        description=PLANNER_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_cell_option(q)
    q.add_argument("--insecure", action="store_true", help=INSECURE_HELP)
    q.add_argument("--log-level", default="info", choices=["debug", "info", "warning"])
    q.set_defaults(func=run_planner)

    r = subparsers.add_parser(
        "router",
        help="run a Zenoh router for cells, planners and operators on a network",
        description=ROUTER_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    r.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tls/0.0.0.0:7447 (repeat for several)",
    )
    r.add_argument(
        "--config", metavar="FILE", help="a zenoh JSON5 configuration used instead of the cell's [zenoh] TLS settings"
    )
    add_cell_option(r, help="cell file whose [zenoh] tls_ca, tls_cert, tls_key the router uses")
    r.add_argument("--insecure", action="store_true", help=INSECURE_HELP)
    r.add_argument("--log-level", default="info", choices=["debug", "info", "warning"])
    r.set_defaults(func=run_router)


def run_daemon(args) -> int:
    from .common import load_cell_arg, one_blas_thread

    one_blas_thread()  # before numpy: idle BLAS threads would spin beside the reply path
    from layla_daemon import start_worker_server

    start_worker_server()  # its imports beside the daemon's own (the workers fork from it later)
    import msgspec

    from layla_daemon.service import main

    _logging(args.log_level)
    cell = load_cell_arg(args, log=True)
    if args.rsi_port is not None:
        cell = msgspec.structs.replace(cell, rsi=msgspec.structs.replace(cell.rsi, listen_port=args.rsi_port))
    return main(cell, args.records, args.queue, realtime=args.realtime, insecure=args.insecure)


def run_planner(args) -> int:
    from .common import load_cell_arg, one_blas_thread

    one_blas_thread()
    from layla_planner.service import main

    _logging(args.log_level)
    return main(load_cell_arg(args, log=True), insecure=args.insecure)


def run_router(args) -> int:
    from .common import load_cell_arg

    from layla_tools.router import router_config, run_router

    _logging(args.log_level)
    cell = load_cell_arg(args, log=args.cell is not None)
    z = router_config(cell.zenoh, args.listen, args.config)
    return run_router(z, insecure=args.insecure)
