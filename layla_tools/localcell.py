"""A whole cell on this machine, for tests and benchmarks: real planner and daemon processes,
the RSI emulator over real UDP (in this process, so its counters and log can be read), and a
real Zenoh client session to talk to the daemon."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from .processes import HOME_DEG, emulator_argv, free_udp_port, spawn, stop_processes, write_cell
from layla_planner import bus
from layla_planner.cell import load_cell
from layla_planner.messages import (
    FINAL_STATES,
    Command,
    CommandReply,
    CourseSpec,
    Empty,
    EnqueueRequest,
    QueueRequest,
    Status,
)
from layla_planner.robot import load_robot
from rsi_emulator.config import EmulatorConfig
from rsi_emulator.faults import FaultConfig
from rsi_emulator.runner import Emulator

DEMO = Path(__file__).resolve().parents[1] / "layla_planner" / "data" / "laminates" / "demo.txt"


def _tcp_port_free(port: int) -> bool:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _cell_name_with_free_ports(work: Path) -> str:
    """A fresh cell name whose Zenoh rendezvous ports (daemon, planner) nobody uses right now (a
    name hashing onto a busy port would make the daemon fail to start)."""
    for k in range(100):
        name = f"t{abs(hash((str(work), time.time(), k))) % 10**8}"
        ports = [int(ep.rsplit(":", 1)[1]) for ep in bus.rendezvous_endpoints(name).values()]
        if all(_tcp_port_free(p) for p in ports):
            return name
    raise RuntimeError("no cell name with free rendezvous ports found")


class EmulatorProcess:
    """The emulator as its own process (SCHED_FIFO with ``--rt`` where permitted): no GIL shared
    with the test, like a real controller. Mirrors the parts of :class:`Emulator` tests read."""

    def __init__(self, proc: subprocess.Popen, log_csv: Path, out_log: Path):
        self.proc, self.log_csv, self.out_log = proc, log_csv, out_log

    @property
    def status(self) -> str:
        rc = self.proc.poll()
        return "running" if rc is None else ("stopped-ok" if rc == 0 else "stopped-error")

    @property
    def stop_reason(self) -> str | None:
        if self.proc.poll() is None:
            return None
        lines = self.out_log.read_text().strip().splitlines()
        return next((l for l in reversed(lines) if "RSI stopped" in l), lines[-1] if lines else "?")

    def rows(self) -> list[dict[str, str]]:
        import csv

        if not self.log_csv.exists():
            return []
        with open(self.log_csv) as f:
            return [r for r in csv.DictReader(f) if r.get("sent") is not None]

    def summary(self) -> tuple[int, int]:
        """(cycles, late cycles) from the line the emulator prints when it stops (stop it first)."""
        import re

        text = self.out_log.read_text()
        m = re.findall(r"(\d+) cycles, \d+ on-time replies, (\d+) late cycles", text)
        if not m:
            raise AssertionError(f"no emulator summary in {self.out_log} (still running?)")
        return int(m[-1][0]), int(m[-1][1])

    def stop(self) -> None:
        stop_processes({"emulator": self.proc})


class Cell:
    """Start/stop the pieces of one cell in ``work``; use as a context manager."""

    def __init__(self, work: Path, cycle_ms: int = 4):
        self.work = Path(work)
        self.work.mkdir(parents=True, exist_ok=True)
        self.records = self.work / "records"
        self.queue = self.work / "queue.sqlite"
        self.port = free_udp_port()
        self.cell_file = self.work / "cell.toml"
        self.name = _cell_name_with_free_ports(self.work)
        write_cell(self.cell_file, self.name, self.port, self.records, self.queue, cycle_ms)
        self.cell = load_cell(self.cell_file)
        self.keys = bus.Keys(self.name)
        self.procs: dict[str, subprocess.Popen] = {}
        self.emulator: Emulator | EmulatorProcess | None = None
        self._session = None
        self._session_lock = threading.Lock()
        self._token: str | None = None

    # --- processes ----------------------------------------------------------------------------
    def start_planner(self, env: dict[str, str] | None = None, name: str = "planner") -> subprocess.Popen:
        """A planner process (``env``: extra environment variables, e.g. ``NOTIFY_SOCKET``;
        ``name``: its key in :attr:`procs` and its log ``<name>.log``, for a second planner)."""
        return spawn(
            self.procs,
            self.work,
            name,
            [sys.executable, "-m", "cli", "planner", "--cell", str(self.cell_file)],
            env=env,
        )

    def start_daemon(self, wait: bool = True, realtime: int | None = 50, env: dict[str, str] | None = None) -> None:
        """The daemon process; ``wait``: until it answers ``status``; ``env``: extra environment
        variables (e.g. systemd's ``NOTIFY_SOCKET`` and ``WATCHDOG_USEC``)."""
        extra = ["--realtime", str(realtime)] if realtime else []
        spawn(
            self.procs,
            self.work,
            "daemon",
            [
                sys.executable,
                "-m",
                "cli",
                "daemon",
                "--cell",
                str(self.cell_file),
                "--records",
                str(self.records),
                "--queue",
                str(self.queue),
                *extra,
            ],
            env=env,
        )
        if wait:
            self.wait_daemon()

    def wait_daemon(self, timeout: float = 90.0) -> None:
        """Until the daemon answers ``status``: it starts in about 2 s on a quiet machine, over
        10 s on a heavily loaded one; a daemon that exited is said at once, with its log."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.status(timeout=5.0)
                return
            except bus.BusTimeout:
                p = self.procs.get("daemon")
                if p is not None and p.poll() is not None:
                    log = self.work / "daemon.log"
                    tail = log.read_text()[-2000:] if log.exists() else ""
                    raise AssertionError(f"the daemon exited with {p.returncode}: {tail}") from None
                if time.monotonic() > deadline:
                    raise

    def stop(self, name: str, kill: bool = False) -> int | None:
        p = self.procs.pop(name)
        if kill:
            p.kill()
            p.wait()
            return p.returncode
        return stop_processes({name: p})[name]

    def start_emulator(self, **overrides) -> Emulator:
        r = load_robot()
        cfg = EmulatorConfig(
            sensor_port=self.port,
            start_deg=HOME_DEG,
            axiscorr_lower_deg=tuple(np.degrees(r.lower) - HOME_DEG),
            axiscorr_upper_deg=tuple(np.degrees(r.upper) - HOME_DEG),
        )
        faults = overrides.pop("faults", None)
        if faults:
            cfg = cfg.replace(faults=FaultConfig(**faults))
        if overrides:
            cfg = cfg.replace(**overrides)
        # this process's GIL is the emulator's too: the client's first enqueue imports the planner
        # (scipy among it: seconds of held GIL on a loaded machine, while the main thread, not
        # real-time, waits for a CPU — the emulator's RSI timed out on every late cycle of it,
        # 100 in a row). Done here, before the robot runs, that first read costs it nothing
        self.course_items([(1, 6)])
        # SCHED_FIFO for the emulator's loop thread where permitted (root/CAP_SYS_NICE), as the
        # daemon gets in start_daemon: the test machine is shared, a real controller is not
        self.emulator = Emulator(cfg, realtime=True).start()
        return self.emulator

    def start_emulator_process(self, extra: list[str] | None = None, log: bool = False) -> EmulatorProcess:
        """The emulator as its own process at real-time priority where permitted (``--rt``);
        ``log``: every tick to ``emulator.csv`` (its writer thread costs the loop some jitter)."""
        csv = self.work / "emulator.csv"
        cycle = self.cell.rsi.cycle_ms
        args = (["--cycle", str(cycle)] if cycle != 4 else []) + (["--log", str(csv)] if log else [])
        p = spawn(self.procs, self.work, "emulator", emulator_argv(self.port, args + list(extra or [])))
        proc = EmulatorProcess(p, csv, self.work / "emulator.log")
        self.emulator = proc
        return proc

    def start_all(self, extra: list[str] | None = None, log: bool = False) -> EmulatorProcess:
        """Planner, daemon, then the robot (:meth:`start_emulator_process` with ``extra`` and
        ``log``): the cell as tests and benchmarks bring it up. The daemon holds until
        :meth:`resume`."""
        self.start_planner()
        self.start_daemon()
        return self.start_emulator_process(extra, log)

    def stop_emulator(self) -> None:
        if self.emulator is not None:
            self.emulator.stop()
            self.procs.pop("emulator", None)
            self.emulator = None

    def close(self) -> None:
        self.stop_emulator()
        stop_processes(self.procs)
        self.procs.clear()
        if self._session is not None:
            bus.close_session(self._session)
            self._session = None

    def __enter__(self) -> "Cell":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- talking to the daemon ----------------------------------------------------------------
    @property
    def session(self):
        """The harness's Zenoh client session, opened at its first use: a peer session waits
        (zenoh's scouting delay, 0.5 s) for the cell's daemon and planner when they are not up
        yet, as they never are when the cell is made; opened when the daemon is first waited
        for, that wait is part of the daemon's start-up instead of coming before it."""
        with self._session_lock:
            if self._session is None:
                self._session = bus.open_session(self.cell.zenoh, cell=self.name, role="client")
            return self._session

    @property
    def token(self) -> str:
        """The operator token the daemon made at its first start (read once)."""
        if self._token is None:
            from layla_daemon.auth import read_token, token_path

            self._token = read_token(token_path(self.cell))
        return self._token

    def call(self, verb: str, msg=None, timeout: float = 10.0, token: str | None = None) -> CommandReply:
        """``verb`` with ``msg`` (default: a bare Command, Empty for ``queue``). A Command without
        a token gets the operator token (``token``: send that one instead; '' sends none)."""
        if msg is None:
            msg = Empty() if verb == "queue" else Command()
        if isinstance(msg, Command) and (token is not None or not msg.token):
            msg.token = self.token if token is None else token
            msg.client = msg.client or "localcell test harness"
        return bus.call(self.session, self.keys.cmd(verb), msg, CommandReply, timeout=timeout)

    def resume(self) -> CommandReply:
        """The operator's go: the daemon holds after start, restart and faults until told."""
        r = self.call("resume")
        assert r.ok, r.message
        return r

    def status(self, timeout: float = 5.0) -> Status:
        return bus.call(self.session, self.keys.cmd("status"), Empty(), Status, timeout=timeout)

    def course_items(
        self, items: list[tuple[int, int]], source: Path = DEMO, reversed: bool = False, repair: bool = False
    ) -> list:
        """CourseData of ``(layer, course)`` items of ``source``, read as ``layla enqueue`` reads them
        (``repair``: ``layla enqueue --repair``)."""
        from .client import course_data

        return course_data(
            [CourseSpec(source=str(Path(source).resolve()), layer=l, course=c, reversed=reversed) for l, c in items],
            self.cell,
            repair=repair,
        )

    def enqueue(self, items: list[tuple[int, int]], source: Path = DEMO, repair: bool = False) -> list[int]:
        return self.enqueue_data(self.course_items(items, source, repair=repair))

    def enqueue_data(self, data: list) -> list[int]:
        """Enqueue CourseData as :meth:`course_items` reads it (made once, looked at, then sent);
        the new jobs' ids."""
        r = self.call("enqueue", EnqueueRequest(items=data), timeout=30.0)
        assert r.ok, r.message
        return r.ids

    def jobs(self, ids=None) -> dict[int, object]:
        """The queue's jobs by id (``ids``: those, however long the queue)."""
        msg = QueueRequest(ids=list(ids)) if ids else QueueRequest()
        return {j.id: j for j in self.call("queue", msg).jobs}

    def wait_for(self, predicate, timeout: float, what: str, period: float = 0.1):
        t_end = time.monotonic() + timeout
        last = None
        while time.monotonic() < t_end:
            last = predicate()
            if last:
                return last
            time.sleep(period)
        logs = {
            n: (self.work / f"{n}.log").read_text()[-2000:]
            for n in ("daemon", "planner")
            if (self.work / f"{n}.log").exists()
        }
        emu = (self.emulator.status, self.emulator.stop_reason) if self.emulator is not None else None
        raise AssertionError(
            f"timed out after {timeout} s waiting for {what}; last {last!r}; emulator {emu}; logs: {logs}"
        )

    def wait_deposit(self, beyond: float = 0.05, job_id: int | None = None, timeout: float = 60.0) -> Status:
        """Wait until a course (``job_id``: that one) is being deposited, ``beyond`` m along it."""
        return self.wait_for(
            lambda: (
                (s := self.status()).current is not None
                and s.current.phase == "deposit"
                and s.current.s > beyond
                and (job_id is None or s.current.job_id == job_id)
                and s
            ),
            timeout,
            "the deposit to be under way",
        )

    def wait_final(self, ids, timeout: float = 90.0) -> dict[int, object]:
        def done():
            j = self.jobs(ids)
            return j if all(i in j and j[i].state in FINAL_STATES for i in ids) else None

        return self.wait_for(done, timeout, f"jobs {ids} to finish")

    def record(self, job) -> dict:
        import json

        return json.loads((Path(job.record_dir) / f"L{job.layer}_C{job.course}_job{job.id}.json").read_text())

    def record_csv(self, job) -> dict[str, np.ndarray]:
        from layla_daemon.records import read_course_csv

        return read_course_csv(Path(job.record_dir) / f"L{job.layer}_C{job.course}_job{job.id}.csv")
