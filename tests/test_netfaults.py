"""Real links, real faults: the controller and the operator's flows in the network lab.

Four namespaces on one bridge (``benchmarks.network.NetworkRig``): a zenoh router, the
policy server (a client of it), the robot's controller (a client reaching it through the
lab's fault proxy) and an operator's host. The controller runs at 50 Hz on a real Meta-World
environment. Assertions hold by construction: nothing executed late, stale or non-finite,
one policy action per good reply, SAFE_STOP entered when no reply can come for many periods,
and the flows recover without a restart. Times are reported as figures, never asserted.
Needs root and iproute2 (skipped with the reason otherwise).
"""

from __future__ import annotations

import json
import logging
import threading
import time

import numpy as np
import pytest
from netfault_helpers import (
    OTHER,
    assert_by_construction,
    push_cut_then_retried,
    robots_across_a_partition,
    select_during_a_partition,
)
from netlab import require_lab

from adapters_store import Store
from benchmarks.network import TASK, NetworkRig, conditions
from policylib.errors import ServiceTimeout
from policylib.library import LIBRARY_DIR, read_listing
from policylib.library.seed import seed_store
from policylib.serve import zconfig
from policylib.serve.client import PolicyClient
from policylib.serve.server import PolicyServer
from policylib.spec import OBS_DIM

logger = logging.getLogger(__name__)
LISTING = read_listing()
SHORT = {c.name: c for c in conditions(short=True)}


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    require_lab()
    with NetworkRig(tmp_path_factory.mktemp("netfaults")) as r:
        yield r


# --------------------------------------------------------------------------- the controller


@pytest.mark.parametrize("name", ["wifi", "partition", "router", "freeze"])
def test_the_controller_executes_nothing_late_and_recovers(rig, name):
    r = rig.run(SHORT[name])
    logger.warning("network %s: %s", name, json.dumps(r))  # the figures, for the log
    assert_by_construction(r)
    if SHORT[name].event is not None:  # seconds without a reply: K misses in a row, by construction
        assert r["safe_stops"] >= 1 and r["to_resume_ms"] is not None, r  # ... and back without a restart


@pytest.mark.slow
@pytest.mark.parametrize("cond", conditions(short=False), ids=lambda c: c.name)
def test_the_long_matrix(rig, cond):
    r = rig.run(cond)
    logger.warning("network %s: %s", cond.name, json.dumps(r))
    assert_by_construction(r)


# --------------------------------------------------------------------------- select, status


def test_a_select_during_a_partition_times_out_and_status_keeps_the_last_ack(rig):
    select_during_a_partition(rig)


# --------------------------------------------------------------------------- push


def test_a_push_cut_mid_transfer_stores_nothing_and_a_retry_adds_one_history_line(rig, tmp_path):
    push_cut_then_retried(rig, tmp_path)


# --------------------------------------------------------------------------- liveliness


def test_robots_drops_a_partitioned_robot_and_shows_it_after_the_heal(rig):
    robots_across_a_partition(rig)


# --------------------------------------------------------------------------- empty answers, idempotent adds


def test_a_request_retries_an_empty_answer_within_its_timeout(tmp_path):
    store = Store(tmp_path / "store")
    seed_store(store, LIBRARY_DIR)
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    peer = PolicyServer(store, robot="empty-ans", config=zconfig.server_config(listen=[endpoint]), task=TASK)
    late = PolicyServer(store, robot="late", config=zconfig.client_config([endpoint]), task=TASK)
    with peer, PolicyClient("late", zconfig.client_config([endpoint]), timeout=20) as c:
        with pytest.raises(ServiceTimeout, match=r"within 0\.5 s \(\d+ queries, each ended without a reply\)"):
            c.status(timeout=0.5)  # nobody serves "late": every query ends at once, empty
        threading.Timer(1.0, late.start).start()  # it starts serving while the next status waits
        try:
            st = c.status()
            assert st.active_task == TASK
            assert c.act(np.zeros(OBS_DIM, np.float32)).adapter == LISTING["tasks"][TASK]["adapter"]
        finally:
            late.stop()


def test_adding_the_adapter_a_task_already_names_appends_no_history_line(tmp_path):
    store = Store(tmp_path / "store")
    seed_store(store, LIBRARY_DIR)
    data = store.get(store.ref(TASK))
    n = len(store.history(OTHER))
    first = store.add_adapter(data, OTHER)
    again = store.add_adapter(data, OTHER)
    assert again.existed and str(again.previous) == str(first.digest) == str(store.ref(OTHER))
    assert len(store.history(OTHER)) == n + 1


# --------------------------------------------------------------------------- the supervisor's until: success


def test_an_until_success_step_counts_a_redelivered_report_once_and_ends_at_its_timeout(tmp_path):
    from policylib.serve import protocol
    from supervisor.api import Plan, PlanStep, Supervisor

    store = Store(tmp_path / "store")
    seed_store(store, LIBRARY_DIR)
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    server = PolicyServer(store, robot="plan0", config=zconfig.server_config(listen=[endpoint]), task=TASK)
    report = protocol.encode_event("episode", robot="plan0", task=OTHER, success=False, episode=1, run="c0ffee")
    with server, Supervisor("plan0", zconfig.client_config([endpoint])) as sup:
        pub = sup.client.session.declare_publisher(protocol.key("plan0", protocol.EVENTS))

        def publish_twice() -> None:
            time.sleep(0.5)
            pub.put(report)
            pub.put(report)  # the same report again, as after a reconnect

        threading.Thread(target=publish_twice, daemon=True).start()
        [res] = sup.run(Plan(steps=[PlanStep(task=OTHER, until="success", timeout=2.0)]))
    assert res.outcome == "timeout" and not res.ok
    assert res.episodes == 1 and res.successes == 0


# --------------------------------------------------------------------------- the link settings


def test_every_session_gets_the_lease_and_connect_retry_unless_its_file_sets_them(tmp_path):
    from policylib.serve.linkwatch import CONNECT_RETRY, KEEP_ALIVE, LEASE_MS

    conf = zconfig.build_config("client", connect=["tcp/127.0.0.1:7447"])
    assert json.loads(conf.get_json("transport/link/tx/lease")) == LEASE_MS
    assert json.loads(conf.get_json("transport/link/tx/keep_alive")) == KEEP_ALIVE
    assert json.loads(conf.get_json("connect/retry")) == {k: float(v) if k.endswith("factor") else v
                                                         for k, v in CONNECT_RETRY.items()}  # fmt: skip
    own = tmp_path / "own.json5"
    own.write_text("{transport: {link: {tx: {lease: 20000}}}, connect: {retry: {period_init_ms: 2000}}}")
    conf = zconfig.build_config("client", connect=["tcp/127.0.0.1:7447"], config_file=own)
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 20000  # the operator's file wins
    assert json.loads(conf.get_json("connect/retry"))["period_init_ms"] == 2000
