"""The LayLa message bus: Eclipse Zenoh sessions, the per-cell key space, request/reply.

Shared by the planner process, the cell daemon and the CLI/TUI (it lives in ``layla_planner``
because the planner stands alone). Everything on the bus is msgpack bytes of msgspec Structs
(:func:`pack` / :func:`unpack`); every key lives under ``layla/<cell>/`` (:class:`Keys`).

Key space of one cell
---------------------
=================================  ==========  ===============================================
``layla/<cell>/plan``              queryable   planner: plan request → trajectory / error
``layla/<cell>/plan/<name>``       queryable   the same, of one planner (the daemon's farm)
``layla/<cell>/trajectory/<job>``  publish     planner: each planned trajectory
``layla/<cell>/status``            publish     daemon: status at ~10 Hz
``layla/<cell>/event``             publish     daemon: course started/done/fault … events
``layla/<cell>/cmd/<verb>``        queryable   daemon: enqueue, queue, pause, resume, abort …
``layla/<cell>/planner/<name>``    liveliness  planner: alive while it serves the cell (host-pid)
=================================  ==========  ===============================================

Finding each other without multicast (the default)
--------------------------------------------------
Multicast scouting is off by default (it leaks onto the LAN and is often blocked), so peers
need a rendezvous. Each cell has two well-known loopback ports derived from its name
(:func:`rendezvous_endpoints`, in 17400–19399, e.g. ``cell1`` → 18848 and 18849):

* the **daemon** listens on ``tcp/127.0.0.1:<p>`` and connects to the planner's port;
* the **planner** listens on ``tcp/127.0.0.1:<p+1>`` and connects to the daemon's port;
* any other process (**client**: CLI, TUI, tests) listens on ``cfg.listen`` (an ephemeral
  loopback port by default) and connects to both.

Zenoh retries ``connect`` endpoints in the background (every 0.2 s … 1 s here), so the
processes may start in any order and reconnect after a restart; gossip scouting (on, over the
established links) tells peers about each other's locators so the mesh closes itself. A
second daemon (or planner) of the same cell fails at once: its port is taken
(:class:`BusConfigError`). Two cells on one machine get different ports; should a name ever
hash onto a port in use, set ``zenoh.config_file`` (below). :func:`request` waits — within its
timeout — until a queryable for the key is known, so a command issued right after start-up
does not fail while the links are still being made.

A client that only sends the daemon one command (``layla abort``) need not join the mesh:
``daemon_only`` sessions (:func:`build_config`) are Zenoh *clients* linked to the daemon's port
alone, and :func:`request` ``at_once`` sends the query without first waiting to learn the
daemon's queryable (sent again only when nobody served it).

A router for multi-host cells (``layla router``)
-----------------------------------------------
When the planner or the operators run on other machines, or several cells share a network, run
``layla router --listen tls/0.0.0.0:7447 --cell router.toml`` (a zenoh session in router mode,
:mod:`layla_tools.router`) and make every LayLa process its client in the cell file::

    [zenoh]
    mode = "client"
    connect = ["tls/cell-router.local:7447"]
    tls_ca = "/etc/layla/tls/ca.pem"        # mutual TLS: the other side's certificate must be signed by it
    tls_cert = "/etc/layla/tls/daemon.pem"  # this process's certificate (its CN: its identity)
    tls_key = "/etc/layla/tls/daemon-key.pem"

:func:`build_config` turns that into zenoh's ``transport/link/tls`` settings. Client-mode
services (daemon, planner) wait for the router and reconnect after it restarts; a one-shot
command gives up after :data:`CLIENT_CONNECT_TIMEOUT_MS`. The daemon, a planner and the router
refuse to open a session that talks to the network in the clear (:func:`refuse_insecure`)
unless told ``insecure`` (``--insecure``). docs/network.md has the layouts. For anything else
zenoh can do, a JSON5 file named in the cell file replaces the section
(``[zenoh] config_file = "/etc/layla/zenoh.json5"``, used *as is*, the rendezvous above does
not apply), e.g. for ``zenohd`` or a router with access control::

    {
      mode: "client",
      connect: { endpoints: ["tcp/cell-router.local:7447"] },
      scouting: { multicast: { enabled: false } },
    }

TLS (the router with ``listen: { endpoints: ["tls/0.0.0.0:7447"] }`` and its own
certificate; every LayLa process with mutual TLS)::

    {
      mode: "client",
      connect: { endpoints: ["tls/cell-router.local:7447"] },
      scouting: { multicast: { enabled: false } },
      transport: { link: { tls: {
        root_ca_certificate: "/etc/layla/tls/ca.pem",
        enable_mtls: true,
        connect_private_key: "/etc/layla/tls/daemon-key.pem",
        connect_certificate: "/etc/layla/tls/daemon.pem",
        verify_name_on_connect: true,
      } } },
    }

Access control is configured on the router (``zenohd -c router.json5``): deny by default,
then allow each certificate common name what its role needs. Here the CLI (``layla-cli``)
may call commands and watch status, and only the daemon (``layla-daemon``) may serve them::

    {
      mode: "router",
      listen: { endpoints: ["tls/0.0.0.0:7447"] },
      transport: { link: { tls: {
        root_ca_certificate: "/etc/zenoh/ca.pem",
        listen_private_key: "/etc/zenoh/router-key.pem",
        listen_certificate: "/etc/zenoh/router.pem",
        enable_mtls: true,
      } } },
      access_control: {
        enabled: true,
        default_permission: "deny",
        rules: [
          // the daemon declares the command queryables and answers; queries reach it
          { id: "cmd-serve-in", permission: "allow", flows: ["ingress"],
            messages: ["declare_queryable", "reply"], key_exprs: ["layla/cell1/cmd/**"] },
          { id: "cmd-serve-out", permission: "allow", flows: ["egress"],
            messages: ["query"], key_exprs: ["layla/cell1/cmd/**"] },
          // the CLI sends commands and gets the answers (and learns that the daemon serves
          // them: request() waits for a matching queryable before it sends)
          { id: "cmd-call-in", permission: "allow", flows: ["ingress"],
            messages: ["query"], key_exprs: ["layla/cell1/cmd/**"] },
          { id: "cmd-call-out", permission: "allow", flows: ["egress"],
            messages: ["reply", "declare_queryable"], key_exprs: ["layla/cell1/cmd/**"] },
          // status and events: the daemon publishes, the CLI/TUI subscribes
          { id: "status-pub", permission: "allow", flows: ["ingress"],
            messages: ["put"], key_exprs: ["layla/cell1/status", "layla/cell1/event"] },
          { id: "status-pub-out", permission: "allow", flows: ["egress"],  // who listens
            messages: ["declare_subscriber"], key_exprs: ["layla/cell1/status", "layla/cell1/event"] },
          { id: "status-sub-in", permission: "allow", flows: ["ingress"],
            messages: ["declare_subscriber"], key_exprs: ["layla/cell1/status", "layla/cell1/event"] },
          { id: "status-sub-out", permission: "allow", flows: ["egress"],
            messages: ["put"], key_exprs: ["layla/cell1/status", "layla/cell1/event"] },
        ],
        subjects: [
          { id: "daemon", cert_common_names: ["layla-daemon"] },
          { id: "cli", cert_common_names: ["layla-cli"] },
        ],
        policies: [
          { rules: ["cmd-serve-in", "cmd-serve-out", "status-pub", "status-pub-out"],
            subjects: ["daemon"] },
          { rules: ["cmd-call-in", "cmd-call-out", "status-sub-in", "status-sub-out"],
            subjects: ["cli"] },
        ],
      },
    }

(add the planner's ``plan``/``trajectory`` rules the same way). Without certificates, the
router can authenticate by user name and password instead: on the router
``transport: { auth: { usrpwd: { dictionary_file: "/etc/zenoh/users.txt" } } }`` (lines
``user:password``), on each process ``transport: { auth: { usrpwd: { user: "layla-cli",
password: "…" } } }``, and subjects ``{ id: "cli", usernames: ["layla-cli"] }``.
``tests/test_bus.py`` parses every example here with ``zenoh.Config`` and runs these very
ACL rules on a router (user-name subjects): the CLI can call the daemon's commands and
receive its status, the daemon cannot call commands, and a CLI cannot serve them.

Rules of use
------------
* Close every session (use :func:`session` as a context manager); sessions opened by
  :func:`open_session` and still open are closed at interpreter exit, because an unclosed
  session can hang the process.
* Never ``fork()`` after opening a session (the Zenoh runtime's threads do not survive it):
  start other processes with :mod:`subprocess` (fork+exec) or multiprocessing's "spawn".
* Queryable/subscriber callbacks run on Zenoh's threads: keep them short, hand work to your
  own thread or asyncio loop (``asyncio.run_coroutine_threadsafe``).
"""

from __future__ import annotations

import atexit
import contextlib
import json
import os
import re
import sys
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any, TypeVar

import msgspec
import zenoh

if TYPE_CHECKING:  # the cell module pulls in the robot model; the bus does not need it
    from concurrent.futures import Future  # imported by serve(): a client never needs it

    from .cell import ZenohConfig

__all__ = [
    "Keys",
    "BusError",
    "BusTimeout",
    "BusReplyError",
    "BusConfigError",
    "BusDecodeError",
    "ROLES",
    "open_session",
    "session",
    "build_config",
    "endpoints",
    "rendezvous_endpoints",
    "request",
    "request_all",
    "alive",
    "AliveSet",
    "call",
    "serve",
    "pack",
    "unpack",
    "close_session",
]

ROLES = ("daemon", "planner", "client")
PORT_BASE, PORT_CELLS = 17400, 1000
_DEFAULT_LISTEN = ["tcp/127.0.0.1:0"]


class BusError(RuntimeError):
    """Something on the Zenoh bus did not work (the message says what and where)."""


class BusTimeout(BusError, TimeoutError):
    """Nobody answered a request in time."""


#: The error reply zenoh itself delivers when a query's timeout expires before the queryable
#: answered (a slow server, not a failed one).
ZENOH_QUERY_TIMEOUT = "Timeout"


class BusReplyError(BusError):
    """The other side answered with an error (its message is this exception's message)."""


class BusConfigError(BusError):
    """A session could not be opened with this configuration."""


class BusDecodeError(BusError):
    """A message on the bus is not the Struct it should be."""


# --- key space ---------------------------------------------------------------------------
_CHUNK = re.compile(r"[A-Za-z0-9_.\-]+\Z")


class Keys:
    """Key expressions of one cell, all under ``layla/<cell>/``."""

    __slots__ = ("cell", "prefix")

    def __init__(self, cell: str):
        if not isinstance(cell, str) or not _CHUNK.match(cell):
            raise ValueError(f"cell name {cell!r} cannot be a Zenoh key chunk (use letters, digits, '_', '-', '.')")
        self.cell = cell
        self.prefix = f"layla/{cell}"

    @property
    def plan(self) -> str:
        """Plan requests to whichever planner zenoh picks."""
        return f"{self.prefix}/plan"

    def plan_at(self, name: str) -> str:
        """Plan requests to one planner process (``name``: its ``<host>-<pid>``, as its
        liveliness token :meth:`planner`): the daemon spreads its look-ahead this way."""
        return self._under("plan", name, "planner name")

    def _under(self, kind: str, chunk: str, what: str) -> str:
        """``layla/<cell>/<kind>/<chunk>``, ``chunk`` checked (ValueError naming ``what``)."""
        if not _CHUNK.match(chunk):
            raise ValueError(f"{what} {chunk!r} cannot be a Zenoh key chunk")
        return f"{self.prefix}/{kind}/{chunk}"

    def trajectory(self, job: int | str) -> str:
        return self._under("trajectory", str(job), "job key")

    @property
    def trajectories(self) -> str:
        """Wildcard for every trajectory (to subscribe)."""
        return f"{self.prefix}/trajectory/*"

    @property
    def status(self) -> str:
        return f"{self.prefix}/status"

    @property
    def event(self) -> str:
        return f"{self.prefix}/event"

    def planner(self, name: str) -> str:
        """The liveliness token of one planner process (``name``: ``<host>-<pid>``)."""
        return self._under("planner", name, "planner name")

    @property
    def planners(self) -> str:
        """Wildcard for every planner's liveliness token."""
        return f"{self.prefix}/planner/*"

    def cmd(self, verb: str) -> str:
        if not isinstance(verb, str) or not _CHUNK.match(verb):
            raise ValueError(f"command verb {verb!r} cannot be a Zenoh key chunk")
        return f"{self.prefix}/cmd/{verb}"

    @property
    def cmds(self) -> str:
        """Wildcard for every command (one queryable can serve them all)."""
        return f"{self.prefix}/cmd/*"

    @property
    def everything(self) -> str:
        return f"{self.prefix}/**"

    def __repr__(self) -> str:
        return f"Keys({self.cell!r})"


def _who(key: str) -> str:
    """Which LayLa process serves ``key`` (for error messages)."""
    parts = key.split("/")
    if len(parts) >= 3 and parts[0] == "layla":
        if parts[2] == "cmd":
            return "the daemon"
        if parts[2] == "plan":
            return "the planner"
    return "anything serving it"


# --- messages ----------------------------------------------------------------------------
_encoder = msgspec.msgpack.Encoder()
_decoders: dict[Any, msgspec.msgpack.Decoder] = {}
T = TypeVar("T")


def pack(msg: Any) -> bytes:
    """msgpack bytes of a msgspec Struct (or any msgspec-encodable value)."""
    return _encoder.encode(msg)


def unpack(data: bytes | bytearray | memoryview, type_: type[T]) -> T:
    """Decode msgpack ``data`` as ``type_``; raises :class:`BusDecodeError`."""
    dec = _decoders.get(type_)
    if dec is None:
        dec = _decoders[type_] = msgspec.msgpack.Decoder(type_)
    try:
        return dec.decode(data)
    except (msgspec.DecodeError, msgspec.ValidationError) as e:
        name = getattr(type_, "__name__", str(type_))
        raise BusDecodeError(f"not a valid {name} message: {e}") from None


# --- configuration -----------------------------------------------------------------------
def rendezvous_endpoints(cell: str) -> dict[str, str]:
    """The well-known loopback endpoints of a cell's daemon and planner."""
    Keys(cell)  # validates the name
    port = PORT_BASE + 2 * (zlib.crc32(cell.encode()) % PORT_CELLS)
    return {"daemon": f"tcp/127.0.0.1:{port}", "planner": f"tcp/127.0.0.1:{port + 1}"}


def endpoints(cfg: "ZenohConfig", cell: str, role: str) -> tuple[list[str], list[str]]:
    """(listen, connect) endpoints this process uses (peer mode, no config file)."""
    if role not in ROLES:
        raise BusConfigError(f"unknown bus role {role!r} (one of {', '.join(ROLES)})")
    mode = cfg.mode
    connect = list(cfg.connect)
    if mode == "peer":
        rv = rendezvous_endpoints(cell)
        if role in rv:
            listen = [rv[role]]
            connect += [ep for r, ep in rv.items() if r != role and ep not in connect]
        else:
            listen = list(cfg.listen)
            connect += [ep for ep in rv.values() if ep not in connect]
        return listen, connect
    if mode == "client":
        if not connect:
            raise BusConfigError("zenoh mode 'client' needs `zenoh.connect` (the router's endpoint)")
        return [], connect
    if mode == "router":
        return list(cfg.listen), connect
    raise BusConfigError(f"unknown zenoh mode {mode!r} (peer, client or router)")


#: Client-mode sessions of long-running roles wait for the router (and retry after it
#: restarts); a one-shot command waits this long, then says the router is not reachable, ms.
CLIENT_CONNECT_TIMEOUT_MS = 5000
_RETRY = '{"period_init_ms": 200, "period_max_ms": 1000, "period_increase_factor": 2}'


def reaches_daemon_directly(cfg: "ZenohConfig") -> bool:
    """True when a client can link to the daemon itself: peer mode on the rendezvous, no config
    file (with a router or a file, every process goes through what is configured)."""
    return cfg.mode == "peer" and not cfg.config_file


def build_config(
    cfg: "ZenohConfig | None" = None,
    *,
    cell: str = "cell1",
    role: str = "client",
    daemon_only: float | None = None,
) -> zenoh.Config:
    """The ``zenoh.Config`` for this process: ``cfg.config_file`` as is, or built from ``cfg``.

    ``role`` ``router``: a router listening on ``cfg.listen``. With certificates
    (``cfg.tls_ca`` …) every TLS link is mutual: the certificate the other side presents must be
    signed by ``tls_ca``, and this process presents ``tls_cert``.

    ``daemon_only`` (seconds; ``role="client"`` only): a client that talks to the daemon alone,
    e.g. one ``layla abort``. Where :func:`reaches_daemon_directly`, its session is a Zenoh
    *client* whose one link is the daemon's rendezvous endpoint (loopback): no listening socket,
    no scouting or gossip, the daemon's queryables known as soon as the link is up (opening a
    peer session and learning the mesh cost an operator's abort 20–500 ms). Linking is retried
    for ``daemon_only`` s, then opening fails (:func:`open_session` raises :class:`BusTimeout`).
    Otherwise the session is the configured one."""
    if cfg is None:
        from .cell import ZenohConfig

        cfg = ZenohConfig()
    if cfg.config_file:
        path = os.path.expanduser(cfg.config_file)
        if not os.path.isfile(path):
            raise BusConfigError(f"zenoh configuration file {path} not found")
        try:
            return zenoh.Config.from_file(path)
        except Exception as e:  # zenoh.ZError and friends
            raise BusConfigError(f"{path}: not a usable zenoh configuration: {e}") from None
    if daemon_only is not None and role == "client" and reaches_daemon_directly(cfg):
        if not daemon_only > 0:
            raise ValueError("daemon_only must be a positive number of seconds")
        z = zenoh.Config()
        z.insert_json5("mode", '"client"')
        z.insert_json5("connect/endpoints", json.dumps([rendezvous_endpoints(cell)["daemon"]]))
        z.insert_json5("listen/endpoints", "[]")
        z.insert_json5("scouting/multicast/enabled", "false")
        z.insert_json5("connect/timeout_ms", str(max(1, round(1e3 * daemon_only))))
        z.insert_json5("connect/retry", '{"period_init_ms": 50, "period_max_ms": 200, "period_increase_factor": 2}')
        return z
    mode = "router" if role == "router" else cfg.mode
    if role == "router":
        listen, connect = list(cfg.listen), list[str]()
    else:
        listen, connect = endpoints(cfg, cell, role)
    z = zenoh.Config()
    try:
        z.insert_json5("mode", json.dumps(mode))
        z.insert_json5("listen/endpoints", json.dumps(listen))
        z.insert_json5("connect/endpoints", json.dumps(connect))
        z.insert_json5("scouting/multicast/enabled", json.dumps(bool(cfg.multicast_scouting)))
        if mode == "peer":
            z.insert_json5("scouting/gossip/enabled", "true")
        # reconnect fast when the daemon, the planner or the router restarts
        z.insert_json5("connect/retry", _RETRY)
        if mode == "client":
            # a service waits for the router as long as it takes (and reconnects after a
            # router restart); a one-shot command gives up after a few seconds
            wait = -1 if role in ("daemon", "planner") else CLIENT_CONNECT_TIMEOUT_MS
            z.insert_json5("connect/timeout_ms", json.dumps({"client": wait}))
        if cfg.tls_ca or cfg.tls_cert or cfg.tls_key:
            tls: dict[str, Any] = {"root_ca_certificate": cfg.tls_ca, "enable_mtls": True}
            if cfg.tls_cert:
                tls.update(
                    listen_certificate=cfg.tls_cert,
                    listen_private_key=cfg.tls_key,
                    connect_certificate=cfg.tls_cert,
                    connect_private_key=cfg.tls_key,
                )
            z.insert_json5("transport/link/tls", json.dumps(tls))
    except Exception as e:
        raise BusConfigError(f"invalid zenoh settings (listen={listen}, connect={connect}): {e}") from None
    return z


def _loopback(endpoint: str) -> bool:
    """Whether a zenoh endpoint (``tcp/127.0.0.1:7447``, ``tls/[::1]:7447#…``) stays on this host."""
    proto, _, addr = endpoint.partition("/")
    if proto.startswith("unixsock"):
        return True
    addr = addr.split("#", 1)[0].split("?", 1)[0]
    host = addr.rsplit(":", 1)[0].strip("[]") if ":" in addr else addr
    if host == "localhost":
        return True
    import ipaddress

    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: it resolves to who knows where


def config_value(z: zenoh.Config, key: str) -> Any:
    """The value at ``key`` of a zenoh configuration (None when unset)."""
    try:
        return json.loads(z.get_json(key))
    except Exception:
        return None


def config_endpoints(z: zenoh.Config, key: str) -> list[str]:
    """The endpoints at ``key`` (``listen/endpoints`` …) of a zenoh configuration, for its mode
    (zenoh's defaults are per mode: ``{router: [...], peer: [...], client: [...]}``)."""
    v = config_value(z, key)
    if isinstance(v, dict):
        v = v.get(config_value(z, "mode") or "peer")
    return [str(ep) for ep in (v or [])]


def insecure_links(z: zenoh.Config) -> list[str]:
    """Why the session ``z`` would be open to the network without protection ([] when not):
    a plain (non-TLS) endpoint off loopback, or TLS without a certificate authority and mutual
    authentication."""
    problems = []
    eps = [("listen on", ep) for ep in config_endpoints(z, "listen/endpoints")]
    eps += [("connect to", ep) for ep in config_endpoints(z, "connect/endpoints")]
    for what, ep in eps:
        proto = ep.partition("/")[0]
        if proto == "tls":
            tls = config_value(z, "transport/link/tls") or {}
            if not tls.get("root_ca_certificate") or not tls.get("enable_mtls"):
                problems.append(f"{what} {ep}: TLS without the cell's certificate authority and mutual TLS")
        elif not _loopback(ep):
            problems.append(
                f"{what} {ep}: plain {proto.upper()} off loopback (anyone on the network can listen and send)"
            )
    if config_value(z, "scouting/multicast/enabled"):
        problems.append("multicast scouting on: the session announces itself on the LAN")
    return problems


def refuse_insecure(z: "zenoh.Config | ZenohConfig", role: str, cell: str = "cell1") -> None:
    """Raise :class:`BusConfigError` when ``role`` (the daemon, a planner, the router; clients
    are not checked) would talk to the network unprotected (:func:`insecure_links`)."""
    if role == "client":
        return
    if not isinstance(z, zenoh.Config):
        z = build_config(z, cell=cell, role=role)
    problems = insecure_links(z)
    if problems:
        raise BusConfigError(
            f"the {role} refuses to run unprotected: "
            + "; ".join(problems)
            + " — use tls/ endpoints with the cell's certificates ([zenoh] tls_ca, tls_cert, tls_key), "
            "or run with --insecure on a network you trust"
        )


# --- sessions ----------------------------------------------------------------------------
_sessions: list[zenoh.Session] = []
_sessions_lock = threading.Lock()


def open_session(
    cfg: "ZenohConfig | None" = None,
    *,
    cell: str = "cell1",
    role: str = "client",
    insecure: bool = False,
    daemon_only: float | None = None,
) -> zenoh.Session:
    """Open a Zenoh session for ``role`` (``daemon``, ``planner``, ``client`` or ``router``) of ``cell``
    (``daemon_only``: see :func:`build_config`).

    Close it with :func:`close_session` (or use :func:`session`). Raises
    :class:`BusConfigError` when it cannot be opened, e.g. the role's port is in use because
    that process is already running, or — for the daemon, a planner and the router, unless
    ``insecure`` — when it would talk to the network in the clear (:func:`insecure_links`);
    :class:`BusTimeout` when a ``daemon_only`` session found no daemon listening within its time.
    """
    if cfg is None:
        from .cell import ZenohConfig

        cfg = ZenohConfig()
    if role not in ROLES + ("router",):
        raise BusConfigError(f"unknown bus role {role!r} (one of {', '.join(ROLES)}, router)")
    zcfg = build_config(cfg, cell=cell, role=role, daemon_only=daemon_only)
    if not insecure:
        refuse_insecure(zcfg, role)
    try:
        s = zenoh.open(zcfg)
    except Exception as e:
        msg = str(e)
        if daemon_only is not None and role == "client" and reaches_daemon_directly(cfg):
            raise BusTimeout(
                f"no daemon of cell {cell!r} listens on {rendezvous_endpoints(cell)['daemon']} "
                f"(tried for {daemon_only:.1f} s) — is the daemon running?"
            ) from None
        if "Address already in use" in msg and not cfg.config_file and role in ("daemon", "planner"):
            ep = rendezvous_endpoints(cell)[role] if cfg.mode == "peer" else cfg.listen
            raise BusConfigError(
                f"cannot listen on {ep}: address in use — is a LayLa {role} for cell {cell!r} already running?"
            ) from None
        if "Unable to connect" in msg and cfg.mode == "client":
            raise BusConfigError(
                f"cannot reach the zenoh router at {', '.join(cfg.connect)} within "
                f"{CLIENT_CONNECT_TIMEOUT_MS / 1000:g} s — is 'layla router' running there, and "
                "(TLS) are the certificates in [zenoh] signed by the router's authority?"
            ) from None
        raise BusConfigError(f"cannot open a zenoh session ({role} of {cell!r}): {msg}") from None
    with _sessions_lock:
        _sessions[:] = [x for x in _sessions if not x.is_closed()]
        _sessions.append(s)
    return s


def close_session(s: zenoh.Session | None) -> None:
    """Close a session (idempotent, never raises)."""
    if s is None:
        return
    try:
        if not s.is_closed():
            s.close()
    except Exception as e:  # closing must not hide the original error
        print(f"layla: warning: closing the zenoh session failed: {e}", file=sys.stderr)
    with _sessions_lock:
        with contextlib.suppress(ValueError):
            _sessions.remove(s)


@contextlib.contextmanager
def session(
    cfg: "ZenohConfig | None" = None,
    *,
    cell: str = "cell1",
    role: str = "client",
    insecure: bool = False,
    daemon_only: float | None = None,
) -> Iterator[zenoh.Session]:
    """``with session(cfg, cell=..., role=...) as s:`` — the session is always closed."""
    s = open_session(cfg, cell=cell, role=role, insecure=insecure, daemon_only=daemon_only)
    try:
        yield s
    finally:
        close_session(s)


@atexit.register
def _close_all_at_exit() -> None:
    with _sessions_lock:
        left = list(_sessions)
    for s in left:
        close_session(s)


#: Set while a subprocess is started whose child runs a ``preexec_fn`` and then execs: it
#: uses no session, so the fork warning does not apply (:func:`forking_to_exec`).
_exec_follows = False


@contextlib.contextmanager
def forking_to_exec() -> Iterator[None]:
    """Around ``subprocess.Popen(..., preexec_fn=...)``: the child execs, no warning."""
    global _exec_follows
    _exec_follows = True
    try:
        yield
    finally:
        _exec_follows = False


def _warn_fork_child() -> None:
    if _exec_follows:
        _sessions.clear()
        return
    with _sessions_lock:
        n = sum(1 for s in _sessions if not s.is_closed())
        _sessions.clear()  # the child must not try to close the parent's sessions
    if n:
        print(
            "layla: warning: fork() after opening a zenoh session; the child cannot use it "
            "(start processes with subprocess or multiprocessing 'spawn')",
            file=sys.stderr,
        )


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_warn_fork_child)


# --- request / reply ---------------------------------------------------------------------
def _matching(querier: zenoh.Querier) -> bool:
    st = querier.matching_status
    return bool(getattr(st, "matching", st))


def _first_reply(s: zenoh.Session, key: str, payload: bytes, timeout: float, attachment: bytes | None) -> bytes | None:
    """The first reply's bytes to one query, ``None`` when none came: nobody served it.
    Raises :class:`BusReplyError` for the server's error reply, :class:`BusTimeout` when the
    query expired unanswered (it reached a server that did not answer in time)."""
    for reply in s.get(key, payload=payload, timeout=timeout, attachment=attachment):
        ok = reply.ok
        if ok is not None:
            return ok.payload.to_bytes()
        err = reply.err
        text = err.payload.to_string() if err is not None else "unknown error"
        if text == ZENOH_QUERY_TIMEOUT:  # zenoh's, not the server's (serve() names the error type)
            raise BusTimeout(
                f"no reply from {key} within {timeout:.1f} s — {_who(key)} is reachable but did not answer "
                "(busy or stuck?)"
            )
        raise BusReplyError(f"{key}: {text}")
    return None


def request(
    s: zenoh.Session,
    key: str,
    payload: bytes = b"",
    timeout: float = 2.0,
    answer_timeout: float | None = None,
    attachment: bytes | None = None,
    *,
    at_once: bool = False,
) -> bytes:
    """Query ``key`` with ``payload`` (and ``attachment``: a signature) and return the first reply's bytes.

    Waits (within ``timeout``, s) until some process serves ``key``, then sends the query once
    and waits for its answer until the same deadline — or, with ``answer_timeout``, for that
    long after the server was found (a server that is known to work slowly, as the planner).
    ``at_once``: for a session whose one link is the server itself (a ``daemon_only`` session,
    :func:`build_config`), where a query nobody serves comes back empty at once and so was not
    run: send it first, and wait for the server only if it came back so (e.g. the daemon still
    starting). Raises :class:`BusTimeout` when nobody serves the key or the server did not
    answer in time, :class:`BusReplyError` when the server replied with an error.
    """
    if timeout <= 0:
        raise ValueError("timeout must be positive")
    deadline = time.monotonic() + timeout
    payload = bytes(payload)
    if at_once:
        out = _first_reply(s, key, payload, answer_timeout or timeout, attachment)
        if out is not None:
            return out
    querier = s.declare_querier(key)
    try:
        while not _matching(querier):
            if time.monotonic() >= deadline:
                raise BusTimeout(f"no reply from {key} within {timeout:.1f} s — is {_who(key)} running?")
            time.sleep(0.01)
    finally:
        querier.undeclare()
    remaining = answer_timeout if answer_timeout is not None else max(deadline - time.monotonic(), 0.05)
    t_sent = time.monotonic()
    out = _first_reply(s, key, payload, remaining, attachment)
    if out is not None:
        return out
    took = time.monotonic() - t_sent
    if took < 0.9 * remaining:  # the query ended early, unanswered: the server's session is gone
        raise BusTimeout(
            f"no reply from {key}: {_who(key)} went away after {took:.1f} s without answering (stopped or killed?)"
        )
    raise BusTimeout(
        f"no reply from {key} within {remaining:.1f} s — {_who(key)} is reachable but did not answer (busy or stuck?)"
    )


def request_all(s: zenoh.Session, key: str, payload: bytes = b"", timeout: float = 2.0) -> list[tuple[str, bytes]]:
    """Query ``key`` (a wildcard, e.g. ``layla/*/cmd/status``: every cell on the router) and
    collect the answers of every process serving it within ``timeout`` s: ``(key, bytes)`` of each
    reply (error replies are left out). Waits the whole ``timeout``: nobody knows how many answer."""
    replies = s.get(
        key,
        payload=bytes(payload),
        timeout=timeout,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
    )
    out = []
    for reply in replies:
        ok = reply.ok
        if ok is not None:
            out.append((str(ok.key_expr), ok.payload.to_bytes()))
    return out


def alive(s: zenoh.Session, key: str, timeout: float = 1.0) -> list[str]:
    """The last chunks of the liveliness tokens alive on ``key`` (a wildcard), sorted."""
    out = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in s.liveliness().get(key, timeout=timeout) if r.ok is not None}
    return sorted(out)


class AliveSet:
    """The liveliness tokens alive on ``key`` (a wildcard), kept up to date by a liveliness
    subscriber (with history: the tokens already there count): a process that closes its
    session, is killed or loses its link drops out as soon as zenoh knows (at once on loopback,
    after the link's lease on a network). Its callback only updates a set (Zenoh thread)."""

    def __init__(self, s: zenoh.Session, key: str):
        self._names: set[str] = set()
        self._lock = threading.Lock()
        self._sub = s.liveliness().declare_subscriber(key, self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._names.add(name)
            else:
                self._names.discard(name)

    def names(self) -> list[str]:
        """The last chunks of the tokens alive now, sorted."""
        with self._lock:
            return sorted(self._names)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()


#: Every cell's status command (``layla status --all``).
EVERY_CELL_STATUS = "layla/*/cmd/status"


def call(
    s: zenoh.Session,
    key: str,
    msg: Any,
    reply_type: type[T],
    timeout: float = 2.0,
    sign: Callable[[str, bytes], bytes] | None = None,
    *,
    at_once: bool = False,
) -> T:
    """:func:`request` with msgspec Structs: ``pack(msg)`` out, ``unpack(reply, reply_type)`` back;
    ``sign(key, payload)``: the attachment to send along (a signature); ``at_once``: see
    :func:`request`."""
    payload = pack(msg)
    return unpack(
        request(s, key, payload, timeout, attachment=None if sign is None else sign(key, payload), at_once=at_once),
        reply_type,
    )


def peer_of(query: zenoh.Query) -> str:
    """What the bus tells about who sent ``query`` (its session id, when the sender gave it)."""
    try:
        info = query.source_info
        if info is not None and info.source_id is not None:
            return f"zid {info.source_id.zid}"
    except Exception:
        pass
    return "unknown peer"


def serve(
    s: zenoh.Session,
    key: str,
    fn: Callable[..., "bytes | Future[bytes]"],
    *,
    max_size: int | None = None,
    too_big: Callable[[int], bytes] | None = None,
    with_peer: bool = False,
    with_attachment: bool = False,
) -> zenoh.Queryable:
    """Declare a queryable on ``key`` answering each query with ``fn(payload)``.

    ``fn`` runs on a Zenoh thread; an exception becomes an error reply with its message (the
    caller's :func:`request` raises :class:`BusReplyError`). ``fn`` may instead return a
    :class:`concurrent.futures.Future` of the reply bytes: the query is answered when it is
    done, by the thread that completes it (the Zenoh thread is free at once).

    ``max_size``: a payload larger than this many bytes is neither copied nor decoded; it is
    answered with ``too_big(size)`` (or an error reply). ``with_peer``: call
    ``fn(payload, peer)`` with :func:`peer_of` the query; ``with_attachment`` (with ``with_peer``):
    ``fn(payload, peer, attachment)``, the query's attachment bytes or None. Undeclare the returned queryable or
    close the session to stop serving.
    """
    from concurrent.futures import Future

    wild = "*" in key or "$" in key

    def answer(query: zenoh.Query, out: bytes | None, err: BaseException | None) -> None:
        try:
            if err is None:
                query.reply(str(query.key_expr) if wild else key, out)
            else:
                query.reply_err(f"{type(err).__name__}: {err}" if not isinstance(err, BusError) else str(err))
        except Exception:  # the client left: nobody to tell
            pass
        finally:
            query.drop()

    def on_query(query: zenoh.Query) -> None:
        try:
            payload = query.payload
            size = len(payload) if payload is not None else 0
            if max_size is not None and size > max_size:
                if too_big is None:
                    raise BusError(f"{key}: message of {size} bytes refused (at most {max_size})")
                answer(query, too_big(size), None)
                return
            data = payload.to_bytes() if payload is not None else b""
            if with_attachment:
                att = query.attachment
                out = fn(data, peer_of(query), att.to_bytes() if att is not None else None)
            elif with_peer:
                out = fn(data, peer_of(query))
            else:
                out = fn(data)
        except Exception as e:
            answer(query, None, e)
            return
        if isinstance(out, Future):

            def done(f: Future) -> None:
                e = f.exception()
                answer(query, None if e is not None else f.result(), e)

            out.add_done_callback(done)
        else:
            answer(query, out, None)

    return s.declare_queryable(key, on_query)
