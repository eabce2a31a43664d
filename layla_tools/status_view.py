"""What the operator's status view shows, and where it comes from: the daemon's status as text
(rich, for the live view, ``layla status --once`` and the demo; one plain line for pipes), how
old it is, and the sources and commands behind it.

The Textual application (:mod:`layla_tools.status_app`) only lays these texts out and maps keys
to :class:`ClientCommands`; nothing here imports Textual. Ages are measured on the viewer's
monotonic clock from the moment a status *arrived*, not from the daemon's ``Status.time`` (the
two machines' clocks need not agree). Units on screen: mm, mm/s, s, %, µs.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from layla_planner.messages import Status

#: A status older than this (s, on the viewer's clock) means the daemon stopped answering: the
#: daemon publishes one every 0.1 s, so this is twenty missed ones.
SILENT_AFTER = 2.0

#: Job states that are a course's verdict, with their colours.
VERDICT_STYLE = {"done": "green", "deviated": "yellow", "failed": "bold red", "interrupted": "red", "cancelled": "dim"}
STATE_STYLE = {
    "course": "green",
    "transfer": "cyan",
    "idle": "white",
    "stopping": "yellow",
    "disconnected": "red",
    "fault": "bold red",
    "paused": "yellow",
}
#: The verbs the view sends (keys p, r, a).
VERBS = ("pause", "resume", "abort")


# --- age --------------------------------------------------------------------------------------


def fmt_age(age: float) -> str:
    """``age`` (s) for people: ``0.4 s`` below 10 s, whole seconds below 2 min, then minutes."""
    if age < 10.0:
        return f"{max(age, 0.0):.1f} s"
    if age < 120.0:
        return f"{age:.0f} s"
    return f"{age / 60.0:.0f} min"


@dataclass
class Seen:
    """The latest status and when it arrived (viewer's monotonic clock, s); ``status`` None: none yet."""

    status: "Status | None" = None
    arrived: float | None = None

    def age(self, now: float) -> float | None:
        return None if self.arrived is None else now - self.arrived

    def silent(self, now: float, after: float = SILENT_AFTER) -> bool:
        """No status for ``after`` seconds (or never one): the daemon is not answering."""
        a = self.age(now)
        return a is None or a > after


# --- text of one status -------------------------------------------------------------------------


def _counts(queue: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in queue.items() if v) or "empty"


def header_text(seen: Seen, now: float, after: float = SILENT_AFTER, snapshot: bool = False):
    """First line: cell, state, how old the status is; DAEMON SILENT (red) when it is too old.
    ``snapshot``: a status printed once, just received: its time of day instead of its age."""
    from rich.text import Text

    st = seen.status
    t = Text(no_wrap=True, overflow="ellipsis")
    if st is None:
        t.append(" DAEMON SILENT ", style="bold white on red")
        t.append(" no status received yet")
        return t
    t.append(f"cell {st.cell}  ", style="bold")
    t.append(
        st.state + (" (paused)" if st.paused and st.state != "paused" else ""), style=STATE_STYLE.get(st.state, "white")
    )
    age = seen.age(now)
    if snapshot:
        t.append(f"   at {time.strftime('%H:%M:%S', time.localtime(st.time))}", style="dim")
    elif seen.silent(now, after):
        t.append("  ")
        t.append(" DAEMON SILENT ", style="bold white on red")
        t.append(f" no status for {fmt_age(age)}", style="bold red")
    else:
        t.append(f"   updated {fmt_age(age)} ago", style="dim")
    return t


def state_text(seen: Seen, now: float, after: float = SILENT_AFTER, last_command: str = ""):
    """The daemon's message, fault or holding reason, the planner, the last command's answer."""
    from rich.text import Text

    st = seen.status
    t = Text(no_wrap=True, overflow="ellipsis")
    if st is None:
        return t
    silent = seen.silent(now, after)
    if st.fault:
        t.append(f"FAULT{f' {st.fault_kind}' if st.fault_kind else ''}: {st.fault}", style="bold red")
        if st.fault_kind:
            t.append(f"  (clear with: layla reset {st.fault_kind})")
    elif st.holding_reason:
        t.append(f"holding: {st.holding_reason}", style="bold yellow")
    else:
        t.append(st.message)
    t.append("\n")
    t.append("planner: " + ("unknown (daemon silent)" if silent else st.planner or "?"), style="dim" if silent else "")
    if st.inputs:  # the robot's <Di>: the interlock inputs (ToolReady, LaserReady)
        t.append("  inputs:")
        for name, v in st.inputs.items():
            t.append(f" {name} {v}", style="dim" if silent else ("green" if v == 1 else "bold red"))
    if last_command:
        t.append(f"   {last_command}", style="bold")
    return t


def speed_text(cur) -> str:
    """Planned and measured laydown speed (mm/s); the speed error only on the deposit, where
    the planned speed is the one the tow is laid at (approach and retract accelerate to it)."""
    line = f"speed planned {cur.planned_speed * 1e3:.1f} mm/s, measured {cur.measured_speed * 1e3:.1f} mm/s"
    if cur.phase == "deposit" and cur.planned_speed > 0:
        line += f", error {(cur.measured_speed - cur.planned_speed) / cur.planned_speed * 100:+.2f} %"
    return line


def course_fraction(cur) -> float:
    return min(max(cur.s / cur.length, 0.0), 1.0) if cur.length > 0 else 0.0


def fmt_span(t: float) -> str:
    """A duration (s) as people read it: ``42.3 s``, ``3 min 05 s``, ``2 h 07 min``."""
    t = max(float(t), 0.0)
    if t < 60.0:
        return f"{t:.1f} s"
    m = int(t // 60)
    if m < 60:
        return f"{m} min {int(t - 60 * m):02d} s"
    return f"{m // 60} h {m % 60:02d} min"


def layer_text(st) -> str:
    """What is left of the layer (``Status.layer_left``): courses and time, ≈ and how many
    courses are not planned yet where the figure is an estimate; '' when none."""
    left = getattr(st, "layer_left", None) if st is not None else None
    if left is None:
        return ""
    n = left.courses
    text = f"layer {left.layer}: {n} course{'s' if n != 1 else ''}, "
    if left.estimated:
        return text + f"≈{fmt_span(left.time_left)} left ({left.estimated} not planned)"
    return text + f"{fmt_span(left.time_left)} left"


def course_text(st, bar_width: int = 40):
    """The current course: what, phase, where along the deposit, time left, speeds, laser."""
    from rich.text import Text

    cur = st.current if st is not None else None
    layer = layer_text(st)
    if cur is None:
        t = Text("no course playing" + (f" ({st.state})" if st is not None else ""), style="dim")
        if layer:
            t.append("\nnext " + layer)
        return t
    frac = course_fraction(cur)
    t = Text(no_wrap=True, overflow="ellipsis")
    t.append(f"job {cur.job_id}  layer {cur.layer} course {cur.course}  ", style="bold")
    t.append(cur.phase, style="bold cyan" if cur.phase == "deposit" else "cyan")
    t.append(f"  {cur.s * 1e3:.1f} / {cur.length * 1e3:.1f} mm\n")
    done = int(round(frac * bar_width))
    t.append("━" * done, style="green")
    t.append("━" * (bar_width - done), style="grey30")
    t.append(f" {100 * frac:5.1f} %")
    if cur.time_left is not None:
        t.append(f"   {max(cur.time_left, 0.0):.1f} s left in course")
    t.append("\n" + speed_text(cur) + "\n")
    t.append(f"laser set-point {100 * cur.laser:.0f} %")
    if layer:
        t.append("   " + layer)
    return t


def rsi_text(seen: Seen, now: float, after: float = SILENT_AFTER):
    """The RSI link as the robot saw it: late cycles (its Delay), IPOC gaps, reply latency."""
    from rich.text import Text

    st = seen.status
    t = Text("RSI ", style="bold", no_wrap=True, overflow="ellipsis")
    if st is None:
        return t
    r = st.rsi
    if seen.silent(now, after):
        t.append("link unknown (daemon silent)", style="bold red")
        t.append(f", last: late {r.robot_late}, IPOC gaps {r.ipoc_gaps}", style="dim")
        return t
    t.append("connected" if r.connected else "NOT CONNECTED", style="green" if r.connected else "bold red")
    t.append(f"  robot-late {r.robot_late}", style="bold red" if r.robot_late else "")
    t.append(f" (daemon {r.late_replies})  IPOC gaps {r.ipoc_gaps}", style="")
    t.append(f"  Delay {r.delay}/{r.max_delay}  p99 {r.latency_p99_us:.0f} µs")
    return t


def _verdict(j) -> str:
    """A job's reason as shown in the queue: for a deviated course what deviated."""
    why = j.reason
    if j.state == "deviated" and why.startswith("done with deviations: "):
        why = why[len("done with deviations: ") :]
    return why


def queue_table(st, rows: int = 4):
    """The courses around now: the last finished ones with their verdict (done / deviated with
    what / failed, why), then the next ones, at most ``rows``."""
    from rich.table import Table
    from rich.text import Text

    t = Table(box=None, padding=(0, 1), show_header=True, header_style="bold", expand=True)
    t.add_column("job", justify="right", no_wrap=True)
    t.add_column("course", no_wrap=True)
    t.add_column("state", no_wrap=True)
    t.add_column("verdict / reason", no_wrap=True, overflow="ellipsis", ratio=1)
    if st is None:
        return t
    # Status.jobs: the unfinished ones in laying order, then the finished ones, oldest first
    final = [j for j in st.jobs if j.state in VERDICT_STYLE]
    live = [j for j in st.jobs if j.state not in VERDICT_STYLE]
    n_final = min(len(final), max(rows - len(live), (rows + 1) // 2))
    shown = (final[-n_final:] if n_final else []) + live[: rows - n_final]
    for j in shown:
        t.add_row(
            str(j.id), f"L{j.layer} C{j.course}", Text(j.state, style=VERDICT_STYLE.get(j.state, "cyan")), _verdict(j)
        )
    return t


def queue_title(st) -> str:
    return "queue: " + (_counts(st.queue) if st is not None else "?")


def events_text(st, n: int = 3):
    """The daemon's last ``n`` events, newest last: clock time, kind, message."""
    from rich.text import Text

    t = Text(no_wrap=True, overflow="ellipsis")
    evs = list(st.events)[-n:] if st is not None else []
    if not evs:
        t.append("no events yet", style="dim")
    for k, e in enumerate(evs):
        if k:
            t.append("\n")
        bad = e.kind in (
            "fault",
            "course-failed",
            "course-interrupted",
            "rejected",
            "plan-failed",
            "abort-refused",
            "stop-collision",
        )
        t.append(f"{time.strftime('%H:%M:%S', time.localtime(e.time))} ")
        t.append(e.kind, style="bold red" if bad else "bold")
        t.append(f" {e.message}")
    return t


def status_line(st) -> str:
    """One line for pipes: state, course progress, speeds, RSI health, queue, planners."""
    cur = st.current
    parts = [f"{time.strftime('%H:%M:%S', time.localtime(st.time))} {st.state}{' (paused)' if st.paused else ''}"]
    if cur is not None:
        parts.append(
            f"job {cur.job_id} L{cur.layer} C{cur.course} {cur.phase} {100 * course_fraction(cur):5.1f}%"
            + (f" {max(cur.time_left, 0.0):.1f} s left" if cur.time_left is not None else "")
            + f" v {cur.measured_speed * 1e3:6.1f}/{cur.planned_speed * 1e3:.1f} mm/s laser {100 * cur.laser:.0f}%"
        )
    if layer_text(st):
        parts.append(layer_text(st))
    r = st.rsi
    parts.append(
        f"RSI {'ok' if r.connected else 'DOWN'} p99 {r.latency_p99_us:.0f} µs late {r.robot_late} "
        f"(daemon {r.late_replies}) gaps {r.ipoc_gaps} Delay {r.delay}"
    )
    parts.append("queue " + _counts(st.queue))
    if st.planners:  # the planner processes serving the cell (a farm: several)
        parts.append("planners " + ", ".join(st.planners))
    elif st.planner.startswith("unreachable"):
        parts.append("planner unreachable")
    if st.inputs:
        parts.append("inputs " + " ".join(f"{n}={v}" for n, v in st.inputs.items()))
    if st.fault:
        parts.append(f"FAULT{f' {st.fault_kind}' if st.fault_kind else ''}: {st.fault}")
    elif st.holding_reason:
        parts.append(f"holding: {st.holding_reason}")
    return " | ".join(parts)


def render(st):
    """A rich renderable of one status (``layla status --once`` on a terminal, the demo's view)."""
    from rich.console import Group
    from rich.panel import Panel

    seen = Seen(st, 0.0)  # just received
    return Group(
        header_text(seen, 0.0, snapshot=True),
        state_text(seen, 0.0),
        Panel(course_text(st), title="course"),
        rsi_text(seen, 0.0),
        Panel(queue_table(st, rows=8), title=queue_title(st)),
        Panel(events_text(st, 5), title="events"),
    )


# --- where statuses come from ---------------------------------------------------------------------


class StatusSource(Protocol):
    def next(self, timeout: float):
        """A status newer than the last one returned, or None if none came within ``timeout`` s."""

    def close(self) -> None: ...


def every_cell(session, timeout: float = 2.0) -> list[tuple[str, Status, list[str]]]:
    """``(cell name, status, planners)`` of every daemon that answers on the bus (the router's
    cells) within ``timeout`` s, by name; ``planners``: the planner processes alive for that cell
    (``<host>-<pid>``). An answer that is not a Status is left out."""
    from layla_planner import bus
    from layla_planner.messages import Empty, Status

    out = []
    for key, raw in bus.request_all(session, bus.EVERY_CELL_STATUS, bus.pack(Empty()), timeout):
        try:
            out.append((key.split("/")[1], bus.unpack(raw, Status)))
        except bus.BusDecodeError:
            continue
    return [(name, st, bus.alive(session, bus.Keys(name).planners)) for name, st in sorted(out, key=lambda x: x[0])]


def cells_table(cells: list[tuple[str, Status, list[str]]]) -> list[str]:
    """One line per cell: its name, padded, :func:`status_line` (state, course, RSI, queue) and
    the planners that serve it."""
    w = max((len(name) for name, _, _ in cells), default=4)
    return [
        f"{name:<{w}}  {status_line(st)} | " + (f"planners {', '.join(pl)}" if pl else "NO PLANNER")
        for name, st, pl in cells
    ]


class BusStatusSource:
    """The statuses the cell's daemon publishes (``layla/<cell>/status``, 10 Hz); when none comes
    for a while, one ``status`` query (short timeout) before saying there is none — so a lost
    subscription is not taken for a silent daemon. ``session``: an open Zenoh session to use
    (else one is opened and closed with this source)."""

    def __init__(self, cell, session=None, query_timeout: float = 0.5) -> None:
        from layla_planner import bus

        self.cell = cell
        self.keys = bus.Keys(cell.name)
        self.query_timeout = query_timeout
        self._own = session is None
        self.session = bus.open_session(cell.zenoh, cell=cell.name, role="client") if session is None else session
        self._cond = threading.Condition()
        self._latest: Status | None = None
        self._seq = 0
        self._given = 0
        self._sub = self.session.declare_subscriber(self.keys.status, self._on_sample)

    def _on_sample(self, sample) -> None:
        from layla_planner import bus
        from layla_planner.messages import Status

        try:
            st = bus.unpack(sample.payload.to_bytes(), Status)
        except Exception:
            return  # not a status we understand: as if none came
        with self._cond:
            self._latest, self._seq = st, self._seq + 1
            self._cond.notify_all()

    def query(self, timeout: float):
        """Ask the daemon for its status now (None: no answer within ``timeout`` s)."""
        from layla_planner import bus
        from layla_planner.messages import Empty, Status

        try:
            return bus.call(self.session, self.keys.cmd("status"), Empty(), Status, timeout=timeout)
        except bus.BusError:
            return None

    def next(self, timeout: float):
        with self._cond:
            if self._cond.wait_for(lambda: self._seq > self._given, timeout):
                self._given = self._seq
                return self._latest
        return self.query(self.query_timeout)

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass
        if self._own:
            self.session.close()


# --- what the keys send -------------------------------------------------------------------------------


class ClientCommands:
    """``pause``, ``resume``, ``abort`` as ``layla pause/resume/abort`` send them: a signed
    :class:`~layla_planner.messages.Command` through :func:`layla_tools.client.call`.
    ``transport``: the function that sends it (default ``client.call``; tests pass a double)."""

    def __init__(self, cell, timeout: float = 5.0, session=None, transport: Callable | None = None) -> None:
        from . import client

        self.cell, self.timeout, self.session = cell, timeout, session
        self.transport = transport or client.call

    def send(self, verb: str) -> str:
        """Send ``verb``; the daemon's answer (raises :class:`~layla_tools.client.ClientError`)."""
        from layla_planner.messages import Command

        from .client import signed

        if verb not in VERBS:
            raise ValueError(f"the status view sends only {', '.join(VERBS)}, not {verb!r}")
        return self.transport(self.cell, verb, signed(self.cell, Command()), self.timeout, session=self.session).message


# --- plain lines -----------------------------------------------------------------------------------------


def plain_lines(
    source,
    period: float = 1.0,
    duration: float | None = None,
    after: float = SILENT_AFTER,
    clock: Callable[[], float] = time.monotonic,
) -> Iterator[str]:
    """One line every ``period`` s for ``duration`` s (None: until the caller stops): the latest
    status (:func:`status_line`) with its age, or ``DAEMON SILENT`` when it is older than ``after``."""
    seen = Seen()
    t_end = clock() + duration if duration else None
    next_line = clock()
    while t_end is None or clock() < t_end:
        st = source.next(timeout=max(min(next_line - clock(), 0.5), 0.01))
        if st is not None:
            seen = Seen(st, clock())
        now = clock()
        if now < next_line:
            continue
        next_line = now + period
        if seen.status is None:
            yield "DAEMON SILENT: no status received yet"
        elif seen.silent(now, after):
            yield f"DAEMON SILENT: no status for {fmt_age(seen.age(now))} | last: {status_line(seen.status)}"
        else:
            yield status_line(seen.status)
