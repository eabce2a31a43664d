"""The operator token: who may move the robot or change the queue.

Commands that move the robot or change the queue (:data:`PROTECTED_VERBS`) must carry the
content of the cell's token file; ``status`` and ``queue`` stay open. The daemon creates the file
at its first start (a random secret, mode 0600, owner: the daemon's user); the cell's operators
get read access to it (``chgrp operators FILE; chmod 0640 FILE``) and nobody else. The file is
named by ``[commands] token_file`` in the cell file, by default ``operator.token`` next to the
queue file.

The daemon reads the file once at start. The token is compared in constant time.
"""

from __future__ import annotations

import errno
import hmac
import logging
import os
import secrets
import stat
from pathlib import Path

log = logging.getLogger("layla.daemon")

#: The verbs that need the token (everything that moves the robot or changes the queue).
PROTECTED_VERBS = frozenset({"enqueue", "pause", "resume", "abort", "cancel", "reset"})
TOKEN_NAME = "operator.token"
_TOKEN_BYTES = 32


class TokenError(RuntimeError):
    """The token file cannot be created or read (the message says which file and why)."""


def token_path(cell, queue_db: str | os.PathLike | None = None) -> Path:
    """The token file of ``cell``: ``commands.token_file``, else next to the queue file
    (``queue_db``, default the cell's ``queue_db``)."""
    if cell.commands.token_file:
        return Path(os.path.expanduser(cell.commands.token_file))
    return Path(queue_db or cell.queue_db).parent / TOKEN_NAME


def ensure_token(path: str | os.PathLike) -> str:
    """The daemon's side: the token in ``path``, creating the file (0600, random) if missing.

    Warns when anyone may read it. Raises :class:`TokenError`.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    except FileExistsError:
        pass
    except OSError as e:
        raise TokenError(f"cannot create the operator token file {path}: {e.strerror}") from None
    else:
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(_TOKEN_BYTES) + "\n")
        log.info("created the operator token file %s (mode 0600): give the cell's operators read access to it", path)
    token = read_token(path)
    mode = os.stat(path).st_mode
    if mode & stat.S_IROTH:
        log.warning(
            "the operator token file %s is readable by every user (mode %o): anyone on this "
            "machine may move the robot; chmod o-r it",
            path,
            stat.S_IMODE(mode),
        )
    return token


def read_token(path: str | os.PathLike) -> str:
    """The token in ``path`` (either side). Raises :class:`TokenError` with a clear message that
    never quotes the file."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
    except OSError as e:
        hint = ""
        if e.errno in (errno.EACCES, errno.EPERM):
            hint = " — only the cell's operators may read it (status and queue need no token)"
        elif e.errno == errno.ENOENT:
            hint = " — has the daemon ever started with this cell file?"
        raise TokenError(f"cannot read the operator token file {path}: {e.strerror}{hint}") from None
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
            raise TokenError(f"the operator token file {path} is not a regular file")
        data = f.read(1024)
    token = data.strip().decode("ascii", "replace")
    if len(token) < 16 or not token.isalnum():
        raise TokenError(
            f"the operator token file {path} does not hold a token (delete it and restart the daemon to make a new one)"
        )
    return token


def token_ok(given: str, expected: str) -> bool:
    """Constant-time comparison (a wrong token takes as long as a right one)."""
    return bool(given) and hmac.compare_digest(given.encode(), expected.encode())


def client_name() -> str:
    """``user@host pid`` of this process, sent with commands for the daemon's log."""
    import getpass
    import socket

    try:
        user = getpass.getuser()
    except Exception:
        user = f"uid {os.getuid()}"
    return f"{user}@{socket.gethostname()} pid {os.getpid()}"
