"""Send jitter of the RSI emulator against a trivial echo responder.

Runs the emulator (in this process, on its thread) for ``--duration`` seconds; a responder in a
separate process (or a thread with ``--responder thread``, to see the effect of sharing the
GIL) answers every ``<Rob>`` with a zero correction. Prints the emulator's own send jitter
(send time − deadline) p50/p99/p99.9/max, late cycles and the packet interval the responder saw.

    .venv/bin/python benchmarks/emulator_jitter.py [--duration 20] [--cycle 4] [--rt] [--responder thread]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import socket
import sys
import threading
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from rsi_emulator import Emulator, EmulatorConfig  # noqa: E402

REPLY = (
    b'<Sen Type="ImFree"><AK A1="0.0000" A2="0.0000" A3="0.0000" A4="0.0000" A5="0.0000" A6="0.0000"/>'
    b"<IPOC>%s</IPOC></Sen>"
)


def responder(sock: socket.socket, stop_at: float, out) -> None:
    """Echo the IPOC of every <Rob> back to its source until ``stop_at`` (monotonic s)."""
    sock.settimeout(0.2)
    arrivals = []
    while time.monotonic() < stop_at:
        try:
            data, addr = sock.recvfrom(4096)
        except socket.timeout:
            continue
        arrivals.append(time.perf_counter_ns())
        i = data.find(b"<IPOC>")
        ipoc = data[i + 6 : data.find(b"</IPOC>", i)]
        sock.sendto(REPLY % ipoc, addr)
    sock.close()
    out.put(arrivals)


def _proc_main(port_q, out, stop_at) -> None:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port_q.put(s.getsockname()[1])
    responder(s, stop_at, out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=20.0, help="seconds (default 20)")
    ap.add_argument("--cycle", type=int, choices=(4, 12), default=4)
    ap.add_argument("--rt", action="store_true", help="try SCHED_FIFO for the RSI thread")
    ap.add_argument("--responder", choices=("process", "thread"), default="process")
    a = ap.parse_args()

    stop_at = time.monotonic() + a.duration + 1.5
    if a.responder == "process":
        port_q, out = mp.Queue(), mp.Queue()
        proc = mp.Process(target=_proc_main, args=(port_q, out, stop_at), daemon=True)
        proc.start()
        port = port_q.get(timeout=10)
    else:
        import queue

        out = queue.Queue()
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        threading.Thread(target=responder, args=(s, stop_at, out), daemon=True).start()

    cfg = EmulatorConfig(sensor_port=port, cycle_ms=a.cycle)
    emu = Emulator(cfg, realtime=a.rt)
    emu.start()
    emu.wait(a.duration)
    emu.stop(message="benchmark done")
    arrivals = np.array(out.get(timeout=10), dtype=np.int64)

    j, c = emu.jitter(), emu.counters()
    print(
        f"RSI emulator, {a.cycle} ms cycle, {a.duration:g} s, responder in a {a.responder}, "
        f"{os.cpu_count()} CPUs{', ' + emu.thread_notes if emu.thread_notes else ''}"
    )
    print(f"  stop: {emu.status} ({emu.stop_reason.message if emu.stop_reason else '-'})")
    print(f"  send jitter (send time - deadline), {j.samples} packets:")
    print(f"    p50 {j.p50_us:8.1f} us   p99 {j.p99_us:8.1f} us   p99.9 {j.p999_us:8.1f} us   max {j.max_us:8.1f} us")
    print(f"    over 0.5 ms: {j.over_500us}   over 1 ms: {j.over_1ms}   skipped ticks (overruns): {c.overruns}")
    print(
        f"  replies: on-time {c.on_time}, late cycles {c.late_cycles} (max Delay {c.max_delay}), "
        f"stale {c.stale}, rejected {c.rejected}"
    )
    if len(arrivals) > 2:
        iv = np.diff(arrivals) / 1e3
        dev = iv - a.cycle * 1000
        print(
            f"  packet interval at the responder: mean {iv.mean():.1f} us, |dev| p99 "
            f"{np.percentile(np.abs(dev), 99):.1f} us, max {np.abs(dev).max():.1f} us"
        )
    ok = emu.status != "stopped-error"
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
