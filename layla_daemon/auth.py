"""The operator token: who may move the robot or change the queue.

Commands that move the robot or change the queue (:data:`PROTECTED_VERBS`) must carry the
content of the cell's token file; ``status`` and ``queue`` stay open. The daemon creates the file
at its first start (a random secret, mode 0600, owner: the daemon's user); the cell's operators
get read access to it (``chgrp operators FILE; chmod 0640 FILE``) and nobody else. The file is
named by ``[commands] token_file`` in the cell file, by default ``operator.token`` next to the
queue file.

The daemon reads the file once at start. The token is compared in constant time.

The client's side (:func:`read_token`, :func:`client_name`) imports little: it is on the path
of every ``layla abort``; the daemon's side imports what it needs when called.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

import msgspec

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
    import logging
    import secrets

    log = logging.getLogger("layla.daemon")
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
    import hmac

    return bool(given) and hmac.compare_digest(given.encode(), expected.encode())


def client_name() -> str:
    """``user@host pid`` of this process, sent with commands for the daemon's log."""
    import getpass

    try:
        user = getpass.getuser()
    except Exception:
        user = f"uid {os.getuid()}"
    return f"{user}@{os.uname().nodename} pid {os.getpid()}"  # the host name, without importing socket


# --- identities: commands signed with the operator's certificate --------------------------------
# A client whose cell file has certificates ([zenoh] tls_cert / tls_key, the ones its TLS link to
# the router presents) signs each command that needs an operator: the query's attachment carries
# its certificate, the time, a nonce and an ECDSA/RSA/Ed25519 signature over the key expression,
# those and the payload's SHA-256. The daemon checks that the cell's authority ([zenoh] tls_ca)
# signed the certificate, that its common name is one of [commands] operators, the signature, that
# the time is within ±SIGNATURE_WINDOW s of its own and that the nonce is new. The router's mutual
# TLS keeps everybody without a certificate of the cell off the bus; this says who the operator is.

#: How far the time a client signed a command may be from the daemon's clock, s.
SIGNATURE_WINDOW = 120.0
_SIG_DOMAIN = b"layla-command-v1\0"


class IdentityError(RuntimeError):
    """A signed command that cannot be accepted, or certificates that cannot be used (why)."""


class Signature(msgspec.Struct, forbid_unknown_fields=True):
    """The attachment of a signed command (msgpack)."""

    cert: bytes
    """The operator's certificate, PEM."""
    time: float
    """When it was signed, s since the epoch (the client's clock)."""
    nonce: bytes
    """16 random bytes: a command replayed is refused."""
    sig: bytes
    """Signature of :func:`_signed_bytes` with the certificate's key."""


def _signed_bytes(key: str, time_s: float, nonce: bytes, payload: bytes) -> bytes:
    import hashlib

    return b"\0".join(
        (_SIG_DOMAIN, key.encode(), repr(float(time_s)).encode(), nonce, hashlib.sha256(payload).digest())
    )


def _hash():
    from cryptography.hazmat.primitives import hashes

    return hashes.SHA256()


def sign_command(key: str, payload: bytes, cert_path: str, key_path: str) -> bytes:
    """The attachment for a command on ``key`` with ``payload``, signed with ``key_path``.

    Raises :class:`IdentityError` when the files cannot be read or used."""
    import secrets
    import time

    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ec, ed25519, padding, rsa

    try:
        cert = Path(cert_path).read_bytes()
        pkey = serialization.load_pem_private_key(Path(key_path).read_bytes(), password=None)
    except OSError as e:
        raise IdentityError(f"cannot read the certificate or key to sign the command: {e}") from None
    except (ValueError, TypeError) as e:
        raise IdentityError(f"{key_path}: not an unencrypted PEM private key: {e}") from None
    t, nonce = time.time(), secrets.token_bytes(16)
    data = _signed_bytes(key, t, nonce, payload)
    if isinstance(pkey, ec.EllipticCurvePrivateKey):
        sig = pkey.sign(data, ec.ECDSA(_hash()))
    elif isinstance(pkey, rsa.RSAPrivateKey):
        sig = pkey.sign(data, padding.PKCS1v15(), _hash())
    elif isinstance(pkey, ed25519.Ed25519PrivateKey):
        sig = pkey.sign(data)
    else:
        raise IdentityError(f"{key_path}: a {type(pkey).__name__} cannot sign commands (use EC, RSA or Ed25519)")
    return msgspec.msgpack.encode(Signature(cert=cert, time=t, nonce=nonce, sig=sig))


def common_name(cert) -> str:
    """The subject common name of a ``cryptography`` certificate ('' when it has none)."""
    from cryptography.x509.oid import NameOID

    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else ""


class IdentityChecker:
    """The daemon's side: who signed a command (:meth:`verify`). Thread-safe."""

    def __init__(self, ca_path: str, operators: list[str] | tuple[str, ...]):
        from cryptography import x509

        self.operators = tuple(operators)
        self.ca = None
        if ca_path:
            try:
                self.ca = x509.load_pem_x509_certificate(Path(ca_path).read_bytes())
            except (OSError, ValueError) as e:
                raise IdentityError(f"{ca_path}: cannot load the cell's certificate authority: {e}") from None
        self._seen: dict[bytes, float] = {}
        import threading

        self._lock = threading.Lock()

    def verify(self, key: str, payload: bytes, attachment: bytes) -> str:
        """The common name of the operator who signed this command; raises :class:`IdentityError`
        saying why it is not accepted (unknown authority, not an operator, bad signature …)."""
        import time

        from cryptography import x509
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives.asymmetric import ec, ed25519, padding, rsa

        if self.ca is None:
            raise IdentityError(
                "this daemon has no certificate authority ([zenoh] tls_ca): it cannot check signed commands"
            )
        try:
            s = msgspec.msgpack.decode(attachment, type=Signature)
            cert = x509.load_pem_x509_certificate(s.cert)
        except (msgspec.DecodeError, msgspec.ValidationError, ValueError) as e:
            raise IdentityError(f"the command's signature cannot be read: {e}") from None
        cn = common_name(cert)
        try:
            cert.verify_directly_issued_by(self.ca)
        except (ValueError, TypeError, InvalidSignature):
            raise IdentityError(
                f"certificate {cn!r} is not signed by this cell's certificate authority ({common_name(self.ca)!r})"
            ) from None
        now = time.time()
        if not (cert.not_valid_before_utc.timestamp() <= now <= cert.not_valid_after_utc.timestamp()):
            raise IdentityError(
                f"certificate {cn!r} is not valid now (valid {cert.not_valid_before_utc} … {cert.not_valid_after_utc})"
            )
        data = _signed_bytes(key, s.time, s.nonce, payload)
        pub = cert.public_key()
        try:
            if isinstance(pub, ec.EllipticCurvePublicKey):
                pub.verify(s.sig, data, ec.ECDSA(_hash()))
            elif isinstance(pub, rsa.RSAPublicKey):
                pub.verify(s.sig, data, padding.PKCS1v15(), _hash())
            elif isinstance(pub, ed25519.Ed25519PublicKey):
                pub.verify(s.sig, data)
            else:
                raise InvalidSignature
        except InvalidSignature:
            raise IdentityError(
                f"the signature of {cn!r} does not match the command (altered, or not its key)"
            ) from None
        if abs(now - s.time) > SIGNATURE_WINDOW:
            raise IdentityError(
                f"command signed by {cn!r} {now - s.time:+.0f} s ago: more than {SIGNATURE_WINDOW:g} s off "
                "(replayed, or the clocks of client and cell computer differ: run NTP)"
            )
        with self._lock:
            for n, t in [(n, t) for n, t in self._seen.items() if now - t > 2 * SIGNATURE_WINDOW]:
                del self._seen[n]
            if s.nonce in self._seen:
                raise IdentityError(f"command signed by {cn!r} was already received once (replayed)")
            self._seen[s.nonce] = now
        if cn not in self.operators:
            named = ", ".join(repr(o) for o in self.operators) or "none"
            raise IdentityError(
                f"{cn!r} is not an operator of this cell (the cell file's [commands] operators: {named}); "
                "it may watch (status, queue) but not move the robot or change the queue"
            )
        return cn
