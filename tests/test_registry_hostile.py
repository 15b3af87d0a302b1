"""A registry that lies, stalls or vanishes mid-fetch, against a real ``policylib serve --registry``.

The hostile registry is this test's own zenoh session (a client of the same router as the robot)
that answers the registry keys of :mod:`policylib.serve.protocol.registry` about a real adapter,
then corrupts, truncates, oversizes, over-lengthens or stalls its transfer, or closes its session
after the first chunk. Each select is refused with a typed error, nothing of the adapter is
stored, and the previous task keeps serving.
"""

from __future__ import annotations

import threading

import pytest
import zenoh
from fleet_helpers import Fleet
from service_helpers import EXTRA_TASK, TASKS, _variant, build_library

from adapters_store import Store
from policylib.errors import RemoteCorruptAdapter, RemoteRegistryUnreachable
from policylib.serve import protocol, zconfig
from policylib.serve.client import PolicyClient
from policylib.serve.protocol import registry as rp

ROBOT = "rh"
OBS = [0.1] * 39


class HostileRegistry:
    """Answers ``ref``/``object``/``signatures`` about ``bundle`` the way ``mode`` says.

    :param endpoint: the router to connect to (a plain client), or ``None`` with ``config``.
    :param mode: ``corrupt`` (one byte flipped), ``truncate`` (chunks announce a shorter object),
        ``oversize`` (a ref above the bound), ``long`` (more bytes than asked), ``short`` (an
        empty chunk), ``stall`` (object queries never answered), ``vanish`` (the session closes
        at the second chunk), ``honest``.
    """

    def __init__(
        self, endpoint: str | None, bundle: bytes, mode: str, chunk: int = 16 * 1024, config: zenoh.Config | None = None
    ) -> None:
        self.bundle, self.mode, self.chunk = bundle, mode, chunk
        self.digest = protocol.bundle_digest(bundle)
        self.held: list[zenoh.Query] = []  # stalled queries, kept so zenoh does not finish them
        self.object_queries = 0
        self.session = zenoh.open(config or zconfig.client_config([endpoint], mode="client"))
        self.queryables = [
            self.session.declare_queryable(rp.registry_key(rp.REF), self._ref),
            self.session.declare_queryable(rp.registry_key(rp.OBJECT), self._object),
            self.session.declare_queryable(rp.registry_key(rp.SIGNATURES), self._signatures),
        ]

    def _reply(self, query: zenoh.Query, endpoint: str, message) -> None:
        query.reply(rp.registry_key(endpoint), rp.encode_message(message))

    def _ref(self, query: zenoh.Query) -> None:
        size = rp.MAX_OBJECT + 1 if self.mode == "oversize" else len(self.bundle)
        task = rp.decode_registry_request(rp.REF, query.payload.to_bytes()).task
        self._reply(query, rp.REF, rp.RefReply(task=task, digest=self.digest, size=size))

    def _signatures(self, query: zenoh.Query) -> None:
        self._reply(query, rp.SIGNATURES, rp.SignaturesReply(digest=self.digest))

    def _object(self, query: zenoh.Query) -> None:
        req = rp.decode_registry_request(rp.OBJECT, query.payload.to_bytes())
        self.object_queries += 1
        if self.mode == "stall":
            self.held.append(query)
            return
        if self.mode == "vanish" and self.object_queries > 1:
            threading.Thread(target=self.session.close, daemon=True).start()
            self.held.append(query)
            return
        n = min(req.length, self.chunk)
        data = bytearray(self.bundle[req.offset : req.offset + n])
        size = len(self.bundle)
        if self.mode == "corrupt" and req.offset == 0:
            data[100] ^= 0x01
        elif self.mode == "truncate":
            size = len(self.bundle) - 1000
        elif self.mode == "long":
            data += b"\0" * (req.length - n + 1)
        elif self.mode == "short":
            data = bytearray()
        reply = rp.ChunkReply(digest=self.digest, size=size, offset=req.offset, data=bytes(data))
        self._reply(query, rp.OBJECT, reply)

    def close(self) -> None:
        self.held.clear()
        if not self.session.is_closed():
            self.session.close()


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
    assert store.ref(EXTRA_TASK) is None and not store.has(protocol.bundle_digest(bundle))


def test_the_same_robot_fetches_from_an_honest_registry_afterwards(world):
    bundle = _variant(world.lib.extra_bundle, EXTRA_TASK, 5.0)  # not the hostile tests' adapter
    honest = HostileRegistry(world.endpoint, bundle, "honest")
    try:
        with _client(world) as c:
            ack = c.select(EXTRA_TASK)
            assert (ack.adapter, ack.fetched) == (protocol.bundle_digest(bundle), True)
            assert honest.object_queries == -(-len(bundle) // honest.chunk)  # chunk by chunk
            c.select(TASKS[0])
    finally:
        honest.close()
    store = Store(world.root / f"{ROBOT}-store")
    store.remove_ref(EXTRA_TASK)  # the module's other tests start from a robot without it
