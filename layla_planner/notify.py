"""systemd's service notification protocol (``sd_notify``), in a few lines of socket code.

A unit with ``Type=notify`` starts its process with ``$NOTIFY_SOCKET``: a Unix datagram socket
(a path, or ``@name`` in the abstract namespace) to which the process sends newline-separated
``KEY=value`` assignments: ``READY=1`` once it serves, ``STATUS=...`` (what ``systemctl status``
shows), ``WATCHDOG=1`` at least every ``$WATCHDOG_USEC`` µs when the unit sets ``WatchdogSec=``,
and ``STOPPING=1`` when it shuts down. Without ``$NOTIFY_SOCKET`` (run by hand, in tests, by
``layla demo``) every call is a no-op.

Sending never blocks: ``MSG_DONTWAIT``, and a message the socket cannot take at once is dropped
(systemd reads its socket continuously; a dropped ``WATCHDOG=1`` is covered by the next one, sent
at half the interval). Used by the daemon (:mod:`layla_daemon.service`, from its asyncio loop,
never from the RSI reply path) and the planner process (:mod:`layla_planner.service`); it lives
beside :mod:`layla_planner.bus` because both processes may import this package.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

log = logging.getLogger("layla.notify")


def socket_address(value: str) -> str | bytes | None:
    """The address to send to for a ``$NOTIFY_SOCKET`` value: a filesystem path as is, ``@name``
    as the abstract-namespace address ``b"\\0name"``; None for what this module cannot use
    (empty, or another kind such as ``vsock:``)."""
    if value.startswith("@") and len(value) > 1:
        return b"\0" + value[1:].encode()
    if value.startswith("/"):
        return value
    return None


def watchdog_interval(environ: Mapping[str, str] | None = None, pid: int | None = None) -> float | None:
    """The watchdog interval systemd expects pings within, s (``$WATCHDOG_USEC``); None when the
    unit sets no watchdog or it is meant for another process (``$WATCHDOG_PID``)."""
    env = os.environ if environ is None else environ
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    if usec <= 0:
        return None
    wpid = env.get("WATCHDOG_PID")
    if wpid and wpid != str(os.getpid() if pid is None else pid):
        return None
    return usec / 1e6


class Notifier:
    """One process's channel to systemd (``$NOTIFY_SOCKET``); all methods are no-ops without it."""

    def __init__(self, environ: Mapping[str, str] | None = None):
        env = os.environ if environ is None else environ
        raw = env.get("NOTIFY_SOCKET", "")
        self.address = socket_address(raw)
        if raw and self.address is None:
            log.warning("NOTIFY_SOCKET=%r: not a Unix socket path or @abstract name; not notifying systemd", raw)
        self.watchdog = watchdog_interval(env) if self.address is not None else None
        self._sock: socket.socket | None = None
        self._status = ""

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def send(self, **fields: str | int) -> bool:
        """Send ``KEY=value`` lines (``send(READY=1, STATUS="...")``) without blocking; True when
        the datagram went out (False: no socket, or it could not take it now)."""
        if self.address is None:
            return False
        text = "\n".join(f"{k}={str(v).replace(chr(10), ' ')}" for k, v in fields.items())
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(text.encode(), socket.MSG_DONTWAIT, self.address)
            return True
        except OSError as e:  # EAGAIN (full), ECONNREFUSED/ENOENT (no listener): systemd's business
            log.debug("sd_notify %r not sent: %s", text[:60], e)
            return False

    def ready(self, status: str = "") -> bool:
        """``READY=1`` (with ``STATUS=status``): the service serves from now on."""
        sent = self.send(READY=1, **({"STATUS": status} if status else {}))
        if sent and status:
            self._status = status
        return sent

    def status(self, text: str) -> bool:
        """``STATUS=text``, sent only when it differs from the last one sent."""
        if text == self._status:
            return False
        sent = self.send(STATUS=text)
        if sent:
            self._status = text
        return sent

    def ping(self) -> bool:
        """``WATCHDOG=1``: call every :attr:`ping_period` while the process really works."""
        return self.send(WATCHDOG=1)

    @property
    def ping_period(self) -> float | None:
        """Half the watchdog interval, s (None: no watchdog)."""
        return None if self.watchdog is None else self.watchdog / 2

    def stopping(self, status: str = "") -> bool:
        return self.send(STOPPING=1, **({"STATUS": status} if status else {}))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
