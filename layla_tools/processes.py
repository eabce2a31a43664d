"""The cell's processes on one machine: planner, daemon and the emulated robot as children.

Used by ``layla demo``, the local cell harness (:mod:`layla_tools.localcell`), the tests and the
benchmarks. Each child runs in its own session (a Ctrl-C in the terminal reaches only the
parent, which stops them in order: robot, daemon, planner) and gets SIGTERM if the parent dies
(Linux ``PR_SET_PDEATHSIG``), so a killed harness leaves no robot or daemon running.
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

#: Home of the reference cell, degrees (KUKA axis values): where the emulated RSI starts.
HOME_DEG = (90.0, -59.6, 59.6, 0.0, 90.0, 0.0)

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """(in the child, before exec) SIGTERM when the parent goes away."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass


def free_udp_port() -> int:
    """A UDP port on loopback nobody uses right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_cell(path: Path, name: str, rsi_port: int, records: Path, queue: Path, cycle_ms: int = 4) -> None:
    """The demo's cell file: the reference cell on loopback. Only the keys that differ from the
    defaults are written (a file others may append tables to); ``layla cell show`` lists all."""
    import tomlkit

    doc = tomlkit.document()
    doc.add(tomlkit.comment("LayLa demo cell ('layla demo'): the reference cell on loopback, RSI on a free UDP port."))
    doc.add(tomlkit.comment(f"Every key and its value: layla cell show --cell {path}"))
    doc.add(tomlkit.nl())
    doc.add("name", name)
    doc.add("records_dir", str(records))
    doc.add("queue_db", str(queue))
    doc.add(tomlkit.nl())
    rsi = {"listen_host": "127.0.0.1", "listen_port": int(rsi_port)}
    if cycle_ms != 4:
        rsi["cycle_ms"] = int(cycle_ms)
    doc.add("rsi", rsi)
    path.write_text(tomlkit.dumps(doc))


def spawn(
    procs: dict[str, subprocess.Popen], work: Path, name: str, argv: list[str], env: dict[str, str] | None = None
) -> subprocess.Popen:
    """Start a child process in its own session, output to ``work/<name>.log`` (``env``: extra
    environment variables, e.g. systemd's ``NOTIFY_SOCKET``)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
    log = open(work / f"{name}.log", "w")
    from layla_planner import bus

    with bus.forking_to_exec():  # the child execs at once: the zenoh fork warning does not apply
        procs[name] = subprocess.Popen(
            argv,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
            preexec_fn=_die_with_parent if sys.platform == "linux" else None,
        )
    return procs[name]


def start_services(work: Path, cell_file: Path, records: Path, queue: Path) -> dict[str, subprocess.Popen]:
    """Planner and daemon as child processes (logs in ``work``)."""
    py = sys.executable
    procs: dict[str, subprocess.Popen] = {}
    spawn(procs, work, "planner", [py, "-m", "cli", "planner", "--cell", str(cell_file)])
    # real-time priority where permitted (as the systemd unit gives it); ignored otherwise
    spawn(
        procs,
        work,
        "daemon",
        [
            py,
            "-m",
            "cli",
            "daemon",
            "--cell",
            str(cell_file),
            "--records",
            str(records),
            "--queue",
            str(queue),
            "--realtime",
            "50",
        ],
    )
    return procs


def demo_argv(work: Path, name: str, *options: str) -> list[str]:
    """The command line of a plain ``layla demo`` with its records, logs and cell file in
    ``work`` under the cell name ``name`` (unique per caller: demos may run side by side);
    ``options``: further demo options (``--layer 3``, ``--laminate NAME``, …)."""
    return [sys.executable, "-m", "cli", "demo", "--plain", "--dir", str(work), *options, "--name", name]


def emulator_argv(rsi_port: int, extra: list[str] | None = None) -> list[str]:  # noqa: D401
    """The emulated robot: RSI starts at home (as the KRL program does after its PTP home) with
    the AXISCORR window reaching the axis software limits (as the shipped RSI configuration)."""
    from layla_planner.robot import load_robot

    import numpy as np

    r = load_robot()
    lo = np.degrees(r.lower) - HOME_DEG
    hi = np.degrees(r.upper) - HOME_DEG
    return [
        sys.executable,
        "-m",
        "rsi_emulator",
        "--sensor",
        f"127.0.0.1:{rsi_port}",
        "--start",
        *map(str, HOME_DEG),
        "--axiscorr-lower",
        *(f"{x:.4f}" for x in lo),
        "--axiscorr-upper",
        *(f"{x:.4f}" for x in hi),
        "--quiet",
        "--rt",
        *(extra or []),
    ]


def start_emulator(
    procs: dict[str, subprocess.Popen], work: Path, rsi_port: int, extra: list[str] | None = None
) -> subprocess.Popen:
    return spawn(procs, work, "emulator", emulator_argv(rsi_port, extra))


def stop_processes(procs: dict[str, subprocess.Popen], timeout: float = 10.0) -> dict[str, int | None]:
    """SIGTERM the robot first (it leaves RSI cleanly), then the daemon (which finishes its
    records), then the planners and anything else in ``procs`` (all at once); one that does not
    end within ``timeout`` s (e.g. stopped by SIGSTOP) is killed."""
    codes = {}
    rest = tuple(sorted(set(procs) - {"emulator", "daemon"}))
    for names in (("emulator",), ("daemon",), rest):
        ending = [(n, p) for n in names if (p := procs.get(n)) is not None]
        for _, p in ending:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for name, p in ending:
            try:
                p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            codes[name] = p.returncode
    return codes


def cell_running(name: str) -> bool:
    """True when a daemon of cell ``name`` runs on this machine (its loopback rendezvous port,
    :func:`layla_planner.bus.rendezvous_endpoints`, is taken)."""
    import errno

    from layla_planner import bus

    host, port = bus.rendezvous_endpoints(name)["daemon"].removeprefix("tcp/").rsplit(":", 1)
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a port in TIME_WAIT is free
        try:
            s.bind((host, int(port)))
        except OSError as e:
            return e.errno == errno.EADDRINUSE
    return False
