"""The deployment PKI and its Zenoh configs: real Zenoh sessions over mutual TLS on 127.0.0.1.

A zenoh queryable per endpoint stands in for the policy server: it runs with the server's
config (TLS listener, mTLS, ACL) and answers ``ok`` on every key, so whatever a role does
not get is what the ACL (or the TLS handshake) refused.
"""

from __future__ import annotations

import json
import socket
import stat
import threading
import time

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import NameOID

from policylib.errors import ConfigError
from policylib.serve.protocol import Keys
from policylib.serve.secure import ROLES, SERVER, init_secure
from policylib.serve.zconfig import free_port

ROBOT = "robot0"
KEYS = Keys(ROBOT)
ENDPOINTS = {"act": KEYS.act, "select": KEYS.select, "status": KEYS.status, "add": KEYS.add, "prefetch": KEYS.prefetch}
#: What each role may query (every role may read status).
ALLOWED = {
    "controller": {"act", "status"},
    "supervisor": {"select", "prefetch", "status"},
    "trainer": {"add", "status"},
    "operator": {"act", "select", "status", "add", "prefetch"},
}
GET_TIMEOUT = 2.0


class Server:
    """A zenoh session with the server's config, a queryable per endpoint and an events subscriber."""

    def __init__(self, config_path) -> None:
        self.session = zenoh.open(zenoh.Config.from_file(str(config_path)))
        self.queryables = [
            self.session.declare_queryable(key, (lambda k: lambda q: q.reply(k, b"ok"))(key))
            for key in ENDPOINTS.values()
        ]
        self.token = self.session.liveliness().declare_token(KEYS.alive)
        self.events: list[bytes] = []
        self.subscriber = self.session.declare_subscriber(
            f"{KEYS.events}/**", lambda s: self.events.append(s.payload.to_bytes())
        )

    def close(self) -> None:
        self.session.close()


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return init_secure(tmp_path_factory.mktemp("pki"), ROBOT, port=free_port())


@pytest.fixture(scope="module")
def server(pki):
    srv = Server(pki.configs[SERVER])
    yield srv
    srv.close()


def _open(config_path) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_file(str(config_path)))


def _replies(session: zenoh.Session, key: str) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(key, timeout=GET_TIMEOUT) if r.ok is not None]


def _wait_for(predicate, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def _client_config(endpoint: str, **tls: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    for name, value in tls.items():
        conf.insert_json5(f"transport/link/tls/{name}", json.dumps(value))
    return conf


# --------------------------------------------------------------------------- the files


def test_layout_certificates_and_configs(pki):
    ca = x509.load_pem_x509_certificate(pki.ca_cert.read_bytes())
    bc = ca.extensions.get_extension_for_class(x509.BasicConstraints).value
    assert (bc.ca, bc.path_length) == (True, 0)
    for name in (*ROLES, SERVER):
        cert_path, key_path = pki.certs[name]
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        assert cert.version == x509.Version.v3
        assert cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is False
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == f"{ROBOT}-{name}"
        assert cert.issuer == ca.subject
        assert stat.S_IMODE(key_path.stat().st_mode) == 0o600
        zenoh.Config.from_file(str(pki.configs[name]))  # zenoh accepts every config
    assert stat.S_IMODE(pki.ca_key.stat().st_mode) == 0o600
    server_cert = x509.load_pem_x509_certificate(pki.certs[SERVER][0].read_bytes())
    san = server_cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["localhost"]
    assert [str(ip) for ip in san.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    conf = json.loads(pki.configs[SERVER].read_text().split("\n", 1)[1])
    assert conf["listen"]["endpoints"] == list(pki.listen) and pki.listen[0].startswith("tls/127.0.0.1:")
    assert conf["transport"]["link"]["tls"]["enable_mtls"] is True
    assert conf["transport"]["link"]["protocols"] == ["tls"]
    acl = conf["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert {s["cert_common_names"][0] for s in acl["subjects"]} == {f"{ROBOT}-{n}" for n in (*ROLES, SERVER)}


def test_init_refuses_to_overwrite_and_bad_arguments(pki, tmp_path):
    with pytest.raises(ConfigError, match="refusing to overwrite"):
        init_secure(pki.dir, ROBOT)
    with pytest.raises(ConfigError, match="roles must be"):
        init_secure(tmp_path / "a", ROBOT, roles=("janitor",))
    with pytest.raises(ConfigError, match="invalid robot id"):
        init_secure(tmp_path / "b", "robot/*")


# --------------------------------------------------------------------------- who gets in


def test_no_certificate_no_connection(pki, server):
    conf = _client_config(pki.connect[0], root_ca_certificate=str(pki.ca_cert))
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)


def test_certificate_from_another_ca_no_connection(pki, server, tmp_path):
    other = init_secure(tmp_path / "other", ROBOT, port=free_port())  # same common names, another CA
    cert, key = other.certs["operator"]
    conf = _client_config(
        pki.connect[0],
        root_ca_certificate=str(pki.ca_cert),
        connect_certificate=str(cert),
        connect_private_key=str(key),
        enable_mtls=True,
    )
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)


def test_plain_tcp_to_the_tls_port_gets_nothing(pki, server):
    port = int(pki.listen[0].rsplit(":", 1)[1])
    with pytest.raises(zenoh.ZError):
        zenoh.open(_client_config(f"tcp/127.0.0.1:{port}"))
    peer = zenoh.Config()  # a peer does not fail on open; it reaches nothing
    peer.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    peer.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(peer) as session:
        assert _replies(session, KEYS.status) == []
    with socket.create_connection(("127.0.0.1", port), timeout=5) as raw:
        raw.sendall(b"\x00" * 64)  # not a TLS ClientHello: at most a TLS alert comes back
        answer = raw.recv(4096)
    assert answer == b"" or answer[0] == 0x15


# --------------------------------------------------------------------------- what each role may do


@pytest.mark.parametrize("role", ROLES)
def test_each_role_gets_replies_only_where_its_acl_allows(pki, server, role):
    with _open(pki.configs[role]) as session:
        answered = {name for name, key in ENDPOINTS.items() if _replies(session, key) == [b"ok"]}
    assert answered == ALLOWED[role]


def test_events_only_from_roles_allowed_to_publish(pki, server):
    supervised: list[bytes] = []
    got = threading.Event()

    def on_event(sample: zenoh.Sample) -> None:
        supervised.append(sample.payload.to_bytes())
        if supervised[-1] == b"from-controller":
            got.set()

    with _open(pki.configs["supervisor"]) as sup, _open(pki.configs["trainer"]) as trainer:
        with _open(pki.configs["controller"]) as ctl:
            sub = sup.declare_subscriber(f"{KEYS.events}/**", on_event)
            assert _replies(sup, KEYS.status) == [b"ok"]  # the declaration has reached the server
            trainer.put(KEYS.events, b"from-trainer")
            trainer.put(KEYS.controller_events, b"from-trainer")
            assert _replies(trainer, KEYS.status) == [b"ok"]  # the put was processed before this reply
            assert b"from-trainer" not in server.events
            assert _wait_for(lambda: _replies(ctl, KEYS.status) == [b"ok"])
            ctl.put(KEYS.events, b"forged-by-controller")  # the server's key: denied
            ctl.put(KEYS.controller_events, b"from-controller")
            assert got.wait(10.0), "the supervisor did not receive the controller's event"
            assert _wait_for(lambda: b"from-controller" in server.events)
            sub.undeclare()
    assert b"from-trainer" not in supervised
    assert b"forged-by-controller" not in supervised and b"forged-by-controller" not in server.events


def test_a_controller_cannot_publish_server_events(pki, server):
    """The ACL keeps a controller off the server's ``events``; on its own key, server kinds are ignored."""
    from policylib.serve import protocol
    from policylib.serve.client import PolicyClient, subscribe_events

    heard: list[str] = []
    done = threading.Event()

    def on_event(ev) -> None:
        heard.append(ev.event)
        if ev.event == "episode":
            done.set()

    with _open(pki.configs["supervisor"]) as sup, _open(pki.configs["controller"]) as ctl_session:
        subscribe_events(sup, on_event, ROBOT)
        assert _replies(sup, KEYS.status) == [b"ok"]  # the declaration has reached the server
        ctl = PolicyClient(ROBOT, session=ctl_session)
        assert _wait_for(lambda: _replies(ctl_session, KEYS.status) == [b"ok"])
        ctl_session.put(KEYS.events, protocol.encode_event("task_selected", robot=ROBOT, task="forged-v3"))
        for kind in protocol.SELECTED_EVENTS:  # on events/controller: server kinds (and the older name), ignored
            ctl.publish_event(kind, task="forged-v3")
        ctl.publish_event("episode", task="reach-v3", success=True, steps=10)
        assert done.wait(10.0), "the supervisor did not receive the controller's episode"
        server.session.put(KEYS.events, protocol.encode_event("task_selected", robot=ROBOT, task="real-v3"))
        assert _wait_for(lambda: heard.count("task_selected") == 1)
    assert heard == ["episode", "task_selected"]  # the server's own task_selected only


def test_controller_cannot_subscribe_to_events(pki, server):
    heard: list[bytes] = []
    with _open(pki.configs["controller"]) as ctl, _open(pki.configs["supervisor"]) as sup:
        ctl.declare_subscriber(f"{KEYS.events}/**", lambda s: heard.append(s.payload.to_bytes()))
        sup_heard = threading.Event()
        sup.declare_subscriber(f"{KEYS.events}/**", lambda s: sup_heard.set())
        assert _replies(ctl, KEYS.status) == [b"ok"] and _replies(sup, KEYS.status) == [b"ok"]
        server.session.put(KEYS.events, b"from-server")
        assert sup_heard.wait(10.0), "the supervisor did not receive the server's event"
        assert _replies(ctl, KEYS.status) == [b"ok"]  # anything sent to the controller before this reply is in
    assert heard == []


@pytest.mark.parametrize("role", ROLES)
def test_only_the_supervisor_and_operator_see_the_servers_presence(pki, server, role):
    with _open(pki.configs[role]) as session:
        assert _replies(session, KEYS.status) == [b"ok"]  # connected and routed
        alive = [str(r.ok.key_expr) for r in session.liveliness().get(KEYS.alive, timeout=GET_TIMEOUT) if r.ok]
    assert (alive == [KEYS.alive]) == (role in ("supervisor", "operator")), alive
