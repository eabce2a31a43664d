"""Why the robot stopped sending: what the external system can tell when RSI goes silent.

A real KR C4 does not say why RSI ended: it simply sends no more ``<Rob>`` packets (the reason
is on the teach pendant's message window). The sensor side can still name the likely reason
from what it saw last (:func:`explain_silence`): a ``Delay`` that had climbed to the Timeout, a
correction it sent beyond the AXISCORR window, or its own ``<Stop>1</Stop>``. The RSI emulator
knows the exact reason and publishes it in a small JSON status file (:func:`emulator_status_path`,
written by ``rsi-emulator``; read with :func:`read_emulator_status`), so next to the emulator the
daemon and ``layla rsi listen`` can name it exactly.

Pure functions and file reads only (no sockets); degrees as on the RSI wire.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path
from typing import Sequence

__all__ = ["emulator_status_path", "read_emulator_status", "explain_silence", "stop_message"]


def emulator_status_path(sensor_port: int) -> Path:
    """Where an RSI emulator sending to UDP port ``sensor_port`` writes its status (JSON):
    ``$XDG_RUNTIME_DIR`` (or the temporary directory) / ``layla-rsi-emulator-<port>.json``."""
    base = os.environ.get("XDG_RUNTIME_DIR") or tempfile.gettempdir()
    return Path(base) / f"layla-rsi-emulator-{int(sensor_port)}.json"


def read_emulator_status(sensor_port: int, *, max_age_s: float = 10.0, path: str | Path | None = None) -> dict | None:
    """The status an emulator sending to ``sensor_port`` published, or None (no emulator, an
    unreadable file, or one not written within ``max_age_s``: a running emulator rewrites it
    every second and once when RSI stops, so an older file is a past run's). Keys: ``state`` ('running', 'stopped-ok',
    'stopped-error'), ``stop`` (None or ``code``, ``error``, ``message``, ``ipoc``, ``axis``,
    ``value``, ``limit``), ``counters``, ``ipoc``, ``delay``, ``pid``, ``updated`` (Unix time)."""
    p = Path(path) if path is not None else emulator_status_path(sensor_port)
    try:
        d = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(d, dict):
        return None
    if time.time() - float(d.get("updated", 0)) > max_age_s:
        return None
    return d


def stop_message(status: dict | None) -> str | None:
    """One line naming the emulator's stop reason ("RSI stopped with an error: …"), None while
    it runs or when nothing is known."""
    if not status or not status.get("stop"):
        return None
    s = status["stop"]
    return f"RSI stopped{' with an error' if s.get('error') else ''}: {s.get('message', s.get('code', '?'))}"


def explain_silence(
    *,
    last_delay: int | None,
    timeout: int | None,
    last_ak_deg: Sequence[float] | None = None,
    window_lower_deg: Sequence[float] | None = None,
    window_upper_deg: Sequence[float] | None = None,
    stop_sent: bool = False,
    emulator: dict | None = None,
) -> str:
    """The most likely reason the robot went silent, as one sentence.

    Args:
        last_delay: ``Delay D`` of the last ``<Rob>`` received (None: none received).
        timeout: the RSI context's Timeout (late cycles tolerated).
        last_ak_deg: the last correction we sent (AK A1..A6, deg).
        window_lower_deg, window_upper_deg: the AXISCORR window the robot was configured with.
        stop_sent: we sent ``<Stop>1</Stop>``.
        emulator: :func:`read_emulator_status` (its exact reason wins).
    """
    exact = stop_message(emulator)
    if exact:
        return exact
    if stop_sent:
        return "RSI ended by our <Stop>1</Stop> (STOP object)"
    if last_ak_deg is not None and window_lower_deg is not None and window_upper_deg is not None:
        for i, (v, lo, hi) in enumerate(zip(last_ak_deg, window_lower_deg, window_upper_deg)):
            if not lo - 1e-9 <= v <= hi + 1e-9:
                return (
                    f"probably the AXISCORR monitor: our last A{i + 1} correction {v:.4f}° is outside the "
                    f"window [{lo:.4f}, {hi:.4f}]° (see the robot's message window)"
                )
    if last_delay is not None and timeout and last_delay >= timeout - 1:
        return (
            f"probably the RSI timeout: the robot's Delay had reached {last_delay} of Timeout {timeout} "
            f"(our replies were late or lost)"
        )
    return (
        "the robot stopped sending without a sign on the link: an error on the controller (limit switch, "
        "monitor, E-stop) or the program was stopped; see the robot's message window"
    )
