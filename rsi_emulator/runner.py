"""The real-time UDP loop: the emulated controller on a real clock, on its own thread.

:class:`Emulator` owns a UDP socket (the robot's client socket, ephemeral port by default) and
a thread that, every cycle, sends the ``<Rob>`` datagram at an absolute deadline
(``t0 + k·cycle`` on ``time.perf_counter_ns``: no drift) and collects replies until the next
deadline. It sleeps in ``select`` until shortly before the deadline, then spins to hit it.
The send jitter (send time − deadline) of every packet is recorded (:meth:`Emulator.jitter`).

Lateness is judged by the kernel's receive timestamp of each reply (``SO_TIMESTAMPNS``), not
by when this thread happened to read it: a reply that reached the socket before the deadline is
on time even when the host descheduled the emulator past it. When the thread itself wakes late
for a tick (a *host overrun*, counted apart from the sensor's late replies and from injected
faults), ``clock='wall'`` (default) skips the tick if it is more than half a cycle late — the
packet is lost, IPOC jumps by two cycles — while ``clock='stretch'`` takes it late and shifts
all later deadlines (emulated time stretches; IPOC always advances by one cycle).

When a reply arrives on time the next cycle is computed right away, so at the deadline only
the ``sendto`` remains; the servo and the Cartesian feedback of the next packet are computed
right after sending (the model has one cycle of delay, so they do not depend on the reply).

Running in-process next to other Python threads: while any emulator runs, the interpreter's
thread switch interval is lowered (``sys.setswitchinterval``) so that another thread holding
the GIL cannot delay a send by the default 5 ms, and ``gc.freeze()`` keeps full collections
short; both are restored when the last emulator stops (``tune_runtime=False`` leaves them).
"""

from __future__ import annotations

import collections
import gc
import heapq
import json
import math
import os
import re
import select
import socket
import sys
import threading
import time
from pathlib import Path
from typing import NamedTuple

import msgspec
import numpy as np

from .config import AXES, EmulatorConfig
from .controller import ON_TIME, STALE, Controller, Counters, StopReason, Tick

_SPIN_NS = 500_000  # wake this long before a deadline and spin the rest (VM wake-up latency p99 ~0.3 ms)
HOST_LATE_NS = 1_000_000
"""A tick the emulator's thread takes later than this after its deadline is a host overrun."""
_STRETCH_NS = 250_000  # clock='stretch': a tick taken later than this shifts the later deadlines
#: SO_TIMESTAMPNS (Linux; the constant is missing from some Python builds): SCM_TIMESTAMPNS too
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_IPOC_RE = re.compile(rb"<IPOC>\s*(\d+)")
_LASER_RE = re.compile(rb"<Laser>\s*([-+0-9.eE]+)")
_JITTER_CAPACITY = 1 << 18  # samples kept (17 min at 4 ms)

IDLE, RUNNING, STOPPED_OK, STOPPED_ERROR = "idle", "running", "stopped-ok", "stopped-error"


class LogRow(NamedTuple):
    """One tick (columns documented in rsi_emulator/README.md, "Tick log").

    IPOC (ms), emulated time since the first tick (s), commanded and actual axis positions
    (deg), Delay D, late flag (no on-time reply to the previous packet), whether a datagram
    went out; then: ``reply`` — what became of the reply to the previous packet: 'on-time',
    'late' (it came during this cycle, after the deadline), 'missing' (not within the cycle), ''
    for the first tick; ``held`` — the robot held its last correction (HOLDON); ``cause`` of a
    late cycle — 'sensor', 'host' (the emulator skipped or sent the answered packet more than
    half a cycle late) or 'fault' (injected); ``host_late_us`` — how late the emulator's thread
    took this tick (µs after its deadline); ``overrun`` — the tick was a host overrun
    (> ``HOST_LATE_NS``; with the wall clock, > half a cycle: not sent); ``latency_us`` — the
    reply's kernel receive time minus the send time of the packet it answers (µs, NaN: none);
    ``rx`` — start + AK of the on-time reply as received (deg; None when none).
    """

    ipoc: int
    t_s: float
    q_cmd: tuple[float, ...]
    q_act: tuple[float, ...]
    delay: int
    late: bool
    sent: bool
    reply: str = ""
    held: bool = False
    cause: str = ""
    host_late_us: float = 0.0
    overrun: bool = False
    latency_us: float = math.nan
    rx: tuple[float, ...] | None = None


CSV_HEADER = (
    "ipoc,t_s,"
    + ",".join(f"cmd_{a}" for a in AXES)
    + ","
    + ",".join(f"act_{a}" for a in AXES)
    + ",delay,late,sent,reply,held,late_cause,host_late_us,overrun,latency_us,"
    + ",".join(f"rx_{a}" for a in AXES)
)


def csv_line(r: LogRow) -> str:
    """The CSV line of a :class:`LogRow` (positions with 6 decimals, deg; empty rx_ when none)."""
    rx = ",".join(f"{v:.6f}" for v in r.rx) if r.rx is not None else ",,,,,"
    lat = "" if math.isnan(r.latency_us) else f"{r.latency_us:.1f}"
    return (
        f"{r.ipoc},{r.t_s:.3f},"
        + ",".join(f"{v:.6f}" for v in r.q_cmd)
        + ","
        + ",".join(f"{v:.6f}" for v in r.q_act)
        + f",{r.delay},{int(r.late)},{int(r.sent)},"
        + f"{r.reply},{int(r.held)},{r.cause},{r.host_late_us:.1f},{int(r.overrun)},{lat},{rx}"
    )


class JitterStats(msgspec.Struct, frozen=True, kw_only=True):
    """Send jitter (actual send time − deadline), microseconds."""

    samples: int = 0
    mean_us: float = 0.0
    p50_us: float = 0.0
    p99_us: float = 0.0
    p999_us: float = 0.0
    max_us: float = 0.0
    over_500us: int = 0
    over_1ms: int = 0


# --------------------------------------------------------------------- process-wide tuning
_tuning_lock = threading.Lock()
_tuning_users = 0
_saved_switch: float | None = None


def _tune_acquire(switch_interval_s: float) -> None:
    global _tuning_users, _saved_switch
    with _tuning_lock:
        if _tuning_users == 0:
            _saved_switch = sys.getswitchinterval()
            sys.setswitchinterval(min(_saved_switch, switch_interval_s))
            gc.collect()
            gc.freeze()
        _tuning_users += 1


def _tune_release() -> None:
    global _tuning_users
    with _tuning_lock:
        _tuning_users -= 1
        if _tuning_users == 0:
            if _saved_switch is not None:
                sys.setswitchinterval(_saved_switch)
            gc.unfreeze()


def _tune_this_thread(realtime: bool) -> str:
    """Make sleeps of this thread precise (timer slack 1 ns) and, if asked, SCHED_FIFO."""
    notes = []
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        PR_SET_TIMERSLACK = 29
        libc.prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0)
    except Exception:  # not Linux
        pass
    if realtime:
        try:
            import os

            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
            notes.append("SCHED_FIFO")
        except (AttributeError, PermissionError, OSError) as e:
            notes.append(f"no SCHED_FIFO ({e})")
    return ", ".join(notes)


class Emulator:
    """A KR C4 running RSI over real UDP, on its own thread.

    Usage::

        with Emulator(EmulatorConfig(sensor_port=port)) as emu:
            ...                      # talk to it over UDP
            print(emu.counters(), emu.jitter())
        print(emu.status, emu.stop_reason)

    Args:
        config: configuration (default :class:`EmulatorConfig()`).
        robot: robot model (default loaded from ``config.robot``).
        realtime: try to run the loop thread with SCHED_FIFO priority.
        tune_runtime: lower the thread switch interval and ``gc.freeze()`` while running.
        switch_interval_s: switch interval used when ``tune_runtime``, s.
        **overrides: fields of ``config`` to change (``Emulator(sensor_port=p, timeout=10)``).
    """

    def __init__(
        self,
        config: EmulatorConfig | None = None,
        *,
        robot=None,
        realtime: bool = False,
        tune_runtime: bool = True,
        switch_interval_s: float = 2e-4,
        **overrides,
    ) -> None:
        config = config if config is not None else EmulatorConfig()
        if overrides:
            config = config.replace(**overrides)
        self.config = config
        self._robot = robot
        self._realtime = realtime
        self._tune = tune_runtime
        self._switch = switch_interval_s
        self._ctrl: Controller | None = None
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop_evt = threading.Event()
        self._done_evt = threading.Event()
        self._user_stop = ("user", "stopped by the user")
        self._prepared: Tick | None = None
        self._held: bytes | None = None
        self._delayed: list[tuple[int, int, bytes, tuple]] = []
        self._seq = 0
        self._jit = np.zeros(_JITTER_CAPACITY, np.int64)
        self._njit = 0
        self._log: collections.deque[LogRow] = collections.deque(maxlen=config.log_capacity or None)
        self._csv_pending: collections.deque[LogRow] = collections.deque()
        self._csv_thread: threading.Thread | None = None
        self._row: LogRow | None = None  # the latest tick's row, final once the next tick is taken
        self._after_tick: list[tuple[bytes, tuple, int]] = []  # drained before the tick, received after its deadline
        self._judge_ns: float = 0  # replies received (kernel time) before this are on time for the pending tick
        self._rt_off = 0  # CLOCK_REALTIME − perf_counter, ns (the kernel timestamps are realtime)
        self._sent_ns: dict[int, int] = {}  # IPOC → send time (the last few)
        self._tx_cause: dict[int, str] = {}  # IPOC → 'host' / 'fault' when that packet did not go out right
        self._rx_fault: set[int] = set()  # IPOCs whose reply an injected fault dropped or delayed
        self._reply_lat = math.nan
        self._status_file: Path | None = None
        self._error: BaseException | None = None
        self._t0_ns = 0
        self.address: tuple[str, int] | None = None
        """Local (host, port) of the robot's socket, once started."""
        self.sensor_address: tuple[str, int] | None = None
        """Resolved (ip, port) of the external system, once started."""
        self.thread_notes = ""

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "Emulator":
        """Open the socket and start the RSI loop thread (first packet about one cycle later)."""
        if self._thread is not None:
            raise RuntimeError("an Emulator can be started once")
        cfg = self.config
        self._ctrl = Controller(cfg, self._robot)
        info = socket.getaddrinfo(cfg.sensor_host, cfg.sensor_port, socket.AF_INET, socket.SOCK_DGRAM)
        host, port = info[0][4][:2]
        self.sensor_address = (str(host), int(port))
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((cfg.bind_host, cfg.bind_port))
            sock.setblocking(False)
            try:
                sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
            except OSError:  # no kernel timestamps: judged by the time the thread reads the reply
                pass
        except OSError:
            sock.close()
            raise
        self._sock = sock
        self.address = sock.getsockname()[:2]
        f = None
        if cfg.log_csv:
            f = open(cfg.log_csv, "w", buffering=1 << 16)
            f.write(CSV_HEADER + "\n")
        if cfg.status_file:
            from layla_kuka.rsi_stop import emulator_status_path

            self._status_file = (
                emulator_status_path(cfg.sensor_port) if cfg.status_file == "auto" else Path(cfg.status_file)
            )
        if f is not None or self._status_file is not None:
            self._csv_thread = threading.Thread(
                target=self._csv_writer, args=(f,), name="rsi-emulator-csv", daemon=True
            )
            self._csv_thread.start()
        if self._tune:
            _tune_acquire(self._switch)
        self._thread = threading.Thread(target=self._run, name="rsi-emulator", daemon=True)
        self._thread.start()
        return self

    def set_inputs(self, *inputs: tuple[str, str, str]) -> None:
        """Set further SEND elements from now on, as the cell's I/O would: ``set_inputs(("Di",
        "LaserReady", "0"))`` (the element must be configured, e.g. ``inputs=`` of the config)."""
        self.controller.set_inputs(inputs)

    def stop(self, timeout: float = 2.0, message: str = "stopped by the user") -> StopReason | None:
        """Stop the loop (if still running), close the socket; returns the stop reason."""
        if self._thread is None:
            return None
        self._user_stop = ("user", message)
        self._stop_evt.set()
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise RuntimeError("the RSI emulator thread did not stop")
        if self._csv_thread is not None:
            self._csv_thread.join(timeout)
        return self.stop_reason

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until RSI stops by itself (or is stopped); True if it has."""
        return self._done_evt.wait(timeout)

    def __enter__(self) -> "Emulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------------ state
    @property
    def controller(self) -> Controller:
        """The state machine (read-only use while running)."""
        if self._ctrl is None:
            raise RuntimeError("not started")
        return self._ctrl

    @property
    def status(self) -> str:
        """'idle', 'running', 'stopped-ok' or 'stopped-error'."""
        if self._ctrl is None:
            return IDLE
        r = self._ctrl.stop_reason
        if r is None:
            return RUNNING
        return STOPPED_ERROR if r.error else STOPPED_OK

    @property
    def stop_reason(self) -> StopReason | None:
        """Why RSI stopped (None while running)."""
        return None if self._ctrl is None else self._ctrl.stop_reason

    @property
    def error(self) -> BaseException | None:
        """Exception that ended the loop thread, if any (status is then 'stopped-error')."""
        return self._error

    def counters(self) -> Counters:
        """A snapshot of the counters."""
        return msgspec.structs.replace(self._ctrl.counters) if self._ctrl else Counters()

    def log(self) -> list[LogRow]:
        """The ticks so far (the last ``log_capacity``)."""
        return list(self._log)

    def write_csv(self, path: str | Path) -> int:
        """Write :meth:`log` as CSV; returns the number of rows."""
        rows = self.log()
        with open(path, "w") as f:
            f.write(CSV_HEADER + "\n")
            for r in rows:
                f.write(csv_line(r) + "\n")
        return len(rows)

    def jitter(self) -> JitterStats:
        """Send jitter statistics of the packets sent so far (the last 2¹⁸; a tick skipped
        because the thread woke more than half a cycle late counts with its lateness)."""
        n = min(self._njit, _JITTER_CAPACITY)
        if n == 0:
            return JitterStats()
        us = self._jit[:n].astype(float) / 1000.0
        p50, p99, p999 = np.percentile(us, [50, 99, 99.9])
        return JitterStats(
            samples=n,
            mean_us=float(us.mean()),
            p50_us=float(p50),
            p99_us=float(p99),
            p999_us=float(p999),
            max_us=float(us.max()),
            over_500us=int((us > 500).sum()),
            over_1ms=int((us > 1000).sum()),
        )

    def status_dict(self) -> dict:
        """What a status query answers (also written to ``status_file``): state, stop reason,
        IPOC, Delay, counters (JSON-ready)."""
        ctrl = self._ctrl
        d: dict = {
            "state": self.status,
            "pid": os.getpid(),
            "updated": time.time(),
            "sensor": list(self.sensor_address or self.config.sensor),
            "robot": list(self.address) if self.address else None,
            "cycle_ms": self.config.cycle_ms,
            "clock": self.config.clock,
            "timeout": self.config.timeout,
            "timeout_mode": self.config.timeout_mode,
        }
        if ctrl is not None:
            r = ctrl.stop_reason
            d.update(
                ipoc=ctrl.ipoc - ctrl.cycle_ms,
                t_s=ctrl.t_s,
                delay=ctrl.delay,
                stop=msgspec.to_builtins(r) if r is not None else None,
                counters={
                    **msgspec.to_builtins(ctrl.counters),
                    "rejected": ctrl.counters.rejected,
                    "late_sensor": ctrl.counters.late_sensor,
                },
            )
        return d

    def write_status(self, path: str | Path | None = None) -> Path | None:
        """Write :meth:`status_dict` as JSON (atomically) to ``path`` (default: the configured
        ``status_file``); returns the path written."""
        p = Path(path) if path is not None else self._status_file
        if p is None:
            return None
        tmp = p.with_name(p.name + f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(self.status_dict(), indent=1))
        os.replace(tmp, p)
        return p

    def status_line(self) -> str:
        """One line: time, status, IPOC, Delay, counters, jitter, actual axes."""
        ctrl = self._ctrl
        if ctrl is None:
            return "idle"
        c = ctrl.counters
        j = self.jitter()
        axes = " ".join(f"{v:.{self.config.precision}f}" for v in ctrl.aipos)
        return (
            f"{ctrl.t_s:8.1f} s {self.status:<13} IPOC {ctrl.ipoc - ctrl.cycle_ms} D {ctrl.delay} | "
            f"sent {c.tx_packets} on-time {c.on_time} late {c.late_cycles} (max D {c.max_delay}; host "
            f"{c.late_host}, faults {c.late_fault}) host overruns {c.host_late} "
            f"rejected {c.rejected} | jitter p99 {j.p99_us / 1000:.3f} max {j.max_us / 1000:.3f} ms | "
            f"AIPos {axes}"
        )

    # ------------------------------------------------------------------ thread
    def _run(self) -> None:
        ctrl = self._ctrl
        try:
            self.thread_notes = _tune_this_thread(self._realtime)
            self._loop()
        except BaseException as e:  # noqa: BLE001 - report any failure as an error stop
            self._error = e
            ctrl.stop("internal", f"internal error in the RSI loop: {e!r}", error=True)
        finally:
            try:
                self._sock.close()
            finally:
                if self._tune:
                    _tune_release()
                self._done_evt.set()

    def _clock_offset(self) -> None:
        pc = time.perf_counter_ns
        best = None
        for _ in range(3):
            a = pc()
            r = time.time_ns()
            b = pc()
            if best is None or b - a < best[0]:
                best = (b - a, r - (a + b) // 2)
        self._rt_off = best[1]

    def _loop(self) -> None:
        ctrl = self._ctrl
        sock = self._sock
        rlist = [sock]
        sel = select.select
        pc = time.perf_counter_ns
        period = ctrl.cycle_ms * 1_000_000
        stretch = self.config.clock == "stretch"
        self._clock_offset()
        deadline = pc() + period
        self._t0_ns = deadline
        self._judge_ns = math.inf if stretch else deadline
        next_offset = deadline + 1_000_000_000
        stop_evt = self._stop_evt
        while True:
            wake = deadline - _SPIN_NS
            while True:
                now = pc()
                if self._delayed and self._delayed[0][0] <= now:
                    self._deliver_due(now)
                if now >= wake or stop_evt.is_set():
                    break
                to = wake - now
                if self._delayed:
                    to = min(to, self._delayed[0][0] - now)
                if sel(rlist, (), (), to / 1e9)[0]:
                    self._drain()
            if stop_evt.is_set():
                if self._prepared is not None:  # computed early, never sent
                    self._record(self._prepared, False, 0)
                self._flush_row()
                ctrl.stop(*self._user_stop)
                return
            while (now := pc()) < deadline:
                if sel(rlist, (), (), 0)[0]:
                    self._drain()
                if self._delayed and self._delayed[0][0] <= now:
                    self._deliver_due(now)
            # what reached the socket before the deadline counts, however late this thread reads it
            if sel(rlist, (), (), 0)[0]:
                self._drain()
            late_ns = now - deadline
            tick = self._prepared if self._prepared is not None else ctrl.tick()
            self._prepared = None
            self._judge_ns = 0  # the tick is taken: whatever arrives now answers too late
            if tick.stop is not None:
                self._record(tick, False, late_ns)
                self._flush_row()
                return
            if stretch and late_ns > _STRETCH_NS:
                deadline = now  # emulated time stretches: this tick goes out now, the next a cycle later
            overrun = not stretch and late_ns > period // 2
            sent = self._send(tick, deadline, overrun=overrun)
            ctrl.sent(tick.ipoc)
            deadline += period
            self._judge_ns = math.inf if stretch else deadline
            if self._after_tick:  # replies to the previous packet received after its deadline
                after, self._after_tick = self._after_tick, []
                for data, addr, ts in after:
                    self._deliver(data, addr, ts)
            self._record(tick, sent, late_ns)
            ctrl.advance()
            if now > next_offset:
                self._clock_offset()
                next_offset = now + 1_000_000_000

    def _record(self, tick: Tick, sent: bool, late_ns: int) -> None:
        """The row of ``tick``; the previous row is final now (its reply was late or missing)."""
        self._flush_row()
        ctrl = self._ctrl
        c = ctrl.counters
        prev = tick.ipoc - ctrl.cycle_ms
        overrun = late_ns > HOST_LATE_NS
        if overrun:
            c.host_late += 1
        if tick.k == 0:
            reply, cause, lat = "", "", math.nan
        elif tick.late:
            reply, lat = "missing", math.nan
            cause = self._tx_cause.get(prev) or ("fault" if prev in self._rx_fault else "sensor")
            if cause == "host":
                c.late_host += 1
            elif cause == "fault":
                c.late_fault += 1
        else:
            reply, cause, lat = "on-time", "", self._reply_lat
        self._reply_lat = math.nan
        if overrun and not sent:
            self._tx_cause[tick.ipoc] = "host"
        elif sent and late_ns > (ctrl.cycle_ms * 1_000_000) // 2:
            self._tx_cause[tick.ipoc] = "host"
        for d in (self._tx_cause, self._sent_ns):
            d.pop(prev - 2 * ctrl.cycle_ms, None)
        self._rx_fault.discard(prev - ctrl.cycle_ms)
        self._row = LogRow(
            tick.ipoc,
            tick.t_s,
            tick.q_cmd,
            tick.q_act,
            tick.delay,
            tick.late,
            sent,
            reply,
            tick.held,
            cause,
            late_ns / 1000.0,
            overrun,
            lat,
            tick.rx,
        )

    def _flush_row(self) -> None:
        row, self._row = self._row, None
        if row is None:
            return
        self._log.append(row)
        if self._csv_thread is not None and self.config.log_csv:
            self._csv_pending.append(row)

    def _send(self, tick: Tick, deadline: int, overrun: bool) -> bool:
        """Send the tick's datagram at ``deadline`` (through the network faults); True if it
        went out. The fault decisions are drawn for every tick, so their pattern depends only
        on the seed and the tick index."""
        ctrl = self._ctrl
        c = ctrl.counters
        f = ctrl.faults
        drop = f.drop_outgoing()
        duplicate = f.duplicate_outgoing()
        reorder = f.reorder_outgoing()
        extra = f.out_delay_ns()
        if overrun:  # woke more than half a cycle late: this tick's packet is lost
            c.overruns += 1
            self._jit[self._njit % _JITTER_CAPACITY] = time.perf_counter_ns() - deadline
            self._njit += 1
            return False
        if drop or f.stalled(tick.t_s, "link"):
            c.tx_dropped += 1
            self._tx_cause[tick.ipoc] = "fault"
            return False
        target = deadline + extra
        if extra:
            self._wait_until(target)
        if extra:
            self._tx_cause[tick.ipoc] = "fault"
        if reorder and self._held is None:
            self._held = tick.data
            c.tx_reordered += 1
            self._tx_cause[tick.ipoc] = "fault"
            return False
        t = time.perf_counter_ns()
        self._sent_ns[tick.ipoc] = t
        self._sendto(tick.data)
        self._jit[self._njit % _JITTER_CAPACITY] = t - target
        self._njit += 1
        if duplicate:
            self._sendto(tick.data)
            c.tx_duplicated += 1
        if self._held is not None:
            held, self._held = self._held, None
            self._sendto(held)
        return True

    def _sendto(self, data: bytes) -> None:
        try:
            self._sock.sendto(data, self.sensor_address)
            self._ctrl.counters.tx_packets += 1
        except OSError as e:  # e.g. no route; the real robot keeps its cycle too
            self._ctrl.counters.last_reject = f"send failed: {e}"

    def _wait_until(self, t_ns: int) -> None:
        pc = time.perf_counter_ns
        rlist = [self._sock]
        while (now := pc()) < t_ns:
            to = max(0, t_ns - now - _SPIN_NS) / 1e9
            if select.select(rlist, (), (), to)[0]:
                self._drain()

    def _drain(self) -> None:
        ctrl = self._ctrl
        c = ctrl.counters
        f = ctrl.faults
        fc = f.config
        delays = fc.in_latency_ms > 0 or fc.in_jitter_ms > 0
        link_stall = (
            (fc.stall_at_s is not None and fc.stall_kind in ("link", "replies"))
            or (fc.stall_after_laser_s is not None and fc.stall_kind in ("link", "replies"))
            or fc.stall_at_laser_off
        )
        laser_off = fc.stall_at_laser_off and f.laser_off_at is None
        sock = self._sock
        anc = socket.CMSG_SPACE(16)
        off = self._rt_off
        while True:
            try:
                data, ancdata, _, addr = sock.recvmsg(65535, anc)
            except BlockingIOError:
                return
            except OSError as e:  # e.g. an ICMP error reported on the socket: try again next wake-up
                c.last_reject = f"receive error: {e}"
                return
            c.rx_datagrams += 1
            now = time.perf_counter_ns()
            ts = now
            for level, kind, raw in ancdata:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(raw) >= 16:
                    sec, nsec = int.from_bytes(raw[:8], sys.byteorder), int.from_bytes(raw[8:16], sys.byteorder)
                    ts = min(now, sec * 1_000_000_000 + nsec - off)
            if laser_off:
                m = _LASER_RE.search(data)
                f.reply_laser((now - self._t0_ns) / 1e9, float(m.group(1)) if m else None)
                laser_off = f.laser_off_at is None
            if (
                link_stall
                and (f.stalled((now - self._t0_ns) / 1e9, "link") or f.stalled((now - self._t0_ns) / 1e9, "replies"))
            ) or f.drop_incoming():
                c.rx_dropped += 1
                self._note_rx_fault(data)
                continue
            for _ in range(2 if f.duplicate_incoming() else 1):
                d = f.in_delay_ns() if delays else 0
                if d:
                    self._seq += 1
                    self._note_rx_fault(data)
                    heapq.heappush(self._delayed, (ts + d, self._seq, data, addr))
                else:
                    self._deliver(data, addr, ts)

    def _note_rx_fault(self, data: bytes) -> None:
        m = _IPOC_RE.search(data)
        if m:
            self._rx_fault.add(int(m.group(1)))

    def _deliver_due(self, now: int) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            t, _, data, addr = heapq.heappop(self._delayed)
            self._deliver(data, addr, t)

    def _deliver(self, data: bytes, addr: tuple, ts: int) -> None:
        """Hand a reply received (kernel time ``ts``) to the controller: before the pending
        tick's deadline it counts for that tick; after it, once the tick is taken."""
        ctrl = self._ctrl
        if not self.config.accept_foreign and addr[:2] != self.sensor_address:
            ctrl.counters.rx_foreign += 1
            ctrl.counters.last_reject = f"foreign datagram from {addr[0]}:{addr[1]}"
            return
        if ts >= self._judge_ns:
            self._after_tick.append((data, addr, ts))
            return
        verdict = ctrl.receive(data)
        if verdict == ON_TIME:
            sent = self._sent_ns.get(ctrl.awaiting_ipoc)
            self._reply_lat = (ts - sent) / 1000.0 if sent is not None else math.nan
            if self._prepared is None:
                self._prepared = ctrl.tick()
        elif (
            verdict == STALE
            and self._row is not None
            and ctrl.last_rx_ipoc == self._row.ipoc - ctrl.cycle_ms
            and self._row.reply == "missing"
        ):
            sent = self._sent_ns.get(ctrl.last_rx_ipoc)
            self._row = self._row._replace(reply="late", latency_us=(ts - sent) / 1000.0 if sent else math.nan)

    def _csv_writer(self, f) -> None:
        """Writes the tick log (``f``, if any) and the status file, off the real-time thread."""
        pending = self._csv_pending
        next_status = 0.0
        try:
            while True:
                done = self._done_evt.wait(0.25)
                lines = []
                while pending:
                    lines.append(csv_line(pending.popleft()))
                if lines and f is not None:
                    f.write("\n".join(lines) + "\n")
                if self._status_file is not None and (done or time.monotonic() >= next_status):
                    try:
                        self.write_status()
                    except OSError:
                        pass
                    next_status = time.monotonic() + 1.0
                if done:
                    return
        finally:
            if f is not None:
                f.close()
