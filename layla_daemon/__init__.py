"""layla_daemon."""

#: What the daemon's worker processes run (records, transfers, checks; the command worker):
#: imported once, by their fork server (:func:`layla_daemon.executor.worker_pool`).
WORKER_PRELOAD = ("layla_daemon.executor", "layla_daemon.cmdworker")


def start_worker_server() -> None:
    """Start the fork server of the daemon's worker processes now, before the daemon imports its
    own modules: both import about a CPU-second of the same modules, side by side instead of
    one after the other (the daemon's first worker waits for the server's imports). A fresh
    interpreter (``forkserver``), so it must start before the daemon opens its Zenoh session or
    turns real-time; :func:`~layla_daemon.executor.worker_pool` later forks the workers from it."""
    import multiprocessing
    from multiprocessing import forkserver

    multiprocessing.get_context("forkserver").set_forkserver_preload(list(WORKER_PRELOAD))
    forkserver.ensure_running()
