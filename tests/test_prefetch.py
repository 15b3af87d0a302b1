"""``prefetch``: a robot loads and verifies adapters into its cache, never changing its active task.

Real ``policylib serve`` processes over real zenoh sessions: one on a store of its own (no
registry), one ``serve --registry`` behind a router with a real ``policylib registry serve``,
and one behind a router whose only registry is this test's hostile one. Every check of the
active task goes through the robot itself: its ``status`` and the task its next act names.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from fleet_helpers import Fleet, HostileRegistry, robot_store, supervisor_run
from service_helpers import EXTRA_TASK, TASKS, _variant, build_library, client_for, start_server, stop_server

from adapters_store import Store
from adapters_store.names import digest_of
from policylib.serve import protocol, zconfig
from policylib.serve.client import PolicyClient
from supervisor.api import Plan, PlanStep, Supervisor

ROBOT = "pl1"
OBS = [0.1] * 39


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    return build_library(tmp_path_factory.mktemp("prefetch") / "lib")


@pytest.fixture(scope="module")
def served(lib, tmp_path_factory):
    """``policylib serve`` on a copy of the library's store, listening on loopback."""
    root = tmp_path_factory.mktemp("prefetch-local")
    store = robot_store(lib, root / "store")
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    proc = start_server(store, endpoint, ROBOT, "--task", TASKS[0], log=root / "serve.log")
    try:
        with client_for(endpoint, ROBOT) as c:
            c.wait_ready(timeout=60)
        yield {"endpoint": endpoint, "store": store}
    finally:
        stop_server(proc)


def fresh(lib, store: Path, task: str, scale: float) -> str:
    """A new adapter for ``task`` in ``store`` (never loaded by any robot yet); its digest."""
    return str(Store(store).add_adapter(_variant(lib.bundles[TASKS[0]], task, scale), task).digest)


def serves(client: PolicyClient, task: str, adapter: str) -> None:
    """The robot's status and its next act both name ``task`` and ``adapter``."""
    st = client.status()
    assert (st.active_task, st.adapter) == (task, adapter)
    reply = client.act(OBS)
    assert (reply.task, reply.adapter) == (task, adapter)


def sup(*args: str, endpoint: str) -> list[str]:
    return [*args, "--robot", ROBOT, "--connect", endpoint]


# --------------------------------------------------------------------------- from the local store


def test_prefetch_from_the_local_store_keeps_the_active_task_and_the_select_is_cached(lib, served):
    digest = fresh(lib, served["store"], "door-open-v3", 1.7)
    with client_for(served["endpoint"], ROBOT) as c:
        c.select(TASKS[0])
        reply = c.prefetch(["door-open-v3", TASKS[0]])
        first, active = reply.results
        assert (first.task, first.ok, first.adapter, first.source) == ("door-open-v3", True, digest, "loaded")
        assert (active.ok, active.source, active.adapter) == (True, "cached", lib.adapters[TASKS[0]])
        assert (reply.active_task, reply.adapter) == (TASKS[0], lib.adapters[TASKS[0]])
        serves(c, TASKS[0], lib.adapters[TASKS[0]])
        assert "door-open-v3" in c.status().cached_tasks
        assert c.prefetch(["door-open-v3"]).results[0].source == "cached"
        ack = c.select("door-open-v3")
        assert (ack.adapter, ack.cached) == (digest, True)
        serves(c, "door-open-v3", digest)


def test_prefetch_of_an_unknown_task_is_a_typed_error_and_keeps_the_active_task(lib, served):
    with client_for(served["endpoint"], ROBOT) as c:
        c.select(TASKS[1])
        bad, good = c.prefetch(["no-such-task-v3", TASKS[2]]).results
        assert (bad.task, bad.ok, bad.error, bad.adapter, bad.source) == (
            "no-such-task-v3",
            False,
            "unknown_task",
            None,
            None,
        )
        assert "no-such-task-v3" in bad.message
        assert (good.ok, good.adapter) == (True, lib.adapters[TASKS[2]])
        serves(c, TASKS[1], lib.adapters[TASKS[1]])


def test_prefetch_of_a_corrupt_stored_object_is_refused_and_keeps_the_active_task(lib, served):
    digest = fresh(lib, served["store"], "sweep-v3", 2.1)
    path = served["store"] / "objects" / "sha256" / digest[7:9] / digest[9:]
    data = bytearray(path.read_bytes())
    data[200] ^= 0x01
    path.chmod(0o644)
    path.write_bytes(bytes(data))
    with client_for(served["endpoint"], ROBOT) as c:
        c.select(TASKS[2])
        (r,) = c.prefetch(["sweep-v3"]).results
        assert (r.ok, r.error) == (False, "corrupt_adapter"), r
        serves(c, TASKS[2], lib.adapters[TASKS[2]])
        assert "sweep-v3" not in c.status().cached_tasks


def test_bad_prefetch_requests_are_refused(served):
    with client_for(served["endpoint"], ROBOT) as c:
        with pytest.raises(protocol.RemoteBadRequest, match="prefetch: tasks: List should have at least 1 item"):
            c.prefetch([])
        with pytest.raises(protocol.RemoteBadRequest, match="tasks: List should have at most 16 items"):
            c.prefetch([TASKS[0]] * 17)
        with pytest.raises(protocol.RemoteBadRequest, match=r"tasks\.0: String should have at least 1 character"):
            c.prefetch([""])
        with pytest.raises(protocol.RemoteBadRequest, match="prefetch needs a payload"):
            c.request(protocol.PREFETCH, None)
        with pytest.raises(protocol.RemoteBadRequest, match="tasks: Input should be a valid list"):
            c.request(protocol.PREFETCH, protocol.pack({"tasks": TASKS[0]}))


def test_the_supervisor_prefetch_command(lib, served):
    digest = fresh(lib, served["store"], "window-close-v3", 1.9)
    with client_for(served["endpoint"], ROBOT) as c:
        c.select(TASKS[0])
    ok = supervisor_run(*sup("prefetch", "window-close-v3", TASKS[1], "--json", endpoint=served["endpoint"]))
    assert ok.returncode == 0, ok.stderr
    answer = json.loads(ok.stdout)
    assert (answer["robot"], answer["ok"], answer["active_task"]) == (ROBOT, True, TASKS[0])
    assert [(r["task"], r["adapter"]) for r in answer["results"]] == [
        ("window-close-v3", digest), (TASKS[1], lib.adapters[TASKS[1]]),
    ]  # fmt: skip
    text = supervisor_run(*sup("prefetch", "window-close-v3", "no-such-task-v3", endpoint=served["endpoint"]))
    assert text.returncode == 1, text.stderr
    assert text.stdout.splitlines()[0].split() == [ROBOT, "window-close-v3", digest, "cached"]
    assert text.stdout.splitlines()[1].split()[:4] == [ROBOT, "no-such-task-v3", "error", "unknown_task:"]
    assert text.stderr.strip() == "error: the prefetch failed on 1 robot(s)"
    gone = supervisor_run("prefetch", TASKS[0], "--robot", "nobody", "--connect", served["endpoint"], "--timeout", "1")
    assert gone.returncode == 3 and gone.stderr.startswith("error: timeout: no reply on policylib/nobody/prefetch")
    both = supervisor_run(*sup("prefetch", TASKS[0], "--robots", ROBOT, "--all", endpoint=served["endpoint"]))
    assert both.returncode == 2 and "give --robots or --all, not both" in both.stderr
    with client_for(served["endpoint"], ROBOT) as c:
        serves(c, TASKS[0], lib.adapters[TASKS[0]])


def test_run_prefetches_the_next_step_so_every_switch_is_cached(lib, served, tmp_path):
    tasks = ("bin-picking-v3", "box-close-v3", "handle-press-v3")
    digests = [fresh(lib, served["store"], t, 1.1 + 0.1 * i) for i, t in enumerate(tasks)]
    plan = tmp_path / "plan.yaml"
    plan.write_text("steps:\n" + "".join(f"  - task: {t}\n    duration: 0.3\n" for t in tasks))
    proc = supervisor_run(*sup("run", str(plan), "--json", endpoint=served["endpoint"]))
    assert proc.returncode == 0, proc.stderr
    steps = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [(s["task"], s["adapter"]) for s in steps] == list(zip(tasks, digests, strict=True))
    assert [s["cached"] for s in steps] == [False, True, True]  # the first is cold; every switch after it cached
    assert [s["prefetch"] and (s["prefetch"]["task"], s["prefetch"]["source"]) for s in steps] == [
        (tasks[1], "loaded"), (tasks[2], "loaded"), None,
    ]  # fmt: skip
    assert all(s["round_trip_ms"] >= s["select_ms"] for s in steps)


def test_run_without_prefetch_selects_cold(lib, served, tmp_path):
    tasks = ("lever-pull-v3", "plate-slide-v3")
    for i, t in enumerate(tasks):
        fresh(lib, served["store"], t, 2.5 + 0.1 * i)
    plan = tmp_path / "plan.yaml"
    plan.write_text("steps:\n" + "".join(f"  - task: {t}\n    duration: 0.2\n" for t in tasks))
    proc = supervisor_run(*sup("run", str(plan), "--json", "--no-prefetch", endpoint=served["endpoint"]))
    assert proc.returncode == 0, proc.stderr
    steps = [json.loads(line) for line in proc.stdout.splitlines()]
    assert [(s["cached"], s["prefetch"]) for s in steps] == [(False, None), (False, None)]


# --------------------------------------------------------------------------- from a registry


@pytest.fixture(scope="module")
def fleet(lib, tmp_path_factory):
    f = Fleet(tmp_path_factory.mktemp("prefetch-fleet"), lib, ("pr1",))
    yield f
    f.close()


def fleet_client(fleet, robot: str = "pr1") -> PolicyClient:
    c = PolicyClient(robot, zconfig.client_config([fleet.endpoint], mode="client"), timeout=30.0)
    c.wait_ready(timeout=30)
    return c


def test_prefetch_from_the_registry_fetches_without_switching_then_the_select_is_cached(lib, fleet):
    digest = fresh(lib, fleet.registry_store, "shelf-place-v3", 3.3)
    with fleet_client(fleet) as c:
        c.select(TASKS[1])
        (r,) = c.prefetch(["shelf-place-v3"]).results
        assert (r.ok, r.adapter, r.source, r.registry) == (True, digest, "fetched", "fetched"), r
        serves(c, TASKS[1], lib.adapters[TASKS[1]])
        assert str(Store(fleet.root / "pr1-store").ref("shelf-place-v3")) == digest  # verified and stored whole
        ack = c.select("shelf-place-v3")
        assert (ack.adapter, ack.cached, ack.fetched, ack.registry) == (digest, True, False, "current")
        serves(c, "shelf-place-v3", digest)


def test_the_supervisor_prefetches_on_the_fleet_and_a_plan_switches_cached(lib, fleet):
    first = fresh(lib, fleet.registry_store, "soccer-v3", 3.7)
    second = fresh(lib, fleet.registry_store, "stick-push-v3", 3.9)
    args = ["--robots", "pr1", "--connect", fleet.endpoint, "--mode", "client", "--json"]
    proc = supervisor_run("prefetch", "soccer-v3", *args)
    assert proc.returncode == 0, proc.stderr
    answer = json.loads(proc.stdout)
    assert [(r["adapter"], r["source"]) for r in answer["results"]] == [(first, "fetched")]
    conf = zconfig.client_config([fleet.endpoint], mode="client")
    with Supervisor("pr1", conf, timeout=30) as s:
        steps = s.run(
            Plan(steps=[PlanStep(task="soccer-v3", duration=0.3), PlanStep(task="stick-push-v3", duration=0.3)])
        )
    assert [(r.task, r.adapter, r.cached) for r in steps] == [
        ("soccer-v3", first, True),
        ("stick-push-v3", second, True),
    ]
    assert (steps[0].prefetch["source"], steps[0].prefetch["registry"]) == ("fetched", "fetched")


@pytest.fixture(scope="module")
def bare(lib, tmp_path_factory):
    """A ``serve --registry`` robot whose only registry is the test's own."""
    f = Fleet(tmp_path_factory.mktemp("prefetch-bare"), lib, ("ph1",), registry=False)
    yield f
    f.close()


@pytest.mark.parametrize(("mode", "match"), [("corrupt", "hash to sha256:"), ("truncate", "asked for .* at offset 0")])
def test_prefetch_of_a_corrupt_registry_object_is_refused_and_keeps_the_active_task(lib, bare, mode, match):
    bundle = lib.extra_bundle
    hostile = HostileRegistry(bare.endpoint, bundle, mode)
    try:
        with fleet_client(bare, "ph1") as c:
            c.select(TASKS[2])
            (r,) = c.prefetch([EXTRA_TASK]).results
            assert (r.ok, r.error, r.adapter) == (False, "corrupt_adapter", None), r
            assert r.message and re.search(match, r.message), r.message
            serves(c, TASKS[2], lib.adapters[TASKS[2]])
            assert EXTRA_TASK not in c.status().cached_tasks
    finally:
        hostile.close()
    store = Store(bare.root / "ph1-store")
    assert store.ref(EXTRA_TASK) is None and not store.has(digest_of(bundle))


def test_a_plan_whose_next_task_cannot_be_prefetched_says_so_and_its_select_fails(lib, served, tmp_path):
    plan = tmp_path / "plan.yaml"
    plan.write_text(f"steps:\n  - task: {TASKS[1]}\n    duration: 0.2\n  - task: no-such-task-v3\n    duration: 0.2\n")
    proc = supervisor_run(*sup("run", str(plan), "--json", endpoint=served["endpoint"]))
    assert proc.returncode == 2, proc.stdout + proc.stderr  # the failed select: an unknown task, bad input
    (step,) = [json.loads(line) for line in proc.stdout.splitlines()]
    assert (step["task"], step["ok"]) == (TASKS[1], True)
    assert {k: step["prefetch"][k] for k in ("task", "ok", "error")} == {
        "task": "no-such-task-v3", "ok": False, "error": "unknown_task",
    }  # fmt: skip
    warning, error = proc.stderr.strip().splitlines()
    assert "WARNING supervisor.api: could not prefetch no-such-task-v3 on robot pl1: unknown_task" in warning
    assert error.startswith("error: unknown_task: unknown task 'no-such-task-v3'"), proc.stderr
    with client_for(served["endpoint"], ROBOT) as c:
        serves(c, TASKS[1], lib.adapters[TASKS[1]])
