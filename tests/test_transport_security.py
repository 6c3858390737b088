"""Transport security with real Zenoh sessions on loopback: the default endpoints listen on
127.0.0.1 only; tls/ endpoints with a CA the operator makes; user/password authentication.
A peer without TLS, with another CA's view of the server, or with a wrong password receives
nothing and delivers nothing."""
from __future__ import annotations

import dataclasses
import threading
import time

import pytest
from security_helpers import make_ca, make_credentials, make_server_cert

from rpf.common.config import MetricsConfig, RunConfig, TransportConfig
from rpf.wire.transport import Transport, free_tcp_port, role_endpoints

pytestmark = [pytest.mark.timeout(120), pytest.mark.slow]


def _listening_addresses(port: int) -> set[str]:
    """Local addresses bound to `port` in LISTEN state, from /proc/net/tcp{,6}."""
    out = set()
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = open(name).read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.split(":")
            if int(p, 16) == port and state == "0A":
                out.add(addr)
    return out


def test_default_endpoints_listen_on_loopback_only():
    cfg = RunConfig()
    for ep in cfg.transport.replay_listen + cfg.transport.learner_listen:
        assert ep.startswith("tcp/127.0.0.1:"), ep
    assert MetricsConfig().host == "127.0.0.1"
    port = free_tcp_port()
    t = dataclasses.replace(cfg.transport, replay_listen=[f"tcp/127.0.0.1:{port}"])
    with Transport.for_role(t, "replay"):
        time.sleep(0.3)
        assert _listening_addresses(port) == {"0100007F"}       # 127.0.0.1, nothing else
    assert role_endpoints(cfg.transport, "actor")[0] == []      # actors listen on nothing


def _delivers(server: TransportConfig, client: TransportConfig, wait_s: float = 3.0) -> bool:
    """True if a put by `client` reaches a subscriber of `server` (and a reply comes back)."""
    got = threading.Event()
    with Transport.for_role(server, "replay") as srv:
        srv.subscribe("sec/x", lambda _b: got.set())
        with Transport.for_role(client, "actor") as cli:
            deadline = time.monotonic() + wait_s
            while time.monotonic() < deadline and not got.is_set():
                cli.put("sec/x", b"hello")
                time.sleep(0.1)
    return got.is_set()


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    ca = make_ca(d)
    crt, key = make_server_cert(d, ca, ["localhost", "127.0.0.1"])
    other_ca = make_ca(d, "other")
    return {"ca": str(ca[0]), "crt": str(crt), "key": str(key), "other_ca": str(other_ca[0]), "dir": d}


def _tls(pki, port: int, ca: str | None = None, **extra) -> tuple[TransportConfig, TransportConfig]:
    ep = f"tls/localhost:{port}"
    server = TransportConfig(replay_listen=[ep], learner_listen=[], tls_root_ca=pki["ca"],
                             tls_certificate=pki["crt"], tls_private_key=pki["key"], **extra.get("server", {}))
    client = TransportConfig(replay_listen=[ep], learner_listen=[], tls_root_ca=ca or pki["ca"],
                             **extra.get("client", {}))
    return server, client


def test_tls_with_the_operators_ca_delivers_and_strangers_do_not(pki):
    server, client = _tls(pki, free_tcp_port())
    assert _delivers(server, client)
    server, wrong_ca = _tls(pki, free_tcp_port(), ca=pki["other_ca"])
    assert not _delivers(server, wrong_ca)                      # the server's certificate is not trusted
    server, _ = _tls(pki, free_tcp_port())
    plain = TransportConfig(replay_listen=[server.replay_listen[0].replace("tls/", "tcp/")], learner_listen=[])
    assert not _delivers(server, plain)                         # no TLS: no session


def test_user_password_authentication_on_top_of_tls(pki):
    d = pki["dir"]
    srv_pw, srv_dict = make_credentials(d, "replay", "s3rvice", {"actor": "right-pass"})
    act_pw, act_dict = make_credentials(d, "actor", "right-pass", {"replay": "s3rvice"})
    bad_pw, _ = make_credentials(d, "intruder", "wrong-pass", {"replay": "s3rvice"})
    srv_auth = {"auth_user": "replay", "auth_password_file": str(srv_pw), "auth_dictionary_file": str(srv_dict)}
    good = {"auth_user": "actor", "auth_password_file": str(act_pw), "auth_dictionary_file": str(act_dict)}
    bad = dict(good, auth_password_file=str(bad_pw))
    server, client = _tls(pki, free_tcp_port(), server=srv_auth, client=good)
    assert _delivers(server, client)
    server, client = _tls(pki, free_tcp_port(), server=srv_auth, client=bad)
    assert not _delivers(server, client)                        # wrong password: nothing delivered
    server, client = _tls(pki, free_tcp_port(), server=srv_auth)
    assert not _delivers(server, client)                        # no credentials at all


def test_missing_or_unreadable_security_files_are_named(pki, tmp_path):
    port = free_tcp_port()
    with pytest.raises(ValueError, match="transport.tls_certificate"):
        Transport.for_role(TransportConfig(replay_listen=[f"tls/localhost:{port}"], tls_root_ca=pki["ca"]), "replay")
    with pytest.raises(ValueError, match="transport.tls_root_ca"):
        Transport.for_role(TransportConfig(replay_listen=[f"tls/localhost:{port}"], learner_listen=[]), "actor")
    with pytest.raises(ValueError, match="auth_password_file.*no readable file"):
        Transport.for_role(TransportConfig(replay_listen=[f"tcp/127.0.0.1:{port}"], auth_user="a",
                                           auth_password_file=str(tmp_path / "nope"),
                                           auth_dictionary_file=pki["ca"]), "actor")
