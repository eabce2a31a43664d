"""``layla router``: a Zenoh router for cells, planners and operators on a network.

The router is a Zenoh session in router mode (the eclipse-zenoh package; no ``zenohd`` needed):
every LayLa process of the shop connects to it (``[zenoh] mode = "client"``, ``connect`` its
endpoint) and it routes the cells' key spaces (``layla/<cell>/…``) between them. It keeps no
state: restarted, every process reconnects within a second or two and the daemons' robots never
notice (their RSI loops do not use the network to the router).

Off loopback it runs only with mutual TLS (:func:`layla_planner.bus.refuse_insecure`): it
presents its certificate (``[zenoh] tls_cert``, naming its host) and accepts only processes
presenting one signed by the cell's authority (``tls_ca``); each connection is logged with
the common name of the certificate it presented.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import threading

from layla_planner import bus

log = logging.getLogger("layla.router")


def router_config(zcfg, listen: list[str], config_file: str | None = None):
    """The router's ``zenoh.Config``: ``config_file`` (JSON5, e.g. with access control) or the
    cell's ``[zenoh]`` certificates, listening on ``listen`` (given: replaces the file's)."""
    import msgspec
    import zenoh

    if config_file:
        try:
            z = zenoh.Config.from_file(os.path.expanduser(config_file))
        except Exception as e:
            raise bus.BusConfigError(f"{config_file}: not a usable zenoh configuration: {e}") from None
        z.insert_json5("mode", '"router"')
        if listen:
            z.insert_json5("listen/endpoints", json.dumps(listen))
        return z
    if not listen:
        raise bus.BusConfigError("the router needs at least one --listen ENDPOINT (e.g. tls/0.0.0.0:7447)")
    return bus.build_config(msgspec.structs.replace(zcfg, listen=list(listen), connect=[]), role="router")


def listened(z) -> list[str]:
    """The endpoints a router configuration listens on."""
    return bus.config_endpoints(z, "listen/endpoints")


def describe_link(link) -> str:
    """``zid 1f… tls/10.0.0.7:51234 (certificate 'alice')`` for the log."""
    who = f" (certificate {link.auth_identifier!r})" if link.auth_identifier else " (no certificate)"
    return f"zid {link.zid} from {link.dst}{who}"


def run_router(z, *, insecure: bool = False, stop: threading.Event | None = None, ready=None) -> int:
    """Run the router until SIGINT/SIGTERM (or ``stop``); ``ready(session)`` is called once it listens."""
    import zenoh

    if not insecure:
        bus.refuse_insecure(z, "router")
    try:
        s = zenoh.open(z)
    except Exception as e:
        msg = str(e)
        hint = " — is another router already listening there?" if "in use" in msg else ""
        raise bus.BusConfigError(f"the router cannot start on {', '.join(listened(z))}: {msg}{hint}") from None
    from layla_planner.notify import Notifier

    n = Notifier()
    stop = stop or threading.Event()
    try:
        signal.signal(signal.SIGINT, lambda *_: stop.set())
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    except ValueError:  # not the main thread
        pass

    def on_link(ev) -> None:
        opened = ev.kind == zenoh.SampleKind.PUT
        log.info("%s %s", "connected:" if opened else "disconnected:", describe_link(ev.link))

    listener = s.info.declare_link_events_listener(on_link, history=True)
    try:
        tls = bus.config_value(z, "transport/link/tls") or {}
        how = (
            f"mutual TLS, authority {tls['root_ca_certificate']}"
            if tls.get("root_ca_certificate") and tls.get("enable_mtls")
            else "NO TLS (--insecure)"
            if insecure
            else "loopback only"
        )
        log.info("router %s listening on %s (%s)", s.info.zid(), ", ".join(listened(z)), how)
        if ready is not None:
            ready(s)
        n.ready(f"routing on {', '.join(listened(z))} ({how})")  # systemd, when run as a unit
        period = n.ping_period
        while not stop.wait(0.5 if period is None else min(0.5, period)):
            if period is not None:
                n.ping()
        log.info("router stopping")
        n.stopping("stopping")
    finally:
        listener.undeclare()
        bus.close_session(s)
        n.close()
    return 0
