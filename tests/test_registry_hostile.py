"""A registry that lies, stalls or vanishes mid-fetch, against a real ``policylib serve --registry``.

The hostile registry is this test's own zenoh session (a client of the same router as the robot)
that answers the registry keys of :mod:`policylib.serve.protocol.registry` about a real adapter,
then corrupts, truncates, oversizes, over-lengthens or stalls its transfer, or closes its session
after the first chunk. Each select is refused with a typed error, nothing of the adapter is
stored, and the previous task keeps serving.
"""

from __future__ import annotations

import pytest
from fleet_helpers import Fleet, HostileRegistry
from service_helpers import EXTRA_TASK, TASKS, _variant, build_library

from adapters_store import Store
from adapters_store.names import digest_of
from policylib.errors import RemoteCorruptAdapter, RemoteRegistryUnreachable
from policylib.serve import zconfig
from policylib.serve.client import PolicyClient

ROBOT = "rh"
OBS = [0.1] * 39


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("hostile")
    lib = build_library(root / "lib")
    fleet = Fleet(root, lib, (ROBOT,), registry=False)
    yield fleet
    fleet.close()


def _client(fleet) -> PolicyClient:
    c = PolicyClient(ROBOT, zconfig.client_config([fleet.endpoint], mode="client"), timeout=30.0)
    c.wait_ready(timeout=30)
    return c


CASES = {
    "corrupt": (RemoteCorruptAdapter, "hash to sha256:"),
    "truncate": (RemoteCorruptAdapter, "asked for .* at offset 0"),
    "oversize": (RemoteCorruptAdapter, "a robot fetches 1..16777216"),
    "long": (RemoteCorruptAdapter, "malformed registry object reply|sent .* bytes"),
    "short": (RemoteCorruptAdapter, "sent 0 bytes"),
    "stall": (RemoteRegistryUnreachable, "after 0 of .* bytes"),
    "vanish": (RemoteRegistryUnreachable, "after 16384 of .* bytes"),
}


@pytest.mark.parametrize("mode", sorted(CASES))
def test_a_hostile_registry_is_refused_and_the_previous_task_serves(world, mode):
    error, match = CASES[mode]
    bundle = world.lib.extra_bundle
    hostile = HostileRegistry(world.endpoint, bundle, mode)
    try:
        with _client(world) as c:
            c.select(TASKS[1])
            with pytest.raises(error, match=match):
                c.select(EXTRA_TASK)
            reply = c.act(OBS, task=TASKS[1])
            assert (reply.task, reply.adapter) == (TASKS[1], world.lib.adapters[TASKS[1]])
            assert c.status().active_task == TASKS[1]
    finally:
        hostile.close()
    store = Store(world.root / f"{ROBOT}-store")
    assert store.ref(EXTRA_TASK) is None and not store.has(digest_of(bundle))


def test_a_chunk_query_that_ends_empty_after_a_while_is_asked_again(world):
    bundle = _variant(world.lib.extra_bundle, EXTRA_TASK, 4.0)
    registry = HostileRegistry(world.endpoint, bundle, "slow-empty")
    try:
        with _client(world) as c:
            ack = c.select(EXTRA_TASK)
            assert (ack.adapter, ack.fetched) == (digest_of(bundle), True)
            assert registry.object_queries == -(-len(bundle) // registry.chunk) + 1  # the empty one asked again
            c.select(TASKS[0])
    finally:
        registry.close()
    Store(world.root / f"{ROBOT}-store").remove_ref(EXTRA_TASK)


def test_the_same_robot_fetches_from_an_honest_registry_afterwards(world):
    bundle = _variant(world.lib.extra_bundle, EXTRA_TASK, 5.0)  # not the hostile tests' adapter
    honest = HostileRegistry(world.endpoint, bundle, "honest")
    try:
        with _client(world) as c:
            ack = c.select(EXTRA_TASK)
            assert (ack.adapter, ack.fetched) == (digest_of(bundle), True)
            assert honest.object_queries == -(-len(bundle) // honest.chunk)  # chunk by chunk
            c.select(TASKS[0])
    finally:
        honest.close()
    store = Store(world.root / f"{ROBOT}-store")
    store.remove_ref(EXTRA_TASK)  # the module's other tests start from a robot without it
