"""``layla status``: a live view of the daemon (rich), or plain periodic lines when piped."""

from __future__ import annotations

import argparse
import math
import time

from .common import add_cell_option


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "status", help="live status of the daemon: course progress, speed, joints, RSI health, queue",
        description="Follow the daemon's status (published at 10 Hz). On a terminal a live view; "
                    "otherwise one line per --period seconds. Ctrl-C to leave.",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    add_cell_option(p)
    p.add_argument("--once", action="store_true", help="print one snapshot and exit")
    p.add_argument("--period", type=float, default=1.0, metavar="S", help="seconds between plain lines (default 1)")
    p.add_argument("--duration", type=float, metavar="S", help="stop following after S seconds")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S", help="seconds to wait for the daemon (default 5)")
    p.set_defaults(func=run)


def status_line(st) -> str:
    """One line for people: state, course progress, speeds, RSI health, queue."""
    cur = st.current
    parts = [f"{time.strftime('%H:%M:%S', time.localtime(st.time))} {st.state}{' (paused)' if st.paused else ''}"]
    if cur is not None:
        pct = 100.0 * min(max(cur.s / cur.length, 0.0), 1.0) if cur.length > 0 else 0.0
        parts.append(f"job {cur.job_id} L{cur.layer} C{cur.course} {cur.phase} {pct:5.1f}% "
                     f"v {cur.measured_speed * 1e3:6.1f}/{cur.planned_speed * 1e3:.1f} mm/s")
    r = st.rsi
    parts.append(f"RSI {'ok' if r.connected else 'DOWN'} p99 {r.latency_p99_us:.0f} µs late {r.robot_late} "
                 f"(daemon {r.late_replies}) gaps {r.ipoc_gaps} Delay {r.delay}")
    q = st.queue
    parts.append("queue " + (", ".join(f"{k} {v}" for k, v in q.items() if v) or "empty"))
    if st.fault:
        parts.append(f"FAULT{f' {st.fault_kind}' if st.fault_kind else ''}: {st.fault}")
    elif st.holding_reason:
        parts.append(f"holding: {st.holding_reason}")
    return " | ".join(parts)


def render(st):
    """The rich renderable of one status."""
    from rich.console import Group
    from rich.panel import Panel
    from rich.progress_bar import ProgressBar
    from rich.table import Table
    from rich.text import Text

    head = Text()
    head.append(f"cell {st.cell}  ", style="bold")
    colour = {"course": "green", "transfer": "cyan", "idle": "white", "stopping": "yellow",
              "disconnected": "red"}.get(st.state, "white")
    head.append(st.state + (" (paused)" if st.paused else ""), style=f"bold {colour}")
    head.append(f"   {st.message}")
    if st.fault:
        head.append(f"\nFAULT{f' {st.fault_kind}' if st.fault_kind else ''}: {st.fault}", style="bold red")
        if st.fault_kind:
            head.append(f"  (clear with: layla reset {st.fault_kind})")
    elif st.holding_reason:
        head.append(f"\nholding: {st.holding_reason}", style="bold yellow")
    head.append(f"\nplanner: {st.planner}")
    items = [head]
    cur = st.current
    if cur is not None:
        frac = min(max(cur.s / cur.length, 0.0), 1.0) if cur.length > 0 else 0.0
        t = Table.grid(padding=(0, 1))
        t.add_row(f"job {cur.job_id}: layer {cur.layer} course {cur.course} — {cur.phase}",
                  f"{cur.s * 1e3:7.1f} / {cur.length * 1e3:.1f} mm")
        t.add_row(ProgressBar(total=1.0, completed=frac, width=50), f"{100 * frac:5.1f} %")
        err = (cur.measured_speed - cur.planned_speed) / cur.planned_speed * 100 if cur.planned_speed else 0.0
        t.add_row(f"laydown speed: planned {cur.planned_speed * 1e3:.1f} mm/s, measured {cur.measured_speed * 1e3:.1f} mm/s",
                  f"{err:+.2f} %")
        items.append(Panel(t, title="course"))
    if st.q_act:
        jt = Table(show_header=True, header_style="bold", box=None)
        for c in ("axis", "actual °", "command °", "range", ""):
            jt.add_column(c)
        for i, (qa, qc, lo, hi) in enumerate(zip(st.q_act, st.q_cmd or st.q_act, st.lower, st.upper)):
            frac = (qa - lo) / (hi - lo) if hi > lo else 0.0
            near = min(qa - lo, hi - qa) < math.radians(5)
            jt.add_row(f"A{i + 1}", f"{math.degrees(qa):9.3f}", f"{math.degrees(qc):9.3f}",
                       f"{math.degrees(lo):.0f}…{math.degrees(hi):.0f}",
                       ProgressBar(total=1.0, completed=frac, width=30, complete_style="red" if near else "green"))
        items.append(Panel(jt, title="joints"))
    r = st.rsi
    rt = Table.grid(padding=(0, 2))
    rt.add_row("connected" if r.connected else Text("NOT CONNECTED", style="bold red"), f"packets {r.packets}",
               f"latency p50 {r.latency_p50_us:.0f} µs  p99 {r.latency_p99_us:.0f} µs  max {r.latency_max_us:.0f} µs",
               f"late {r.robot_late} (robot's count; daemon's {r.late_replies})", f"IPOC gaps {r.ipoc_gaps}", f"Delay {r.delay} (max {r.max_delay})")
    items.append(Panel(rt, title="RSI"))
    qt = Table(box=None, header_style="bold")
    for c in ("job", "layer", "course", "state", "reason"):
        qt.add_column(c, overflow="ellipsis", no_wrap=c != "reason")
    for j in st.jobs[:14]:
        qt.add_row(str(j.id), str(j.layer), str(j.course), j.state, j.reason[:90])
    counts = ", ".join(f"{k} {v}" for k, v in st.queue.items() if v) or "empty"
    items.append(Panel(qt, title=f"queue: {counts}"))
    return Group(*items)


def run(args) -> int:
    from layla_planner import bus
    from .common import load_cell_arg
    from layla_planner.messages import Empty, Status

    from .common import CommandError, is_terminal, make_console

    cell = load_cell_arg(args)
    keys = bus.Keys(cell.name)
    with bus.session(cell.zenoh, cell=cell.name, role="client") as s:
        try:
            st = bus.call(s, keys.cmd("status"), Empty(), Status, timeout=args.timeout)
        except bus.BusTimeout as e:
            raise CommandError(str(e), status=1) from None
        if args.once:
            if is_terminal():
                make_console().print(render(st))
            else:
                print(status_line(st))
            return 0
        latest = [st]
        sub = s.declare_subscriber(keys.status, lambda sample: latest.__setitem__(0, bus.unpack(sample.payload.to_bytes(), Status)))
        t_end = time.monotonic() + args.duration if args.duration else math.inf
        try:
            if is_terminal():
                from rich.live import Live

                with Live(render(latest[0]), console=make_console(), refresh_per_second=8) as live:
                    while time.monotonic() < t_end:
                        time.sleep(0.125)
                        live.update(render(latest[0]))
            else:
                while time.monotonic() < t_end:
                    print(status_line(latest[0]), flush=True)
                    time.sleep(args.period)
        except KeyboardInterrupt:
            pass
        finally:
            sub.undeclare()
    return 0
