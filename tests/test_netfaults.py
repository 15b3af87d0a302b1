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
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from conftest import REPO
from netlab import require_lab

from adapters_store import Store
from benchmarks.common import repo_env
from benchmarks.network import ROBOT, TASK, NetworkRig, conditions
from policylib.errors import ServiceTimeout
from policylib.exitcodes import EXIT_UNREACHABLE
from policylib.library import LIBRARY_DIR, read_listing
from policylib.library.seed import seed_store
from policylib.serve import zconfig
from policylib.serve.client import PolicyClient
from policylib.serve.server import PolicyServer
from policylib.spec import OBS_DIM

logger = logging.getLogger(__name__)
LISTING = read_listing()
OTHER = "hammer-v3"
#: a bound on waits for an outcome (never asserted as a time)
WAIT = 60.0
SHORT = {c.name: c for c in conditions(short=True)}


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    require_lab()
    with NetworkRig(tmp_path_factory.mktemp("netfaults")) as r:
        yield r


def _ops(rig, *args: str, module: str = "supervisor.cli", timeout: float = 120) -> subprocess.CompletedProcess:
    """A command on the operator's host, with the lab's zenoh config (no shared memory)."""
    argv = [sys.executable, "-m", module, *args, "--zenoh-config", str(rig.zenoh_config)]
    return rig.ops.run(argv, env=repo_env(), cwd=REPO, timeout=timeout)


def _status(rig) -> dict:
    p = _ops(rig, "status", "--robot", ROBOT, "--connect", rig.router_ep, "--mode", "client", "--json")
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def _eventually(check, what: str):
    end = time.monotonic() + WAIT
    while not (got := check()):
        assert time.monotonic() < end, f"{what} did not happen"
        time.sleep(0.1)
    return got


def _assert_by_construction(r: dict) -> None:
    a = r["audit"]
    assert r["acts"] > 0 and a["late_executed"] == 0 and a["nonfinite_executed"] == 0, r
    assert a["executed_matches_steps"] and a["one_policy_action_per_good_reply"], r


# --------------------------------------------------------------------------- the controller


@pytest.mark.parametrize("name", ["wifi", "partition", "router", "freeze"])
def test_the_controller_executes_nothing_late_and_recovers(rig, name):
    r = rig.run(SHORT[name])
    logger.warning("network %s: %s", name, json.dumps(r))  # the figures, for the log
    _assert_by_construction(r)
    if SHORT[name].event is not None:  # seconds without a reply: K misses in a row, by construction
        assert r["safe_stops"] >= 1 and r["to_resume_ms"] is not None, r  # ... and back without a restart


@pytest.mark.slow
@pytest.mark.parametrize("cond", conditions(short=False), ids=lambda c: c.name)
def test_the_long_matrix(rig, cond):
    r = rig.run(cond)
    logger.warning("network %s: %s", cond.name, json.dumps(r))
    _assert_by_construction(r)


# --------------------------------------------------------------------------- select, status


def test_a_select_during_a_partition_times_out_and_status_keeps_the_last_ack(rig):
    before = _status(rig)["active_task"]
    other = OTHER if before != OTHER else TASK
    with rig.lab.partitioned(rig.server):
        p = _ops(rig, "select", other, "--robot", ROBOT, "--connect", rig.router_ep, "--mode", "client",
                 "--timeout", "2", "--json")  # fmt: skip
        assert p.returncode == EXIT_UNREACHABLE and "timeout" in p.stderr and not p.stdout.strip(), p
    assert _eventually(lambda: _status_or_none(rig), "a status after the heal")["active_task"] == before
    p = _ops(rig, "select", other, "--robot", ROBOT, "--connect", rig.router_ep, "--mode", "client", "--json")
    assert p.returncode == 0 and json.loads(p.stdout)["task"] == other, p.stderr
    assert _status(rig)["active_task"] == other
    _ops(rig, "select", TASK, "--robot", ROBOT, "--connect", rig.router_ep, "--mode", "client")


def _status_or_none(rig) -> dict | None:
    p = _ops(rig, "status", "--robot", ROBOT, "--connect", rig.router_ep, "--mode", "client", "--json")
    return json.loads(p.stdout) if p.returncode == 0 else None


# --------------------------------------------------------------------------- push


def test_a_push_cut_mid_transfer_stores_nothing_and_a_retry_adds_one_history_line(rig, tmp_path):
    nl = rig.netlab
    adapter = tmp_path / "a.safetensors"
    src = Store(rig.store_dir)
    adapter.write_bytes(_rescaled(src, "window-open-v3"))
    task = "window-open-v3"
    before = len(src.history(task))
    proxy = nl.FaultProxy((rig.router.addr, 7447), ("127.0.0.1", 7449), listen_ns=rig.ops.ns, target_ns=rig.ops.ns,
                          faults=nl.LinkFaults(rate_bps=10_000, stall_rate_hz=2.0))  # fmt: skip
    push = ["push", str(adapter), "--task", task, "--robot", ROBOT, "--connect", "tcp/127.0.0.1:7449",
            "--mode", "client", "--timeout", "20", "--zenoh-config", str(rig.zenoh_config)]  # fmt: skip
    with proxy:
        proc = rig.ops.popen([sys.executable, "-m", "policylib", *push], env=repo_env(), cwd=REPO,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
        half = adapter.stat().st_size // 2
        _eventually(lambda: proxy.stats.bytes > half or proc.poll() is not None, "a transfer under way")
        proxy.cut()
        proxy.set(refuse=True)
        _, err = proc.communicate(timeout=WAIT)
        assert proc.returncode != 0, (err, proxy.stats, half)
        assert len(Store(rig.store_dir).history(task)) == before  # nothing partial, no line
        proxy.set(refuse=False, rate_bps=None)
        for _ in range(2):  # the retry, then a repeat of the acknowledged push
            p = rig.ops.run([sys.executable, "-m", "policylib", *push], env=repo_env(), cwd=REPO, timeout=120)
            assert p.returncode == 0, p.stderr
    hist = Store(rig.store_dir).history(task)
    assert len(hist) == before + 1 and hist[-1]["digest"].startswith("sha256:")
    assert not Store(rig.store_dir).verify()


def _rescaled(store: Store, task: str) -> bytes:
    from safetensors.numpy import load, save

    data = store.get(store.ref(task))
    tensors = load(data)
    meta = _safetensors_meta(data)
    return save({k: (v * 1.01).astype(v.dtype) if "lora_B" in k else v for k, v in tensors.items()}, metadata=meta)


def _safetensors_meta(data: bytes) -> dict:
    n = int.from_bytes(data[:8], "little")
    return json.loads(data[8 : 8 + n]).get("__metadata__", {})


# --------------------------------------------------------------------------- liveliness


def test_robots_drops_a_partitioned_robot_and_shows_it_after_the_heal(rig):
    def listed() -> list[str]:
        p = _ops(rig, "robots", "-e", rig.router_ep, "--mode", "client", "--json", module="policylib")
        return [r["robot"] for r in json.loads(p.stdout)] if p.returncode == 0 else []

    _eventually(lambda: ROBOT in listed(), "r0 listed")
    t0 = time.monotonic()
    with rig.lab.partitioned(rig.server):
        _eventually(lambda: ROBOT not in listed(), "r0 dropped")
        dropped = time.monotonic() - t0
    t1 = time.monotonic()
    _eventually(lambda: ROBOT in listed(), "r0 listed again")
    logger.warning("robots: dropped %.2f s after the partition, back %.2f s after the heal", dropped,
                   time.monotonic() - t1)  # fmt: skip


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
