"""Operators on a network: the ``[zenoh]`` section's checks, what counts as unprotected, and
commands signed with an operator's certificate (the daemon's :class:`IdentityChecker`)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import msgspec
import pytest

from layla_daemon.auth import IdentityChecker, IdentityError, Signature, sign_command
from layla_planner import bus
from layla_planner.cell import ConfigError, ZenohConfig, load_cell
from tlscerts import CertAuthority

REPO = Path(__file__).resolve().parents[1]
KEY = "layla/press1/cmd/enqueue"


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    ca = CertAuthority(d)
    for cn in ("alice", "mallory"):
        ca.issue(cn)
    CertAuthority(d / "other", "another CA").issue("alice")  # same name, wrong authority
    return d


def test_a_signed_command_names_its_operator(pki):
    chk = IdentityChecker(str(pki / "ca.pem"), ["alice"])
    payload = b"\x81\xa7version\x01" * 100
    att = sign_command(KEY, payload, str(pki / "alice.pem"), str(pki / "alice-key.pem"))
    assert chk.verify(KEY, payload, att) == "alice"
    with pytest.raises(IdentityError, match="already received once"):
        chk.verify(KEY, payload, att)  # replayed


@pytest.mark.parametrize("case", ["payload", "key", "not-operator", "other-ca", "old", "garbage"])
def test_a_signed_command_is_refused_saying_why(pki, case):
    chk = IdentityChecker(str(pki / "ca.pem"), ["alice"])
    payload = b"courses"
    who = "mallory" if case == "not-operator" else "alice"
    folder = pki / "other" if case == "other-ca" else pki
    att = sign_command(KEY, payload, str(folder / f"{who}.pem"), str(folder / f"{who}-key.pem"))
    key = KEY
    if case == "payload":
        payload = b"other courses"
    elif case == "key":
        key = "layla/press1/cmd/resume"  # a signed enqueue does not authorise a resume
    elif case == "old":
        s = msgspec.msgpack.decode(att, type=Signature)
        att = msgspec.msgpack.encode(msgspec.structs.replace(s, time=s.time - 3600))
    elif case == "garbage":
        att = b"\x00\x01"
    expected = {
        "payload": "does not match the command",
        "key": "does not match the command",
        "not-operator": "'mallory' is not an operator",
        "other-ca": "not signed by this cell's certificate authority",
        "old": "does not match the command",  # the time is signed too: changed, the signature fails
        "garbage": "cannot be read",
    }[case]
    with pytest.raises(IdentityError, match=expected):
        chk.verify(key, payload, att)


def test_no_authority_no_signed_commands(pki):
    att = sign_command(KEY, b"x", str(pki / "alice.pem"), str(pki / "alice-key.pem"))
    with pytest.raises(IdentityError, match="no certificate authority"):
        IdentityChecker("", ["alice"]).verify(KEY, b"x", att)


def test_what_counts_as_unprotected(pki):
    ca, cert, key = (str(pki / n) for n in ("ca.pem", "alice.pem", "alice-key.pem"))
    cases = [
        (ZenohConfig(), []),  # the loopback default
        (ZenohConfig(mode="client", connect=["tcp/127.0.0.1:7447"]), []),
        (ZenohConfig(mode="client", connect=["tcp/[::1]:7447"]), []),
        (ZenohConfig(mode="client", connect=["tcp/10.0.0.5:7447"]), ["plain TCP off loopback"]),
        (ZenohConfig(mode="client", connect=["tcp/router.shop:7447"]), ["plain TCP off loopback"]),
        (ZenohConfig(mode="client", connect=["tls/10.0.0.5:7447"], tls_ca=ca, tls_cert=cert, tls_key=key), []),
        (ZenohConfig(mode="peer", multicast_scouting=True), ["multicast scouting"]),
    ]
    for cfg, problems in cases:
        got = bus.insecure_links(bus.build_config(cfg, cell="press1", role="daemon"))
        assert len(got) == len(problems) and all(p in g for p, g in zip(problems, got)), (cfg, got)
    with pytest.raises(bus.BusConfigError, match="the planner refuses to run unprotected.*--insecure"):
        bus.refuse_insecure(ZenohConfig(mode="client", connect=["tcp/10.0.0.5:7447"]), "planner")
    bus.refuse_insecure(ZenohConfig(mode="client", connect=["tcp/10.0.0.5:7447"]), "client")  # clients: not checked
    z = bus.build_config(ZenohConfig(listen=["tcp/0.0.0.0:7447"]), role="router")
    assert bus.config_value(z, "mode") == "router" and bus.insecure_links(z)


def test_zenoh_section_errors_name_the_key(tmp_path, pki):
    def load(text):
        f = tmp_path / "cell.toml"
        f.write_text(text)
        return load_cell(f)

    with pytest.raises(ConfigError, match=r"`zenoh.mode` = 'router' is not one of peer, client"):
        load('[zenoh]\nmode = "router"\n')
    with pytest.raises(ConfigError, match=r'"client" needs `zenoh.connect`'):
        load('[zenoh]\nmode = "client"\n')
    with pytest.raises(ConfigError, match=r"`zenoh.connect`: '10.0.0.5:7447' is not a zenoh endpoint"):
        load('[zenoh]\nmode = "client"\nconnect = ["10.0.0.5:7447"]\n')
    with pytest.raises(ConfigError, match=r"is TLS but the certificates are not all set"):
        load('[zenoh]\nmode = "client"\nconnect = ["tls/10.0.0.5:7447"]\n')
    with pytest.raises(ConfigError, match=r"`zenoh.tls_cert` = 'nope.pem': no such file"):
        load(f'[zenoh]\ntls_ca = "{pki / "ca.pem"}"\ntls_cert = "nope.pem"\ntls_key = "k.pem"\n')
    (tmp_path / "tls").mkdir()
    for n in ("ca.pem", "alice.pem", "alice-key.pem"):
        (tmp_path / "tls" / n).write_bytes((pki / n).read_bytes())
    cell = load(
        '[zenoh]\nmode = "client"\nconnect = ["tls/10.0.0.5:7447"]\n'
        'tls_ca = "tls/ca.pem"\ntls_cert = "tls/alice.pem"\ntls_key = "tls/alice-key.pem"\n'
        '[commands]\noperators = ["alice", "bob"]\n'
    )
    assert cell.zenoh.tls_ca == str(tmp_path / "tls" / "ca.pem")  # relative to the cell file
    assert cell.commands.operators == ["alice", "bob"]


def test_daemon_refuses_plain_tcp_off_loopback_unless_insecure(tmp_path):
    f = tmp_path / "cell.toml"
    f.write_text('[zenoh]\nmode = "client"\nconnect = ["tcp/192.0.2.7:7447"]\n')
    r = subprocess.run(
        [sys.executable, "-m", "cli", "daemon", "--cell", str(f), "--queue", str(tmp_path / "q.sqlite")],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    assert r.returncode == 2, r.stderr
    assert "the daemon refuses to run unprotected: connect to tcp/192.0.2.7:7447: plain TCP off loopback" in r.stderr
    assert not (tmp_path / "q.sqlite").exists()  # refused before anything started
