"""The ``rsi-emulator`` command line (console script and ``python -m rsi_emulator``)."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

SCRIPT = Path(sys.executable).parent / "rsi-emulator"
#: the console script if installed, else the module
COMMAND = [str(SCRIPT)] if SCRIPT.exists() else [sys.executable, "-m", "rsi_emulator"]


def run(*args: str, timeout: float = 20.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rsi_emulator", *args], capture_output=True, text=True, timeout=timeout
    )


def listener() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def test_help_describes_the_options():
    r = run("--help")
    assert r.returncode == 0
    for opt in (
        "--sensor HOST:PORT",
        "--cycle {4,12}",
        "--sensor-type",
        "--holdon, --no-holdon",
        "--timeout N",
        "--start A1 A2 A3 A4 A5 A6",
        "--precision N",
        "--log FILE.csv",
        "--drop-in P",
        "--estop-at S",
        "exit status: 0 RSI ended cleanly",
    ):
        assert opt in r.stdout
    assert "default 127.0.0.1:49152" in r.stdout


@pytest.mark.parametrize(
    "args, message",
    [
        (["--cycle", "5"], "invalid choice: 5"),
        (["--sensor", "localhost:x"], "expected HOST:PORT"),
        (["--drop-in", "2"], "probability must be in [0, 1]"),
        (["--axiscorr-lower", "1", "0", "0", "0", "0", "0"], "AXISCORR window of A1 [1.0, 95.0] must contain 0"),
        (["--cell", "/nonexistent/cell.toml"], "--cell"),
        (["--timeout-mode", "sometimes"], "invalid choice"),
    ],
)
def test_usage_errors_exit_2(args, message):
    r = run(*args)
    assert r.returncode == 2 and message in r.stderr


def test_start_outside_the_limits_cannot_start():
    r = run("--start", "0", "0", "90", "0", "90", "0", "--no-rt")
    assert r.returncode == 2 and "cannot start: start position A2=0.0° is outside" in r.stderr


@pytest.mark.skipif(not SCRIPT.exists(), reason="console script not installed")
def test_console_script_timeout_is_an_error_exit():
    with listener() as s:
        r = subprocess.run(
            [str(SCRIPT), "--sensor", f"127.0.0.1:{s.getsockname()[1]}", "--timeout", "5", "--no-rt"],
            capture_output=True,
            text=True,
            timeout=20,
        )
    assert r.returncode == 1
    assert re.search(r"robot 0\.0\.0\.0:\d+ -> sensor 127\.0\.0\.1:\d+, 4 ms, Type ImFree, Timeout 5", r.stdout)
    assert (
        "RSI stopped with an error: RSI timeout: 5 consecutive cycles without an on-time reply (Timeout 5)" in r.stderr
    )


def test_run_with_status_log_and_stop_flag(tmp_path):
    csv = tmp_path / "run.csv"
    with listener() as s:
        s.settimeout(10)
        seen = []

        def respond():  # answer every packet; after 1.3 s of packets send <Stop>1</Stop>
            try:
                while True:
                    data, addr = s.recvfrom(4096)
                    ipoc = re.search(rb"<IPOC>(\d+)</IPOC>", data).group(1).decode()
                    seen.append(int(ipoc))
                    stop = "<Stop>1</Stop>" if len(seen) >= 325 else ""
                    s.sendto(
                        f'<Sen Type="ImFree"><AK A1="0.0" A2="0.0" A3="0.0" A4="0.0" A5="0.0" A6="0.0"/>'
                        f"<IPOC>{ipoc}</IPOC>{stop}</Sen>".encode(),
                        addr,
                    )
            except OSError:
                pass

        t = threading.Thread(target=respond, daemon=True)
        t.start()
        r = subprocess.run(
            [*COMMAND, "--sensor", f"127.0.0.1:{s.getsockname()[1]}", "--log", str(csv), "--ipoc", "1000", "--no-rt"],
            capture_output=True,
            text=True,
            timeout=30,
        )
    assert r.returncode == 0, r.stderr
    status = [l for l in r.stdout.splitlines() if re.match(r"\s+\d+\.\d s ", l)]
    assert len(status) >= 2  # one per second, and a final one
    assert re.search(r"running\s+IPOC \d+ D \d+ \| sent \d+ on-time \d+", status[0])
    assert "AIPos 90.0000 -59.6000 59.6000 0.0000 90.0000 0.0000" in status[0]  # the reference cell's home
    assert "RSI stopped: RSI ended by the sensor (<Stop>1</Stop> answering IPOC" in r.stdout
    rows = csv.read_text().splitlines()
    assert rows[0].startswith("ipoc,t_s,cmd_A1") and rows[1].startswith("1000,0.000,90.000000,-59.600000")
    assert len(rows) - 1 >= len(seen)


def test_ctrl_c_exits_cleanly():
    with listener() as s:
        s.settimeout(15)
        p = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "rsi_emulator",
                "--sensor",
                f"127.0.0.1:{s.getsockname()[1]}",
                "--timeout",
                "1000000",
                "--no-rt",
                "-q",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            s.recvfrom(4096)  # it is running
            time.sleep(0.2)
            p.send_signal(signal.SIGINT)
            out, err = p.communicate(timeout=10)
        finally:
            if p.poll() is None:
                p.kill()
    assert p.returncode == 0, err
    assert "RSI stopped: interrupted" in out and "send jitter p50" in out


def test_sigterm_exits_cleanly():
    with listener() as s:
        s.settimeout(15)
        p = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "rsi_emulator",
                "--sensor",
                f"127.0.0.1:{s.getsockname()[1]}",
                "--timeout",
                "1000000",
                "--no-rt",
                "-q",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            s.recvfrom(4096)
            os.kill(p.pid, signal.SIGTERM)
            out, err = p.communicate(timeout=10)
        finally:
            if p.poll() is None:
                p.kill()
    assert p.returncode == 0 and "RSI stopped: interrupted" in out
