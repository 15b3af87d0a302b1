"""The network as an operator sees it, over real Zenoh sessions on 127.0.0.1 (free ports,
multicast off): liveliness tokens and ``policylib robots``, ``policylib events``,
``policylib-supervisor status --watch``, the status reply's counters, a select by digest,
a client-mode server that loses and regains its router, and the one-line errors of a
malformed endpoint, a busy port, a missing router and a timeout.

The server runs in this process on a store seeded from the shipped library (no torch).
"""

from __future__ import annotations

import json
import logging
import re
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh
from conftest import REPO, run_cli

from adapters_store import Store
from policylib.errors import AddressInUse, BadEndpoint, NotReachable, ServiceTimeout
from policylib.exitcodes import EXIT_UNREACHABLE, EXIT_USAGE
from policylib.library import LIBRARY_DIR, read_listing
from policylib.library.seed import seed_store
from policylib.serve import protocol, zconfig
from policylib.serve.client import PolicyClient, serving_robots
from policylib.serve.server import PolicyServer
from policylib.spec import OBS_DIM

ROBOT = "net0"
TASK = "drawer-open-v3"
LISTING = read_listing()
HAMMER = LISTING["tasks"]["hammer-v3"]["adapter"]


def _endpoint() -> str:
    return zconfig.tcp_endpoint(zconfig.free_port())


def _supervisor(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "supervisor.cli", *args], capture_output=True, text=True, timeout=120, cwd=REPO
    )


def _one_error_line(p: subprocess.CompletedProcess, code: int, message: str) -> None:
    lines = p.stderr.strip().splitlines()
    assert p.returncode == code, p.stderr
    assert len(lines) == 1 and lines[0] == f"error: {message}", p.stderr


def _eventually(check, what: str, deadline_s: float = 30.0):
    """Poll ``check()`` until it returns a true value (bounded: a missing outcome fails, slowness does not)."""
    end = time.monotonic() + deadline_s
    while True:
        got = check()
        if got:
            return got
        assert time.monotonic() < end, f"{what} did not happen"
        time.sleep(0.05)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    st = Store(tmp_path_factory.mktemp("network") / "store")
    seed_store(st, LIBRARY_DIR)
    return st


@pytest.fixture(scope="module")
def server(store):
    endpoint = _endpoint()
    srv = PolicyServer(store, robot=ROBOT, config=zconfig.server_config(listen=[endpoint]), task=TASK)
    with srv:
        yield {"endpoint": endpoint, "server": srv}


@pytest.fixture()
def client(server):
    with PolicyClient(ROBOT, zconfig.client_config([server["endpoint"]]), timeout=10) as c:
        c.wait_ready(timeout=30)
        yield c


# --------------------------------------------------------------------------- liveliness, robots


def test_a_serving_robot_holds_its_liveliness_token(store):
    endpoint = _endpoint()
    srv = PolicyServer(store, robot="net-live", config=zconfig.server_config(listen=[endpoint]))
    try:
        srv.start()
        with zconfig.open_session(zconfig.client_config([endpoint])) as probe:
            _eventually(lambda: serving_robots(probe) == ["net-live"], "the token of net-live")
            srv.stop()
            _eventually(lambda: serving_robots(probe) == [], "the removal of the token")
    finally:
        srv.stop()


def test_robots_lists_the_serving_robots(server, client):
    st = client.status()  # other tests of this module select other tasks on the same server
    p = run_cli("robots", "-e", server["endpoint"], "--json")
    rows = json.loads(p.stdout)
    assert [r["robot"] for r in rows] == [ROBOT]
    assert rows[0]["active_task"] == st.active_task and rows[0]["adapter"] == st.adapter
    assert st.adapter == LISTING["tasks"][st.active_task]["adapter"]
    assert rows[0]["listeners"] == [server["endpoint"]]
    text = run_cli("robots", "-e", server["endpoint"]).stdout.splitlines()
    assert text[0].split()[:3] == ["ROBOT", "ACTIVE", "TASK"]
    assert text[1].split()[:3] == [ROBOT, st.active_task, st.adapter[:19]]


def test_robots_with_nothing_reachable_exits_3():
    endpoint = _endpoint()
    p = run_cli("robots", "-e", endpoint, check=False)
    _one_error_line(
        p,
        EXIT_UNREACHABLE,
        f"nothing reachable (peer, connecting to {endpoint}): is a robot or a router running there?",
    )


# --------------------------------------------------------------------------- events


def test_events_prints_one_line_per_event(server, client):
    cmd = [sys.executable, "-m", "policylib", "events", "-e", server["endpoint"], "--robot", ROBOT]
    proc = subprocess.Popen(
        [*cmd, "--count", "2", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO
    )
    try:
        assert proc.stderr.readline().startswith(f"following policylib/{ROBOT}/events/** (peer, connecting to ")
        tasks = ["hammer-v3", TASK]

        def switched() -> bool:  # the subscription reaches the server a moment after it is declared
            client.select(tasks[0])
            tasks.reverse()
            return proc.poll() is not None

        _eventually(switched, "two events")
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0
    events = [json.loads(line) for line in out.splitlines()]
    # a select publishes task_selected and, for one release, task_switched (its older name), with the same fields
    assert len(events) == 2 and {e["event"] for e in events} <= set(protocol.SELECTED_EVENTS)
    assert all(e["robot"] == ROBOT and e["adapter"].startswith("sha256:") for e in events)
    assert all(e["select_ms"] == e["swap_ms"] > 0 for e in events)


def test_an_event_as_a_line():
    from policylib.cli.network import format_event

    ev = protocol.decode_event(protocol.encode_event("task_selected", robot="r", task="reach-v3", adapter=HAMMER))
    line = format_event(ev)
    assert line.endswith(f" r task_selected task=reach-v3 adapter={HAMMER[:19]}")


def test_events_refuses_an_invalid_robot():
    p = run_cli("events", "--robot", "a/b", "-e", _endpoint(), check=False)
    assert p.returncode == EXIT_USAGE and "invalid robot id 'a/b'" in p.stderr


# --------------------------------------------------------------------------- status, select by digest


def test_status_counts_acts_and_errors_by_code_and_lists_the_refs(store, server, client):
    before = client.status()
    client.act(np.zeros(OBS_DIM, np.float32))
    with pytest.raises(protocol.RemoteBadObs):
        client.act(np.zeros(3, np.float32))
    st = client.status()
    assert st.acts == before.acts + 1
    assert st.errors_by_code.get("bad_obs", 0) == before.errors_by_code.get("bad_obs", 0) + 1
    assert st.adapters == {t: str(d) for t, d in store.refs().items()}
    assert st.listeners == [server["endpoint"]] and st.peers >= 1 and st.routers == 0


def test_a_select_by_digest_makes_its_task_active(server, client):
    ack = client.select(HAMMER)
    assert (ack.task, ack.adapter) == ("hammer-v3", HAMMER)
    st = client.status()
    assert (st.active_task, st.adapter) == ("hammer-v3", HAMMER)
    assert client.act(np.zeros(OBS_DIM, np.float32), task="hammer-v3").adapter == HAMMER
    p = _supervisor("select", HAMMER[7:15], "--robot", ROBOT, "--connect", server["endpoint"], "--json")
    assert p.returncode == 0, p.stderr  # a prefix, resolved against the status's adapters
    assert json.loads(p.stdout)["task"] == "hammer-v3"
    client.select(TASK)


# --------------------------------------------------------------------------- status --watch


def test_status_watch_follows_every_robot(server, client):
    client.act(np.zeros(OBS_DIM, np.float32))
    args = ["status", "--watch", "--robot", "*", "--connect", server["endpoint"], "--interval", "0.2", "--count", "2"]
    p = _supervisor(*args, "--json")
    assert p.returncode == 0, p.stderr
    rows = [json.loads(line) for line in p.stdout.splitlines()]
    assert [r["robot"] for r in rows] == [ROBOT, ROBOT]
    assert rows[0]["act_rate"] is None and rows[1]["act_rate"] is not None  # a rate needs two replies
    assert rows[1]["active_task"] == TASK and rows[1]["acts"] >= 1 and rows[1]["act_p50_us"] > 0
    text = _supervisor(*args)
    assert text.returncode == 0, text.stderr
    header = text.stdout.splitlines()[0].split()
    assert header[:4] == ["ROBOT", "TASK", "ADAPTER", "ACT/S"] and "ERRORS" in header
    assert any(line.split()[:2] == [ROBOT, TASK] for line in text.stdout.splitlines())


def test_status_of_every_robot_needs_watch(server):
    p = _supervisor("status", "--robot", "*", "--connect", server["endpoint"])
    _one_error_line(p, EXIT_USAGE, "--robot * (every robot) needs --watch; `policylib robots` lists the serving robots")


# --------------------------------------------------------------------------- a client-mode server and its router


def test_a_client_mode_server_logs_the_loss_and_return_of_its_router(store, caplog):
    router_ep = _endpoint()
    router = zenoh.open(zconfig.build_config("router", listen=[router_ep]))
    conf = zconfig.server_config(mode="client", connect=[router_ep])
    srv = PolicyServer(store, robot="net-client", config=conf, task=TASK)
    caplog.set_level(logging.INFO, logger="policylib.serve.presence")
    try:
        srv.start()
        assert srv.locators() == []
        with PolicyClient("net-client", zconfig.client_config([router_ep])) as c:
            st = c.wait_ready(timeout=30)
            assert st.listeners == [] and st.routers == 1
            assert serving_robots(c.session) == ["net-client"]
        router.close()
        _eventually(lambda: "robot net-client: lost zenoh router" in caplog.text, "the loss of the router")
        assert "nothing reaches the robot until a router returns" in caplog.text
        router = zenoh.open(zconfig.build_config("router", listen=[router_ep]))
        _eventually(lambda: "the robot is reachable again" in caplog.text, "the return of a router", 60.0)
        with PolicyClient("net-client", zconfig.client_config([router_ep])) as c:
            assert c.wait_ready(timeout=30).active_task == TASK
    finally:
        srv.stop()
        router.close()
    lost = [r for r in caplog.records if "lost zenoh router" in r.getMessage()]
    assert lost and lost[0].levelno == logging.WARNING


# --------------------------------------------------------------------------- errors a user can act on


def test_a_malformed_endpoint_names_the_expected_form():
    form = "expected tcp/HOST:PORT or tls/HOST:PORT (e.g. tcp/127.0.0.1:7447)"
    cases = {
        "127.0.0.1:7447": "no protocol",
        "tcp/127.0.0.1": "no port",
        "tcp/127.0.0.1:99999": "port 99999 is out of range (0-65535)",
        "tpc/127.0.0.1:7447": "unknown protocol 'tpc'",
    }
    for endpoint, why in cases.items():
        with pytest.raises(BadEndpoint, match=re.escape(f"malformed listen endpoint {endpoint!r}: {why}; {form}")):
            zconfig.server_config(listen=[endpoint])
    with pytest.raises(BadEndpoint, match=re.escape("malformed connect endpoint 'tcp/h:0': port 0 is out of range")):
        zconfig.client_config(["tcp/h:0"])


def test_serve_on_a_malformed_endpoint_exits_2(store):
    p = run_cli("serve", "--store", str(store.root), "--listen", "127.0.0.1:7447", check=False)
    form = "expected tcp/HOST:PORT or tls/HOST:PORT (e.g. tcp/127.0.0.1:7447)"
    assert p.returncode == EXIT_USAGE, p.stderr
    assert (
        p.stderr.strip().splitlines()[-1] == f"error: malformed listen endpoint '127.0.0.1:7447': no protocol; {form}"
    )


def test_a_busy_port_names_the_port(store):
    endpoint = _endpoint()
    port = endpoint.rsplit(":", 1)[1]
    with zconfig.open_session(zconfig.build_config("peer", listen=[endpoint])):
        srv = PolicyServer(store, robot="net-busy", config=zconfig.server_config(listen=[endpoint]))
        try:
            with pytest.raises(
                AddressInUse, match=re.escape(f"cannot listen on {endpoint}: port {port} is already in")
            ):
                srv.start()
        finally:
            srv.stop()
        p = run_cli("serve", "--store", str(store.root), "--robot", "net-busy", "--listen", endpoint, check=False)
    assert p.returncode == EXIT_USAGE, p.stderr
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: cannot listen on {endpoint}: port {port} is already in use (another")
    assert ".rs:" not in p.stderr and "Traceback" not in p.stderr


def test_no_router_names_the_endpoint_tried():
    endpoint = _endpoint()
    why = f"no zenoh router reachable at {endpoint}: nothing answers there; a client-mode session needs a zenoh router"
    with pytest.raises(NotReachable, match=re.escape(why)):
        zconfig.open_session(zconfig.build_config("client", connect=[endpoint]))
    p = _supervisor("status", "--mode", "client", "--connect", endpoint)
    assert p.returncode == EXIT_UNREACHABLE and p.stderr.startswith(f"error: {why}"), p.stderr
    assert p.stderr.count("\n") == 1 and ".rs:" not in p.stderr


def test_a_timeout_says_how_long_it_waited(server):
    with PolicyClient("net-nobody", zconfig.client_config([server["endpoint"]]), timeout=3) as c:
        ended_early = r"no reply on policylib/net-nobody/status within 3 s \(\d+ queries, each ended without a reply\)"
        with pytest.raises(ServiceTimeout, match=ended_early):
            c.status()
        with pytest.raises(ServiceTimeout, match=r"the server for robot 'net-nobody' did not answer within 0\.3 s$"):
            c.wait_ready(timeout=0.3)
