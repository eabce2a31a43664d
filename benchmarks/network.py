"""The bus through a router: command round trip over mutual TLS vs the loopback peer default, and
how long a router restart interrupts the command plane.

A ``layla router`` (TLS, loopback) and a server process in client mode answering
``layla/bench/cmd/echo`` (the daemon's command plane, without a robot) run as subprocesses; this
process is the operator's client. Prints the round-trip median/p90 over ``--n`` requests for
each set-up, then kills the router (SIGKILL), starts it again and prints how long after the
new router started the first request was answered again.

    python benchmarks/network.py [--n 200]
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tests")]

SERVER = textwrap.dedent("""
    import json, sys, time
    from layla_planner import bus
    from layla_planner.cell import ZenohConfig
    cfg = ZenohConfig(**json.loads(sys.argv[1]))
    with bus.session(cfg, cell="bench", role="daemon", insecure=True) as s:
        q = bus.serve(s, bus.Keys("bench").cmd("echo"), lambda b: b)
        print("ready", flush=True)
        time.sleep(float(sys.argv[2]))
""")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def percentiles(xs: list[float]) -> str:
    xs = sorted(xs)
    return f"median {1e3 * xs[len(xs) // 2]:.2f} ms, p90 {1e3 * xs[int(0.9 * len(xs))]:.2f} ms"


def round_trips(cfg, n: int) -> list[float]:
    from layla_planner import bus

    key = bus.Keys("bench").cmd("echo")
    with bus.session(cfg, cell="bench", role="client") as s:
        bus.request(s, key, b"warm-up", timeout=30.0)
        out = []
        for _ in range(n):
            t0 = time.perf_counter()
            bus.request(s, key, b"x" * 200, timeout=10.0)
            out.append(time.perf_counter() - t0)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=200, help="requests per set-up (default 200)")
    args = ap.parse_args()
    from tlscerts import CertAuthority

    from layla_planner import bus
    from layla_planner.cell import ZenohConfig

    env = dict(os.environ, PYTHONPATH=str(REPO))
    work = Path(tempfile.mkdtemp(prefix="layla-net-bench-"))
    ca = CertAuthority(work)
    ca.issue("router", ["127.0.0.1"])
    ca.issue("server")
    ca.issue("client")
    (work / "router.toml").write_text(
        f'[zenoh]\ntls_ca = "{work / "ca.pem"}"\ntls_cert = "{work / "router.pem"}"\n'
        f'tls_key = "{work / "router-key.pem"}"\n'
    )
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"

    def tls(cn: str) -> dict:
        return dict(
            mode="client",
            connect=[ep],
            tls_ca=str(work / "ca.pem"),
            tls_cert=str(work / f"{cn}.pem"),
            tls_key=str(work / f"{cn}-key.pem"),
        )

    def start_router() -> subprocess.Popen:
        return subprocess.Popen(
            [sys.executable, "-m", "cli", "router", "--listen", ep, "--cell", str(work / "router.toml")],
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )

    import json

    procs = []
    try:
        # loopback peers (the default set-up)
        peer = subprocess.Popen(
            [sys.executable, "-c", SERVER, json.dumps({}), "600"], env=env, stdout=subprocess.PIPE, text=True
        )
        procs.append(peer)
        peer.stdout.readline()
        print(f"loopback peer (default):   {percentiles(round_trips(ZenohConfig(), args.n))}")
        peer.kill()
        # through a TLS router
        router = start_router()
        procs.append(router)
        srv = subprocess.Popen(
            [sys.executable, "-c", SERVER, json.dumps(tls("server")), "600"], env=env, stdout=subprocess.PIPE, text=True
        )
        procs.append(srv)
        srv.stdout.readline()
        client = ZenohConfig(**tls("client"))
        print(f"client → TLS router → server: {percentiles(round_trips(client, args.n))}")
        # router restart: how long until the command plane answers again
        key = bus.Keys("bench").cmd("echo")
        with bus.session(client, cell="bench", role="client") as s:
            bus.request(s, key, b"x", timeout=10.0)
            router.send_signal(signal.SIGKILL)
            router.wait()
            time.sleep(1.0)
            router = start_router()
            procs.append(router)
            t0 = time.perf_counter()
            while True:
                try:
                    bus.request(s, key, b"x", timeout=0.5)
                    break
                except bus.BusError:
                    if time.perf_counter() - t0 > 60:
                        print("router restart: no answer within 60 s")
                        return 1
            print(
                f"router restart: answered again {time.perf_counter() - t0:.2f} s after the new router was started "
                "(its start-up included)"
            )
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
