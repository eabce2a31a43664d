"""Worker processes that end with the process that started them.

A ``ProcessPoolExecutor`` worker waits for work on a pipe; when its parent is killed (SIGKILL,
the OOM killer, a test that kills a daemon) nothing closes the pipe's other end in time, so the
worker is reparented and idles for ever with its 150–200 MB. :func:`die_with_parent`, called in
the worker's initializer, starts a thread that notices the reparenting (or, for a fork server's
worker, the owner's death) and ends the worker.

Not ``prctl(PR_SET_PDEATHSIG)``: Linux sends that when the parent *thread* that started the
worker ends, and pools are started from short-lived threads (the batch planner starts its pool
from one while it builds the mold).
"""

from __future__ import annotations

import os
import threading
import time

#: How often a worker looks whether its parent is still there, s.
POLL_S = 1.0


def die_with_parent(owner: int | None = None, poll_s: float = POLL_S) -> None:
    """End this process (exit status 1, no cleanup: the process that owned the work is gone)
    within ``poll_s`` seconds of its parent's death — or of ``owner``'s (a pid), for a worker of
    a fork server, whose parent is the server, kept alive by its workers. Call it once, in a
    worker process."""
    parent = os.getppid()

    def gone() -> bool:
        if os.getppid() != parent:
            return True
        if owner is None:
            return False
        try:
            os.kill(owner, 0)
        except ProcessLookupError:
            return True
        except PermissionError:  # alive, another user's (only after pid reuse)
            return False
        return False

    def watch() -> None:
        while not gone():
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="layla-parent-watch", daemon=True).start()
