"""The registry and ``serve --registry``: real processes, real zenoh sessions through a real router.

A publish reaches robots that never had the adapter at their next select (``fetched``, then
``cached``); a robot that cannot reach a registry serves what it holds and says so; a registry
that disappears mid-fetch leaves the previous task serving and the next select works once a
replica answers. The hostile registries are in ``test_registry_hostile.py``.
"""

from __future__ import annotations

import pytest
from fleet_helpers import Fleet, policylib_run
from service_helpers import EXTRA_TASK, TASKS, _variant, build_library

from adapters_store import Store
from adapters_store.names import digest_of
from policylib.errors import RemoteRegistryUnreachable, RemoteUnknownTask
from policylib.serve import protocol, zconfig
from policylib.serve.client import PolicyClient
from policylib.serve.fetch import RegistryClient
from policylib.serve.protocol import registry as rp

ROBOTS = ("r1", "r2", "r3")
OBS = [0.1] * 39


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    return build_library(tmp_path_factory.mktemp("reglib") / "lib")


@pytest.fixture(scope="module")
def fleet(lib, tmp_path_factory):
    f = Fleet(tmp_path_factory.mktemp("fleet"), lib, ROBOTS)
    yield f
    f.close()


def client(fleet, robot: str) -> PolicyClient:
    c = PolicyClient(robot, zconfig.client_config([fleet.endpoint], mode="client"), timeout=15.0)
    c.wait_ready(timeout=30)
    return c


def publish(fleet, bundle: bytes, task: str) -> str:
    f = fleet.root / f"{task}-{digest_of(bundle)[7:15]}.safetensors"
    f.write_bytes(bundle)
    proc = policylib_run("publish", str(f), "--task", task, "--connect", fleet.endpoint, "--mode", "client")
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.strip()


def test_publish_once_then_three_robots_fetch_the_same_digest(fleet, lib):
    digest = publish(fleet, lib.extra_bundle, EXTRA_TASK)
    assert digest == digest_of(lib.extra_bundle)
    acks = {}
    for r in ROBOTS:
        with client(fleet, r) as c:
            assert EXTRA_TASK not in c.status().tasks  # never had it
            acks[r] = c.select(EXTRA_TASK)
            assert c.act(OBS, task=EXTRA_TASK).adapter == digest
    assert {a.adapter for a in acks.values()} == {digest}
    assert all(a.fetched and a.registry == "fetched" for a in acks.values()), acks
    with client(fleet, "r1") as c:
        c.select(TASKS[0])
        again = c.select(EXTRA_TASK)
    assert (again.fetched, again.registry, again.cached, again.adapter) == (False, "current", True, digest)
    assert Store(fleet.root / "r1-store").ref(EXTRA_TASK) == digest


def test_a_newer_publish_is_fetched_at_the_next_select_only(fleet, lib):
    with client(fleet, "r2") as c:
        c.select(TASKS[1])
        old = c.select(TASKS[1]).adapter
        newer = _variant(lib.bundles[TASKS[1]], TASKS[1], 1.7)
        digest = publish(fleet, newer, TASKS[1])
        assert c.act(OBS, task=TASKS[1]).adapter == old  # never changes its active adapter on its own
        ack = c.select(TASKS[1])
    assert (ack.adapter, ack.fetched, ack.registry) == (digest, True, "fetched")
    assert old != digest


def test_registry_reads_and_unknown_task(fleet, lib):
    with RegistryClient(zconfig.client_config([fleet.endpoint], mode="client")) as reg:
        ref = reg.ref(TASKS[0])
        assert ref.digest == lib.adapters[TASKS[0]] and ref.size == len(lib.bundles[TASKS[0]])
        assert ref.history and ref.history[-1].digest == ref.digest
        assert reg.fetch(ref.digest, ref.size) == lib.bundles[TASKS[0]]
        assert isinstance(reg.signatures(ref.digest), list)
        with pytest.raises(RemoteUnknownTask, match="unknown task 'no-such-task-v3'"):
            reg.ref("no-such-task-v3")
        with pytest.raises(protocol.RemoteBadRequest, match="length"):
            reg.request(rp.OBJECT, protocol.pack({"digest": ref.digest, "offset": 0, "length": rp.MAX_CHUNK + 1}), 5)
    with client(fleet, "r3") as c, pytest.raises(RemoteUnknownTask, match="nor the registry"):
        c.select("no-such-task-v3")


def test_publish_refuses_an_adapter_of_another_base(fleet, lib, tmp_path):
    f = tmp_path / "foreign.safetensors"
    f.write_bytes(lib.foreign_bundle)
    args = ["--task", "window-open-v3", "--force", "--connect", fleet.endpoint, "--mode", "client"]
    proc = policylib_run("publish", str(f), *args)
    assert proc.returncode == 1 and "incompatible_adapter" in proc.stderr, proc.stderr
    assert Store(fleet.registry_store).ref("window-open-v3") is None


def test_registry_gone_serves_local_then_replica_answers(fleet, lib):
    bundle = _variant(lib.bundles[TASKS[2]], "door-open-v3", 2.1)
    digest = publish(fleet, bundle, "door-open-v3")
    fleet.stop("registry")
    try:
        with client(fleet, "r3") as c:
            c.select(TASKS[0])
            local = c.select(TASKS[2])
            assert (local.registry, local.fetched) == ("unreachable", False)
            with pytest.raises(RemoteRegistryUnreachable, match="does not hold 'door-open-v3'"):
                c.select("door-open-v3")
            assert c.act(OBS, task=TASKS[2]).task == TASKS[2]  # the previous task keeps serving
            fleet.start_registry("replica", "--read-only")  # another registry on the same store
            ack = c.select("door-open-v3")
            assert (ack.adapter, ack.fetched) == (digest, True)
    finally:
        fleet.stop("replica")
        fleet.start_registry()


def test_a_trusting_robot_fetches_only_what_a_trusted_key_signed(fleet, lib, tmp_path):
    keys = tmp_path / "keys"
    for name in ("alice", "mallory"):
        assert policylib_run("keys", "generate", name, "--out", str(keys)).returncode == 0
    fleet.start_robot("rt", "--trust", str(keys / "alice.pub"), task=None)
    try:
        signed = tmp_path / "signed.safetensors"
        signed.write_bytes(_variant(lib.bundles[TASKS[0]], "bin-picking-v3", 1.4))
        args = ["--connect", fleet.endpoint, "--mode", "client", "--force"]
        proc = policylib_run(
            "publish", str(signed), "--task", "bin-picking-v3", "--sign-key", str(keys / "alice.key"), *args
        )
        assert proc.returncode == 0, proc.stderr
        other = tmp_path / "other.safetensors"
        other.write_bytes(_variant(lib.bundles[TASKS[0]], "box-close-v3", 1.5))
        proc = policylib_run(
            "publish", str(other), "--task", "box-close-v3", "--sign-key", str(keys / "mallory.key"), *args
        )
        assert proc.returncode == 0, proc.stderr
        both = policylib_run("publish", str(other), "--task", "box-close-v3", "--signature", "x", "--sign-key", "y")
        assert both.returncode == 2 and "not both" in both.stderr
        with client(fleet, "rt") as c:
            ack = c.select("bin-picking-v3")
            assert ack.fetched and c.status().signer == "alice"
            with pytest.raises(protocol.RemoteUntrustedAdapter, match="mallory"):
                c.select("box-close-v3")
            assert c.act(OBS, task="bin-picking-v3").adapter == ack.adapter  # the previous task serves
        store = Store(fleet.root / "rt-store")
        assert store.ref("box-close-v3") is None and len(store.signatures(ack.adapter)) == 1
    finally:
        fleet.stop("rt")
