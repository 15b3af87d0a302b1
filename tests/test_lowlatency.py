"""Zenoh's low-latency unicast transport as an operator option (``--lowlatency``): both ends set
it and a query gets its reply; a link with only one end set falls back to zenoh's default
transport without QoS, and still answers. The transport does not fragment: a low-latency client
refuses a request above ``zconfig.LOWLATENCY_MAX_PAYLOAD``, a push goes over the default
transport, and a low-latency server warns of a reply above the limit."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh
from service_helpers import subprocess_env

from policylib.errors import TooLarge
from policylib.serve import zconfig
from tests.conftest import REPO, run_cli

KEY = "policylib/test/lowlatency"


def test_the_option_sets_both_keys(tmp_path):
    conf = zconfig.build_config("peer", lowlatency=True)
    assert json.loads(conf.get_json("transport/unicast/lowlatency")) is True
    assert json.loads(conf.get_json("transport/unicast/qos/enabled")) is False
    assert json.loads(conf.get_json("scouting/gossip/enabled")) is False  # see test_many_lowlatency_peers
    assert zconfig.is_lowlatency(conf)
    assert zconfig.is_lowlatency(zconfig.client_config(lowlatency=True))
    assert zconfig.is_lowlatency(zconfig.server_config(lowlatency=True))
    plain = zconfig.client_config()
    assert not zconfig.is_lowlatency(plain) and json.loads(plain.get_json("transport/unicast/qos/enabled")) is True
    file = tmp_path / "ll.json5"
    file.write_text(json.dumps({"transport": {"unicast": {"lowlatency": True, "qos": {"enabled": False}}}}))
    assert zconfig.is_lowlatency(zconfig.client_config(config_file=file))  # without the option: the file's setting
    file.write_text(json.dumps({"transport": {"unicast": {"lowlatency": False}}}))
    assert not zconfig.is_lowlatency(zconfig.client_config(config_file=file))
    assert not zconfig.is_lowlatency(object())  # not a config


def _first_transport(session: zenoh.Session, events: list) -> zenoh.Transport:
    """The first transport the session opened (``info.transports()`` itself fails on a low-latency link)."""
    deadline = time.monotonic() + 30
    while not events:
        assert time.monotonic() < deadline, "no transport opened"
        time.sleep(0.01)
    return events[0].transport


@pytest.mark.parametrize("server_ll, client_ll", [(True, True), (True, False), (False, True)])
def test_a_query_gets_its_reply(server_ll, client_ll):
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    srv = zconfig.open_session(zconfig.build_config("peer", listen=[endpoint], lowlatency=server_ll))
    try:
        events: list = []
        listener = srv.info.declare_transport_events_listener(events.append, history=True)
        queryable = srv.declare_queryable(KEY, lambda q: q.reply(KEY, b"pong:" + q.payload.to_bytes()))
        with zconfig.open_session(zconfig.build_config("peer", connect=[endpoint], lowlatency=client_ll)) as cli:
            replies: list[bytes] = []
            deadline = time.monotonic() + 30
            while not replies:  # until the queryable's declaration has reached the client
                assert time.monotonic() < deadline, "the query never got a reply"
                replies = [r.ok.payload.to_bytes() for r in cli.get(KEY, payload=b"ping", timeout=1) if r.ok]
            assert replies == [b"pong:ping"]
            assert not _first_transport(srv, events).is_qos  # QoS is off on the link when either end turns it off
        queryable.undeclare()
        listener.undeclare()
    finally:
        srv.close()


def test_serve_lowlatency_answers_both_kinds_of_client(tmp_path):
    """``serve --lowlatency``: a low-latency client and a default one both act; the supervisor's
    ``--lowlatency`` reads the status."""
    from service_helpers import TASKS, build_library, offline_actions, start_server, stop_server, subprocess_env

    from policylib.serve.client import PolicyClient

    lib = build_library(tmp_path / "lib", TASKS[:1])
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    log = tmp_path / "server.log"
    proc = start_server(lib.store_dir, endpoint, "ll", "--task", TASKS[0], "--lowlatency", log=log)
    obs = np.random.default_rng(3).normal(size=(4, 39)).astype(np.float32)
    want = offline_actions(lib.store_dir, TASKS[0], obs)
    try:
        for ll in (True, False):
            with PolicyClient("ll", zconfig.client_config([endpoint], lowlatency=ll), timeout=10) as c:
                c.wait_ready(timeout=60)
                np.testing.assert_allclose(np.stack([c.act(o).action for o in obs]), want, rtol=1e-5, atol=1e-5)
        sup = subprocess.run(
            [sys.executable, "-m", "supervisor.cli", "status", "--lowlatency", "-e", endpoint, "-r", "ll", "--json"],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=REPO,
            env=subprocess_env(),
        )
        assert sup.returncode == 0, sup.stderr
        assert json.loads(sup.stdout)["active_task"] == TASKS[0]
    finally:
        assert stop_server(proc) == 0
    assert "zenoh low-latency unicast transport, QoS off" in log.read_text()


def _options(command: str) -> list[str]:
    """The option names of a CLI command's ``--help`` table."""
    p = run_cli(command, "--help", env={"COLUMNS": "200"})
    assert p.returncode == 0, p.stderr
    return re.findall(r"^│\s+(?:\*\s+)?(--[a-z-]+)", p.stdout, re.MULTILINE)


def test_the_controller_takes_the_option_and_push_does_not():
    push = _options("push")
    assert "--zenoh-config" in push and "--lowlatency" not in push
    assert "--lowlatency" in _options("serve")
    p = subprocess.run(
        [sys.executable, "examples/robot_controller.py", "--help"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert p.returncode == 0 and "--lowlatency" in p.stdout


# --------------------------------------------------------------------------- message size


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    """A test library of one task, and an adapter bundle (rank 8) not in its store."""
    from service_helpers import TASKS, build_library

    return build_library(tmp_path_factory.mktemp("ll-lib") / "lib", TASKS[:1])


@pytest.fixture
def ll_server(library, tmp_path):
    """An in-process server on the low-latency transport, over a copy of the library's store."""
    from service_helpers import TASKS

    from policylib.serve.server import PolicyServer

    store_dir = tmp_path / "store"
    shutil.copytree(library.store_dir, store_dir)
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    conf = zconfig.server_config([endpoint], lowlatency=True)
    with PolicyServer(store_dir, robot="ll", config=conf, task=TASKS[0]) as server:
        yield server, endpoint


def test_a_lowlatency_client_refuses_a_bundle_above_the_limit(library, ll_server):
    from service_helpers import EXTRA_TASK

    from policylib.serve.client import PolicyClient
    from policylib.serve.protocol import ADD

    server, endpoint = ll_server
    bundle = library.extra_bundle
    assert len(bundle) > zconfig.LOWLATENCY_MAX_PAYLOAD
    refs = server.store.refs()
    conf = zconfig.client_config([endpoint], lowlatency=True)
    with PolicyClient("ll", conf, timeout=10) as client:
        assert client.lowlatency
        client.wait_ready(timeout=60)  # a small request passes
        match = (
            r"request to policylib/ll/adapters/add exceeds the 48,000 byte limit of a session on zenoh's "
            r"low-latency unicast transport, which does not fragment .*send it over a session without the "
            r"low-latency transport \(no --lowlatency\).*falls back to zenoh's default transport"
        )
        with pytest.raises(TooLarge, match=match):
            client.add_adapter(EXTRA_TASK, bundle, timeout=10)
        shared = PolicyClient("ll", session=client.session)  # a shared session: unknown, no check
        assert not shared.lowlatency
        with pytest.raises(TooLarge, match=r"byte request to policylib/ll/adapters/add exceeds the 48,000 byte limit"):
            PolicyClient("ll", session=client.session, lowlatency=True).add_adapter(EXTRA_TASK, bundle)
    assert server.store.refs() == refs and EXTRA_TASK not in refs
    assert server.service("ll").served[ADD] == 0 and server.service("ll").errors[ADD] == 0  # nothing reached the server


def test_a_default_client_pushes_the_bundle_to_a_lowlatency_server(library, ll_server):
    from service_helpers import EXTRA_TASK

    from adapters_store.names import digest_of
    from policylib.serve.client import PolicyClient

    server, endpoint = ll_server
    with PolicyClient("ll", zconfig.client_config([endpoint]), timeout=10) as client:
        assert not client.lowlatency
        client.wait_ready(timeout=60)
        reply = client.add_adapter(EXTRA_TASK, library.extra_bundle, timeout=60)
        assert reply.adapter == digest_of(library.extra_bundle)
        assert client.select(EXTRA_TASK).adapter == reply.adapter
    assert server.store.refs()[EXTRA_TASK] == reply.adapter


def test_a_lowlatency_server_warns_once_of_a_reply_above_the_limit(library, tmp_path):
    """A ``status`` of a large library is larger than the limit: a default-transport client still
    gets it, and the server logs one warning."""
    from service_helpers import TASKS, start_server, stop_server

    from adapters_store import Store
    from policylib.serve import protocol
    from policylib.serve.client import PolicyClient

    store_dir = tmp_path / "store"
    shutil.copytree(library.store_dir, store_dir)
    store = Store(store_dir)
    names = [f"{'t' * 100}-{i:03d}" for i in range(200)]  # about 55 KB of status
    for name in names:
        store.add_adapter(library.bundles[TASKS[0]], name)
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    log = tmp_path / "server.log"
    proc = start_server(store_dir, endpoint, "ll", "--task", TASKS[0], "--lowlatency", log=log)
    try:
        with PolicyClient("ll", zconfig.client_config([endpoint]), timeout=10) as client:
            status = client.wait_ready(timeout=60)
            assert set(names) <= set(status.tasks)
            assert len(client.request(protocol.STATUS, protocol.pack({}))) > zconfig.LOWLATENCY_MAX_PAYLOAD
    finally:
        assert stop_server(proc) == 0
    text = log.read_text()
    assert text.count("exceeds the 48,000 byte limit of zenoh's low-latency unicast transport") == 1, text


_PEER = """
import sys, time
from policylib.serve import zconfig
s = zconfig.open_session(zconfig.build_config("peer", listen=[sys.argv[1]], lowlatency=True))
key = "policylib/test/mesh/" + sys.argv[1].rsplit(":", 1)[1]
q = s.declare_queryable(key, lambda query: query.reply(key, b"pong"))
print("ready", flush=True)
time.sleep(3600)
"""

_CLIENT = """
import sys
from policylib.serve import zconfig
endpoints, rounds = sys.argv[1].split(","), int(sys.argv[2])
for _ in range(rounds):  # every session joins the peers anew: their link states are exchanged
    with zconfig.open_session(zconfig.build_config("peer", connect=endpoints, lowlatency=True)) as s:
        for ep in endpoints:
            key = "policylib/test/mesh/" + ep.rsplit(":", 1)[1]
            while not [r for r in s.get(key, timeout=1.0) if r.ok]:
                pass
print("done", rounds, flush=True)
"""


def test_many_lowlatency_peers_do_not_hang_a_session():
    """A low-latency session joined to five low-latency peers, 150 times over, on policylib's
    one-thread runtimes. With zenoh's gossip on, this hung within 150 rounds in each try (the
    receiving task blocked in a gossip send under the routing tables' lock); gossip is off in
    ``zconfig.LOWLATENCY``."""
    endpoints = [zconfig.tcp_endpoint(zconfig.free_port()) for _ in range(5)]
    env = subprocess_env(**{zconfig.RUNTIME_ENV: zconfig.ONE_THREAD_RUNTIME})
    peers = [
        subprocess.Popen([sys.executable, "-c", _PEER, ep], cwd=REPO, env=env, stdout=subprocess.PIPE, text=True)
        for ep in endpoints
    ]
    try:
        for peer in peers:
            assert peer.stdout.readline().strip() == "ready"
        client = [sys.executable, "-c", _CLIENT, ",".join(endpoints), "150"]
        try:
            proc = subprocess.run(client, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
        except subprocess.TimeoutExpired:
            pytest.fail("the low-latency session hung (150 rounds normally take a few seconds)")
        assert proc.returncode == 0 and proc.stdout.strip() == "done 150", proc.stderr[-2000:]
    finally:
        for peer in peers:
            peer.kill()
            peer.wait()
