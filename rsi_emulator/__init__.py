"""rsi_emulator: a hardware-free KUKA KR C4 running RSI (absolute joint correction) over UDP.

The robot is the UDP client: every 4 ms (or 12 ms) it sends ``<Rob>`` to the external system
and expects ``<Sen Type="ImFree"><AK .../><IPOC>..</IPOC></Sen>`` back before the next tick.

* :class:`EmulatorConfig` / :class:`FaultConfig` — all settings (``config``, ``faults``).
* :class:`Emulator` — the real-time UDP loop on its own thread (``runner``).
* :class:`Controller` — the deterministic RSI state machine, one cycle at a time (``controller``).
* ``protocol`` — the emulator's own XML codec; ``python -m rsi_emulator`` / ``rsi-emulator``: CLI.
"""

from .config import EmulatorConfig
from .controller import Controller, Counters, StopReason, Tick
from .faults import FaultConfig
from .runner import Emulator, JitterStats, LogRow

__all__ = [
    "Controller",
    "Counters",
    "Emulator",
    "EmulatorConfig",
    "FaultConfig",
    "JitterStats",
    "LogRow",
    "StopReason",
    "Tick",
]
