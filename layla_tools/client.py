"""The operator's client, as a library: what ``layla`` verbs do besides parsing and printing.

Reads laminate files with *this* user's permissions (the daemon never opens a path a client
names), builds the course data the daemon lays, signs commands with the cell's operator token
and sends them over Zenoh. Imports only the standard library at module level: ``layla abort``
must start fast.
"""

from __future__ import annotations


class ClientError(Exception):
    """A problem the user caused or can fix, reported as one line; ``status`` is the exit status
    a command line tool should return (2: bad input, 1: the command failed)."""

    def __init__(self, message: str, status: int = 2) -> None:
        super().__init__(message)
        self.status = status


def has_identity(cell) -> bool:
    """Whether this client signs commands with a certificate (``[zenoh] tls_cert`` and ``tls_key``)."""
    return bool(cell.zenoh.tls_cert and cell.zenoh.tls_key)


def operator_token(cell) -> str:
    """The cell's operator token (the file the daemon made), or a ClientError saying why not.

    A client with a certificate (:func:`has_identity`) signs its commands instead: without a
    readable token file it sends none ('')."""
    from layla_daemon.auth import TokenError, read_token, token_path

    try:
        return read_token(token_path(cell))
    except TokenError as e:
        if has_identity(cell):
            return ""
        raise ClientError(str(e), status=1) from None


def signer(cell, verb: str):
    """``sign(key, payload)`` for :func:`layla_planner.bus.call`: the signature of a command
    that needs an operator, by this client's certificate (None: nothing to sign)."""
    from layla_daemon.auth import PROTECTED_VERBS, IdentityError, sign_command

    if verb not in PROTECTED_VERBS or not has_identity(cell):
        return None

    def sign(key: str, payload: bytes) -> bytes:
        try:
            return sign_command(key, payload, cell.zenoh.tls_cert, cell.zenoh.tls_key)
        except IdentityError as e:
            raise ClientError(str(e), status=1) from None

    return sign


def require_daemon(cell, session, timeout: float) -> None:
    """A ClientError (status 1) unless the cell's daemon answers ``status`` within ``timeout``
    s: checked before long client work (reading and ordering laminates) rather than after."""
    from layla_planner import bus
    from layla_planner.messages import Empty, Status

    try:
        bus.call(session, bus.Keys(cell.name).cmd("status"), Empty(), Status, timeout=timeout)
    except bus.BusError as e:
        raise ClientError(
            f"no daemon of cell {cell.name!r} answers ({e}); start it first "
            "('layla daemon --cell ...') — nothing was planned or enqueued",
            status=1,
        ) from None


def signed(cell, msg):
    """``msg`` (a :class:`~layla_planner.messages.Command`) with the operator token and who sends it."""
    from layla_daemon.auth import client_name

    msg.token = operator_token(cell)
    msg.client = client_name()
    return msg


def call(cell, verb: str, msg, timeout: float, session=None):
    """One command to the daemon; returns its CommandReply (raises ClientError if not ok).

    Without ``session``, over a session of its own that links to the daemon alone
    (``bus.session(daemon_only=...)``): what makes ``layla abort`` reach the daemon in a few
    milliseconds. ``timeout`` bounds finding the daemon and its answer together."""
    import time

    from layla_planner import bus
    from layla_planner.messages import CommandReply

    deadline = time.monotonic() + timeout

    def ask(s, at_once: bool):
        left = max(deadline - time.monotonic(), 0.05)
        try:
            return bus.call(
                s,
                bus.Keys(cell.name).cmd(verb),
                msg,
                CommandReply,
                timeout=left,
                sign=signer(cell, verb),
                at_once=at_once,
            )
        except bus.BusTimeout as e:
            raise ClientError(f"{e}", status=1) from None

    if session is not None:
        reply = ask(session, False)
    else:
        try:
            s = bus.open_session(cell.zenoh, cell=cell.name, role="client", daemon_only=timeout)
        except bus.BusTimeout as e:
            raise ClientError(f"{verb}: {e}", status=1) from None
        try:  # at once only on the one link to the daemon itself (no router that could drop a reply)
            reply = ask(s, bus.reaches_daemon_directly(cell.zenoh))
        finally:
            bus.close_session(s)
    if not reply.ok:
        raise ClientError(reply.message, status=1)
    return reply


def check_laminate_file(path, max_bytes: int, max_line: int) -> None:
    """Refuse what is not a laminate file this user may read, before parsing it: not a regular
    file (FIFO, device, directory), larger than ``max_bytes``, a line longer than ``max_line``
    bytes. Messages name the file and the line, never quote its content, and escape control
    characters of the name. Opens without blocking (a FIFO never hangs the client)."""
    import errno
    import os
    import stat

    from layla_daemon.commands import escape

    name = escape(str(path), 200)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | getattr(os, "O_CLOEXEC", 0))
    except OSError as e:
        hint = " (you may only enqueue laminate files you can read)" if e.errno in (errno.EACCES, errno.EPERM) else ""
        raise ClientError(f"{name}: cannot open it: {e.strerror}{hint}") from None
    with os.fdopen(fd, "rb", buffering=0) as f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode):
            kind = (
                "a FIFO"
                if stat.S_ISFIFO(st.st_mode)
                else "a character device"
                if stat.S_ISCHR(st.st_mode)
                else "a block device"
                if stat.S_ISBLK(st.st_mode)
                else "a directory"
                if stat.S_ISDIR(st.st_mode)
                else "a socket"
                if stat.S_ISSOCK(st.st_mode)
                else "not a regular file"
            )
            raise ClientError(f"{name}: is {kind}, not a laminate file (only regular files are read)")
        if st.st_size > max_bytes:
            raise ClientError(
                f"{name}: {st.st_size} bytes, larger than the {max_bytes} bytes a laminate file "
                "may have ([commands] max_laminate_bytes in the cell file)"
            )
        line, run, total = 1, 0, 0
        while True:
            try:
                chunk = f.read(1 << 20)
            except OSError as e:
                raise ClientError(f"{name}: cannot read it: {e.strerror}") from None
            if not chunk:
                break
            total += len(chunk)
            if total > max_bytes:
                raise ClientError(f"{name}: grew past {max_bytes} bytes while being read")
            start = 0
            while True:
                nl = chunk.find(b"\n", start)
                seg = (nl if nl != -1 else len(chunk)) - start
                if run + seg > max_line:
                    raise ClientError(
                        f"{name}:{line}: line longer than {max_line} bytes: not a laminate file "
                        "([commands] max_line_bytes in the cell file)"
                    )
                if nl == -1:
                    run += seg
                    break
                run, line, start = 0, line + 1, nl + 1


def course_data(specs, cell, limits=None, repair: bool = False):
    """The courses of ``specs`` (CourseSpec list from :func:`expand`) as the daemon lays them,
    read here with this user's permissions: each stacked on the plies below it
    (:func:`layla_planner.placement.course_as_laid`) with its file's mold box and the mold surface
    of its layer (:func:`layla_planner.surface.laminate_mold`, as ``layla plan`` builds it: the
    cell's ``[mold] mesh``, whose digest only is sent — the planner reads its own cell's mesh —
    else reconstructed from all waypoints of the file). ``repair``: ``--repair``."""
    from layla_planner.laminate import index_laminate
    from layla_planner.layer_checks import layer_evidence
    from layla_planner.messages import CourseData, MoldData
    from layla_planner.placement import MoldBox, Placement, course_as_laid, resolve_stacking
    from layla_planner.surface import SurfaceError, file_digest, laminate_mold

    files: dict[str, tuple] = {}
    out = []
    for sp in specs:
        f = files.get(sp.source)
        if f is None:
            lim = limits or cell.commands
            check_laminate_file(sp.source, lim.max_laminate_bytes, lim.max_line_bytes)
            idx = index_laminate(sp.source)
            stacking = resolve_stacking(idx, cell, "auto")
            try:
                mesh = cell.mold.mesh
                surface = (
                    laminate_mold(idx, cell, stacking.mode, mesh=mesh, repair=repair),
                    file_digest(mesh) if mesh else "",
                )
            except SurfaceError as e:
                raise ClientError(str(e)) from None
            layers = layer_evidence([idx.read(e) for e in idx.entries])
            f = files[sp.source] = (
                idx,
                stacking,
                MoldBox.from_index(idx, cell, Placement(), stacking),
                surface,
                layers,
            )
        idx, stacking, box, (mold, digest), layers = f
        _refuse_layer_defects(idx, sp, layers.get((sp.layer, sp.course)), cell)
        c = course_as_laid(idx, sp.layer, sp.course, cell, stacking=stacking)
        out.append(CourseData.for_course(c, sp.reversed, box, MoldData.of(mold, sp.layer, digest), repair))
    return out


def _refuse_layer_defects(index, spec, layer, cell) -> None:
    """A course that its layer shows is not to be laid as given (mis-paired, a copy of another)
    is not enqueued: the daemon's planner sees one course at a time and could not tell.

    Raises:
        ClientError: naming the defect, the file and line, and what to do.
    """
    if layer is None or not (layer.mirrored or any(o.duplicate for o in layer.overlaps)):
        return
    from layla_planner.defects import find_defects

    course = index.read(spec.layer, spec.course)
    for d in find_defects(course, cell.process.min_course_length, layer):
        if d.blocking and (d.figures or {}).get("found_in_layer", d.kind.name == "DUPLICATE_COURSE"):
            fix = (
                "write a repaired file with `layla check FILE --repair --out FIXED.txt` and enqueue that"
                if d.certain
                else "correct the export"
            )
            raise ClientError(
                f"{spec.source} L{spec.layer} C{spec.course}: {d.kind.value} (line {d.line}): {d.message}; {fix}"
            )


def enqueue_requests(cell, items, max_bytes: int | None = None):
    """EnqueueRequests (signed) for ``items`` (CourseData), each under the daemon's size cap."""
    from layla_planner import bus
    from layla_planner.messages import EnqueueRequest

    limit = int(0.95 * (max_bytes or cell.commands.max_enqueue_bytes)) - 1024
    parts: list[list] = []
    cur: list = []
    size = 0
    for it in items:
        n = len(bus.pack(it))
        if n > limit:
            raise ClientError(
                f"{it.source} L{it.layer} C{it.course}: {n} bytes of course data, more than one "
                f"enqueue message may carry ({limit}; [commands] max_enqueue_bytes)"
            )
        if cur and size + n > limit:
            parts.append(cur)
            cur, size = [], 0
        cur.append(it)
        size += n
    if cur:
        parts.append(cur)
    return [signed(cell, EnqueueRequest(items=p)) for p in parts]


def send_enqueue(cell, items, timeout: float, session=None):
    """Enqueue CourseData ``items`` (in several messages when large); returns (message, ids)."""
    reqs = enqueue_requests(cell, items)
    ids: list[int] = []
    msg = ""
    for k, req in enumerate(reqs):
        try:
            reply = call(cell, "enqueue", req, timeout, session=session)
        except ClientError as e:
            if not ids:
                raise
            raise ClientError(
                f"{e} — after {k} of {len(reqs)} parts of this enqueue were queued "
                f"(jobs {ids[0]}–{ids[-1]}); `layla cancel {ids[0]}-{ids[-1]}` removes them",
                status=1,
            ) from None
        ids += reply.ids
        msg = reply.message
    if len(reqs) > 1:
        msg = msg.replace(
            f"enqueued {len(reqs[-1].items)} course(s)", f"enqueued {len(ids)} course(s) in {len(reqs)} parts"
        )
    return msg, ids
