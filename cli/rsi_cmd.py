"""``layla rsi listen``: check the RSI link without moving the robot."""

from __future__ import annotations

import argparse

from .main import USER_ERRORS

from .common import add_cell_option

LISTEN_DESCRIPTION = """\
Bind the RSI port and answer every <Rob> packet of the robot at once with zero corrections
(AK A1..A6 = 0 with the configured sensor type: in absolute correction mode the robot stays
where RSI started), the Stop flag 0 and the laser set-point 0. Once per second it prints the
packet rate and IPOC step (4 ms at #IPO_FAST), the robot's Delay (late cycles it counts) and
the reply latency of this machine. The robot does not move. It warns when the robot counts
replies as late although they left in time: the controller rejects them (sensor type or
receive elements differ from its Ethernet configuration). At the end (--duration, Ctrl-C) it
sends <Stop>1</Stop>, which ends RSI_MOVECORR() in the LayLa KRL program cleanly.
Run it instead of the daemon (they share the port): start it first, then the KRL program.

When the robot stops sending it names the likely reason (the RSI emulator's exact reason when
one runs on this machine: its status file; otherwise from the link: a Delay at the Timeout).
--skip-every N leaves every N-th packet unanswered (one late cycle, never two in a row; the
robot holds its zero correction): it tells whether the controller's Timeout counts late cycles
in a row (RSI keeps running past Timeout skipped replies) or cumulatively (RSI stops after
Timeout of them) - see docs/bringup.md."""

LISTEN_EPILOG = """\
examples:
  layla rsi listen --cell /etc/layla/cell.toml                 # until Ctrl-C
  layla rsi listen --cell cell.toml --duration 60
  layla rsi listen --rsi-config krl/layla_rsi_ethernet.xml     # port and type from the XML
  layla rsi listen --cell cell.toml --skip-every 10 --duration 20   # how does the Timeout count?
exit status: 0 packets were answered and accepted, 1 no packets / replies rejected / RSI ended
without our Stop flag, 2 usage error (e.g. the port is in use: is the daemon running?)"""


def register(subparsers) -> None:
    USER_ERRORS.append(("layla_kuka.rsi_config", "RsiConfigError"))
    p = subparsers.add_parser(
        "rsi",
        help="RSI link tools ('layla rsi listen': check packets without motion)",
        description="Tools for the RSI link to the robot controller.",
    )
    sub = p.add_subparsers(title="commands", metavar="COMMAND", dest="rsi_command")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    q = sub.add_parser(
        "listen",
        help="answer the robot with zero corrections and print rate, Delay, latency",
        description=LISTEN_DESCRIPTION,
        epilog=LISTEN_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_cell_option(q)
    q.add_argument(
        "--rsi-config",
        metavar="FILE.xml",
        help="take port, sensor type and receive elements from this RSI Ethernet configuration "
        "(default: the one 'layla krl export' writes for the cell)",
    )
    q.add_argument("--host", help="address to bind (default: the cell's rsi.listen_host)")
    q.add_argument("--port", type=int, help="UDP port (default: the cell's rsi.listen_port)")
    q.add_argument("--sensor-type", metavar="TYPE", help="send this <Sen Type> instead of the configured one")
    q.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    q.add_argument("--no-stop", action="store_true", help="do not send the Stop flag at the end")
    q.add_argument(
        "--skip-every",
        type=int,
        metavar="N",
        default=None,
        help="leave every N-th packet unanswered (N >= 2): tells whether the Timeout counts late cycles "
        "in a row or cumulatively",
    )
    q.add_argument("--quiet", "-q", action="store_true", help="no line per second, only events and the summary")
    q.set_defaults(func=run_listen)


def _percentiles(lat_ns: list[int]) -> tuple[float, float, float]:
    if not lat_ns:
        return 0.0, 0.0, 0.0
    s = sorted(lat_ns)
    n = len(s)
    return s[n // 2] / 1e3, s[min(n - 1, int(n * 0.99))] / 1e3, s[-1] / 1e3


class Listener:
    """Answers ``<Rob>`` packets with zero corrections and keeps the figures (no socket here)."""

    #: Packets in a row whose Delay grew by the cycles since the previous one although we
    #: answered it: the replies are not accepted (at most; fewer with a small Timeout).
    REJECT_AFTER = 20

    def __init__(
        self, reply, cycle_ms: int, out, timeout: int = 100, skip_every: int | None = None, port: int | None = None
    ) -> None:
        self.reply = reply
        self.timeout = timeout
        self.skip_every = skip_every
        self.skipped = 0
        self.port = port
        self.silent = False
        self.cycle_ms = cycle_ms
        self.out = out
        self.reject_after = max(3, min(self.REJECT_AFTER, timeout - 2))
        self.robot = None
        self.stop = False
        self.stop_sent = False
        self.total = self.malformed = self.foreign = self.late = self.gaps = 0
        self.first_ipoc = self.last_ipoc = None
        self.last_delay = self.max_delay = 0
        self.rising = 0
        self.rejected = False
        self.last_rx: float | None = None
        self.lat: list[int] = []
        self.win_lat: list[int] = []
        self.win_n = 0
        self.win_steps: set[int] = set()

    def say(self, text: str) -> None:
        print(text, file=self.out, flush=True)

    def handle(self, data: bytes, addr, t_rx: int, now: float, parse_rob, parse_error):
        """The reply to send (bytes) or None."""
        try:
            pkt = parse_rob(data)
        except parse_error as e:
            self.malformed += 1
            if self.malformed <= 3:
                self.say(f"ignored a malformed packet from {addr[0]}:{addr[1]}: {e}")
            return None
        if self.robot is None:
            self.robot = addr
            self.first_ipoc = pkt.ipoc
            self.say(
                f"robot connected from {addr[0]}:{addr[1]}: IPOC {pkt.ipoc}, AIPos "
                + " ".join(f"{v:g}" for v in pkt.aipos)
                + (f", Delay {pkt.delay}" if pkt.delay else "")
            )
        elif addr != self.robot:
            self.foreign += 1
            return None
        stop = self.stop and self.reply.has_stop
        if self.skip_every and not stop and (self.total + self.skipped + 1) % self.skip_every == 0:
            self.skipped += 1  # no reply: one late cycle for the robot (it holds the zero correction)
            self.last_ipoc, self.last_delay = pkt.ipoc, pkt.delay or 0
            self.max_delay = max(self.max_delay, self.last_delay)
            self.last_rx = now
            return None
        out = self.reply.format(pkt.ipoc, (0.0,) * 6, stop=stop)
        self.stop_sent = self.stop_sent or stop
        self.total += 1
        self.win_n += 1
        self.last_rx = now
        cycles = 1
        if self.last_ipoc is not None:
            step = pkt.ipoc - self.last_ipoc
            self.win_steps.add(step)
            if step != self.cycle_ms:
                self.gaps += 1
            cycles = max(1, step // self.cycle_ms)
        self.last_ipoc = pkt.ipoc
        d = pkt.delay or 0
        # Delay counts the cycles since the last accepted reply (packets the robot skipped too)
        self.rising = self.rising + 1 if d > 0 and d == self.last_delay + cycles else 0
        if d == 0 and self.rejected:  # accepted again: they were late (host, network), not rejected
            self.rejected = False
            self.say(
                "Delay is back to 0: the robot accepts our replies again (they were late, not rejected); "
                "see the latency figures"
            )
        self.last_delay = d
        self.max_delay = max(self.max_delay, d)
        return out

    def sent(self, lat_ns: int) -> None:
        self.lat.append(lat_ns)
        self.win_lat.append(lat_ns)
        if lat_ns > self.cycle_ms * 1_000_000:
            self.late += 1
        if self.rising >= self.reject_after and not self.rejected:
            self.warn_rejected()

    def warn_rejected(self) -> None:
        """Say that the robot does not accept our replies, and what to check."""
        self.rejected = True
        r = self.reply
        within = max(self.lat[-max(self.rising, 1) :]) / 1e3 if self.lat else 0.0
        self.say(
            f"WARNING: the robot does not accept our replies: its Delay rose to {self.last_delay}, one more "
            f"every cycle for {self.rising} packets, although each reply left within {within:.0f} us. Either "
            f'it rejects them - check that its Ethernet configuration has SENTYPE "{r.sensor_type}" (we '
            f'send <Sen Type="{r.sensor_type}">) and the RECEIVE elements we send '
            f"({', '.join(e.tag for e in r.config.receive)}); 'layla krl check' compares the files - or they "
            f"reach it too late (network: see docs/bringup.md)"
        )

    def on_silence(self) -> None:
        """The robot stopped sending (not after our Stop flag)."""
        from layla_kuka.rsi_stop import explain_silence, read_emulator_status

        self.silent = True
        if not self.rejected and self.rising >= 3:
            self.warn_rejected()
        self.say(
            f"the robot stopped sending after {self.total} packets (last Delay {self.last_delay}): RSI ended "
            f"or stopped with an error - see the pendant's message window"
        )
        emu = read_emulator_status(self.port) if self.port is not None else None
        why = explain_silence(last_delay=self.last_delay, timeout=self.timeout, stop_sent=self.stop_sent, emulator=emu)
        self.say(f"stop reason{' (RSI emulator)' if emu and emu.get('stop') else ''}: {why}")

    def timeout_verdict(self) -> str | None:
        """With ``skip_every``: how the controller's Timeout counts, as far as this run tells."""
        if not self.skip_every or not self.skipped:
            return None
        if self.silent and not self.stop_sent and self.max_delay < self.timeout:
            return (
                f"the robot stopped after {self.skipped} skipped replies, never {self.max_delay + 1} late cycles "
                f"in a row (Timeout {self.timeout}): the Timeout counts late cycles CUMULATIVELY "
                f"(rsi-emulator --timeout-mode cumulative)"
            )
        if not self.silent and self.skipped >= self.timeout:
            return (
                f"{self.skipped} skipped replies, at most {self.max_delay} in a row, and RSI kept running "
                f"(Timeout {self.timeout}): the Timeout counts CONSECUTIVE late cycles "
                f"(rsi-emulator --timeout-mode consecutive)"
            )
        return (
            f"{self.skipped} skipped replies (Timeout {self.timeout}): not enough to tell how the Timeout counts; "
            f"run longer than Timeout x N packets"
        )

    def report(self, t: float) -> None:
        if self.robot is None:
            self.say(f"{t:7.1f} s  no packet yet")
        elif self.win_n:
            p50, p99, mx = _percentiles(self.win_lat)
            steps = "/".join(str(s) for s in sorted(self.win_steps)) or "-"
            self.say(
                f"{t:7.1f} s  {self.win_n:4d} packets/s  IPOC step {steps} ms  gaps {self.gaps}  "
                f"Delay {self.last_delay} (max {self.max_delay})  reply latency p50 {p50:.0f} p99 {p99:.0f} "
                f"max {mx:.0f} us"
            )
        self.win_lat, self.win_n, self.win_steps = [], 0, set()

    def summary(self, interrupted: bool) -> str:
        p50, p99, mx = _percentiles(self.lat)
        span = ((self.last_ipoc - self.first_ipoc) / 1000.0) if self.first_ipoc is not None else 0.0
        return (
            f"layla rsi listen: {self.total} packets answered over {span:.1f} s of IPOC, {self.gaps} IPOC gaps, "
            f"max Delay {self.max_delay}, {self.late} replies later than {self.cycle_ms} ms; reply latency p50 "
            f"{p50:.0f} p99 {p99:.0f} max {mx:.0f} us; {self.malformed} malformed, {self.foreign} from other "
            f"addresses" + ("; interrupted" if interrupted else "")
        )


def run_listen(args, out=None) -> int:
    import signal
    import socket
    import sys
    import threading
    import time

    from layla_kuka.rsi import RsiParseError, parse_rob
    from layla_kuka.rsi_config import ReplyFormat, ethernet_config_for_cell, parse_ethernet_config
    from .common import load_cell_arg

    from .common import CommandError

    out = out if out is not None else sys.stdout
    cell = load_cell_arg(args)
    if args.rsi_config:
        eth = parse_ethernet_config(args.rsi_config)
        host = args.host or eth.ip_number
    else:
        eth = ethernet_config_for_cell(cell, sensor_ip="0.0.0.0")
        host = args.host or cell.rsi.listen_host
    if args.sensor_type:
        eth = eth.replace(sentype=args.sensor_type)
    port = args.port if args.port is not None else eth.port
    if args.duration is not None and args.duration <= 0:
        raise CommandError("--duration must be > 0")
    if args.skip_every is not None and args.skip_every < 2:
        raise CommandError("--skip-every must be >= 2")
    lst = Listener(
        ReplyFormat(eth), cell.rsi.cycle_ms, out, cell.rsi.timeout_packets, skip_every=args.skip_every, port=port
    )
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((host, port))
    except OSError as e:
        sock.close()
        raise CommandError(f"cannot bind {host}:{port}: {e.strerror or e} (is the daemon running on it?)") from None
    sock.settimeout(0.05)
    lst.say(
        f"layla rsi listen: waiting for the robot on {host}:{port} (UDP); replying zero corrections with "
        f'<Sen Type="{lst.reply.sensor_type}">, {lst.cycle_ms} ms cycle expected'
    )

    def on_term(signum, frame):
        raise KeyboardInterrupt

    main_thread = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGTERM, on_term) if main_thread else None
    t0 = time.monotonic()
    t_end = t0 + args.duration if args.duration is not None else None
    next_report = t0 + 1.0
    interrupted = False
    silent_reported = False
    pc = time.perf_counter_ns
    try:
        while True:
            try:
                now = time.monotonic()
                if t_end is not None and now >= t_end:
                    if lst.stop or lst.robot is None or args.no_stop or not lst.reply.has_stop:
                        break
                    lst.stop, t_end = True, now + 2.0  # time for the Stop flag to end RSI
                try:
                    data, addr = sock.recvfrom(65535)
                except (socket.timeout, BlockingIOError):
                    data = None
                except OSError:  # e.g. ICMP port unreachable reported on the socket
                    data = None
                if data is not None:
                    t_rx = pc()
                    r = lst.handle(data, addr, t_rx, time.monotonic(), parse_rob, RsiParseError)
                    if r is not None:
                        sock.sendto(r, addr)
                        lst.sent(pc() - t_rx)
                now = time.monotonic()
                if lst.last_rx is not None and now - lst.last_rx > 0.5 and not silent_reported:
                    silent_reported = True
                    if lst.stop_sent:
                        lst.say(f"RSI ended by our Stop flag after {lst.total} packets")
                        break
                    lst.on_silence()
                if now >= next_report:
                    if not args.quiet:
                        lst.report(now - t0)
                    next_report += 1.0
            except KeyboardInterrupt:
                if interrupted or lst.robot is None or args.no_stop or not lst.reply.has_stop or silent_reported:
                    interrupted = True
                    break
                interrupted = True
                lst.stop, t_end = True, time.monotonic() + 2.0
    finally:
        sock.close()
        if main_thread:
            signal.signal(signal.SIGTERM, old)
    if lst.stop_sent and not silent_reported and lst.last_rx is not None and time.monotonic() - lst.last_rx > 0.2:
        silent_reported = True
        lst.say(f"RSI ended by our Stop flag after {lst.total} packets")
    lst.say(lst.summary(interrupted))
    verdict = lst.timeout_verdict()
    if verdict:
        lst.say(f"layla rsi listen: {verdict}")
    if lst.total == 0:
        lst.say(
            f"layla rsi listen: no packet from the robot on {host}:{port}: check the cable and the RSI "
            f"interface, IP_NUMBER and PORT in the controller's Ethernet configuration, the firewall, and "
            f"that the KRL program reached RSI_ON"
        )
        return 1
    if lst.rejected:
        lst.say("layla rsi listen: the controller rejected our replies (see the warning above)")
        return 1
    if silent_reported and not lst.stop_sent:
        return 1
    if lst.stop and not lst.reply.has_stop:
        lst.say("layla rsi listen: the configuration has no Stop element: end the KRL program on the pendant")
    return 0
