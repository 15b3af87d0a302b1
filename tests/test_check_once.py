"""An adapter is read, hashed, parsed and value-checked once per process boundary.

``hashlib.sha256`` (construction and ``update``), every safetensors reader (policylib's own
:func:`adapters_store.safetensors_header.read_header` and ``safetensors``' ``load``,
``load_file`` and ``safe_open``), the value check and the bounded file reader are wrapped
wherever a module bound them, and each call on the adapter's bytes is counted. The server
runs in this process over a real Zenoh session; its work happens on its own threads, the
client's on the test's thread, so each side is counted apart.
"""

from __future__ import annotations

import collections
import hashlib
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import safetensors
import safetensors.numpy
import safetensors.torch
import store_helpers as h
from typer.testing import CliRunner

import adapters_store.readers
import adapters_store.safetensors_header
import adapters_store.values
from adapters_store import Store, digest_of, formats
from adapters_store.errors import IncompatibleAdapter, NonFiniteValues, ObjectNotFound
from policylib.cli.app import app
from policylib.library import LIBRARY_DIR, read_listing
from policylib.serve import zconfig
from policylib.serve.fleet import Fleet
from policylib.serve.server import PolicyServer
from policylib.trust import TrustSet, load_private_key, load_public_key, sign_adapter

KEY = LIBRARY_DIR / "demo-key" / "DEMO-policylib-demo.key"
PUB = LIBRARY_DIR / "demo-key" / "DEMO-policylib-demo.pub"
LISTING = read_listing()
TASK = "drawer-open-v3"
ROBOT = "once0"


def _variant(data: bytes, scale: float) -> bytes:
    """A valid adapter not in the shipped library: its ``lora_B`` scaled."""
    tensors = safetensors.numpy.load(data)
    for k in tensors:
        if k.endswith(".lora_B"):
            tensors[k] = (tensors[k] * np.float32(scale)).astype(np.float32)
    return safetensors.numpy.save(tensors, metadata=formats.parse_object(data).metadata)


class Counts:
    """Calls on one adapter's bytes, by what was done and on which side."""

    def __init__(self, adapter: bytes) -> None:
        self.adapter = adapter
        self.main = threading.get_ident()
        self.by: collections.Counter[tuple[str, str]] = collections.Counter()
        self._lock = threading.Lock()

    def saw(self, what: str, data: object) -> None:
        if self.is_adapter(data):
            side = "client" if threading.get_ident() == self.main else "server"
            with self._lock:
                self.by[(side, what)] += 1

    def is_adapter(self, data: object) -> bool:
        if isinstance(data, (str, Path)):  # a reader's path: a regular file of the adapter's bytes
            p = Path(data)
            return p.is_file() and p.stat().st_size == len(self.adapter) and p.read_bytes() == self.adapter
        try:
            view = memoryview(data)  # type: ignore[arg-type]
        except TypeError:
            return False
        return view.nbytes == len(self.adapter) and view.tobytes() == self.adapter

    def side(self, side: str) -> dict[str, int]:
        return {what: n for (s, what), n in sorted(self.by.items()) if s == side}


class _Hash:
    """A sha256 whose input is reported to :class:`Counts`."""

    def __init__(self, counts: Counts, real: Callable, data: bytes = b"", **kw) -> None:
        self._counts, self._h = counts, real(**kw)
        if data:
            self.update(data)

    def update(self, data) -> None:
        self._counts.saw("hash", data)
        self._h.update(data)

    def __getattr__(self, name: str):
        return getattr(self._h, name)


def _patch_everywhere(monkeypatch, original: object, replacement: object) -> None:
    """Replace ``original`` in every module that bound it (``from x import f`` included)."""
    for mod in list(sys.modules.values()):
        for name, value in list(getattr(mod, "__dict__", {}).items()):
            if value is original:
                monkeypatch.setattr(mod, name, replacement)


def _counting(counts: Counts, what: str, fn: Callable) -> Callable:
    def wrapper(data, *args, **kw):
        counts.saw(what, data)
        return fn(data, *args, **kw)

    return wrapper


@contextmanager
def instrumented(monkeypatch, adapter: bytes) -> Iterator[Counts]:
    counts = Counts(adapter)
    real_sha = hashlib.sha256
    _patch_everywhere(monkeypatch, real_sha, lambda data=b"", **kw: _Hash(counts, real_sha, data, **kw))
    readers = [
        ("parse", adapters_store.safetensors_header.read_header),
        ("parse", safetensors.numpy.load),
        ("parse", safetensors.numpy.load_file),
        ("parse", safetensors.torch.load),
        ("parse", safetensors.torch.load_file),
        ("parse", safetensors.safe_open),
        ("values", adapters_store.values.check_values),
        ("read", adapters_store.readers.read_regular),
    ]
    for what, fn in readers:
        _patch_everywhere(monkeypatch, fn, _counting(counts, what, fn))
    yield counts


@pytest.fixture()
def files(tmp_path: Path) -> dict[str, Path]:
    """A store holding the shipped base only, a new adapter for TASK and its demo signature."""
    library = Store(LIBRARY_DIR / "store", read_only=True)
    data = _variant(library.get(LISTING["tasks"][TASK]["adapter"]), 2.0)
    store = Store(tmp_path / "store", fsync=False)
    store.add_base(library.get(LISTING["base"]["digest"]))
    adapter = tmp_path / "adapter.safetensors"
    adapter.write_bytes(data)
    meta = formats.parse_object(data).meta
    sig = tmp_path / "adapter.sig"
    digest = str(digest_of(data))
    sig.write_bytes(sign_adapter(load_private_key(KEY), KEY.stem, digest, TASK, meta["base_digest"]))
    return {"store": tmp_path / "store", "adapter": adapter, "sig": sig, "digest": digest}


def test_add_adapter_reads_hashes_parses_and_checks_once(monkeypatch, files):
    data = files["adapter"].read_bytes()
    args = ["add-adapter", str(files["adapter"]), "--task", TASK, "--store", str(files["store"])]
    with instrumented(monkeypatch, data) as counts:
        res = CliRunner().invoke(app, [*args, "--signature", str(files["sig"])])
    assert res.exit_code == 0, res.output
    # before: read 3 times, hashed 5 times, parsed 8 times (the header's size check included)
    assert counts.side("client") == {"hash": 1, "parse": 1, "read": 1, "values": 1}
    assert Store(files["store"]).ref(TASK) == files["digest"]


def test_push_reads_hashes_parses_and_checks_once_per_side(monkeypatch, files):
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    trust = TrustSet([(PUB.stem, load_public_key(PUB))])
    data = files["adapter"].read_bytes()
    srv = PolicyServer(files["store"], robot=ROBOT, config=zconfig.server_config(listen=[endpoint]), trust=trust)
    args = ["push", str(files["adapter"]), "--task", TASK, "--robot", ROBOT, "--connect", endpoint]
    with srv, instrumented(monkeypatch, data) as counts:
        res = CliRunner().invoke(app, [*args, "--sign-key", str(KEY)])
    assert res.exit_code == 0, res.output
    assert res.stdout.strip() == files["digest"]
    assert counts.side("client") == {"hash": 1, "parse": 1, "read": 1}  # before: 3 of each
    assert counts.side("server") == {"hash": 1, "parse": 1, "values": 1}  # before: 6, 11, 3, and 3 reads
    store = Store(files["store"], read_only=True)
    assert store.ref(TASK) == files["digest"] and len(store.signatures(files["digest"])) == 1
    assert srv.service(ROBOT).runtime.fleet.cached() == [TASK]  # cached from the pushed bytes, not read back


def test_the_fleet_reads_hashes_parses_and_checks_an_adapter_once(monkeypatch, files):
    data = files["adapter"].read_bytes()
    store = Store(files["store"], fsync=False)
    store.add_adapter(data, TASK)
    fleet = Fleet(store)
    with instrumented(monkeypatch, data) as counts:
        entry = fleet.load(files["digest"])
        assert fleet.load(files["digest"]) is entry  # a hit reads nothing
    assert counts.side("client") == {"hash": 1, "parse": 1, "read": 1, "values": 1}  # before: parsed 3 times
    assert entry.task == TASK and not entry.mean.flags.writeable


def test_a_parsed_object_is_still_validated_and_a_signature_needs_its_adapter(tmp_path):
    """What the store takes as it is is only an object validated against the base it names."""
    base = h.make_base()
    bad_meta = h.adapter_meta(base)
    tensors = h.adapter_tensors(bad_meta, formats.parse_object(base).meta)
    tensors["log_std"][0] = np.nan
    bad = formats.parse_object(h.to_bytes("adapter", bad_meta, tensors), source="bad.safetensors")
    store = Store(tmp_path / "store", fsync=False)
    store.add_base(base)
    with pytest.raises(NonFiniteValues, match="bad.safetensors: tensor 'log_std' has 1 non-finite"):
        store.add_adapter(bad, "reach")  # parsed, not validated: the store validates it
    other = h.make_base(seed=1)  # same shapes, another digest: validated against it, not the stored base
    good = formats.validate_adapter(formats.parse_object(h.make_adapter(other)), formats.parse_object(other).meta)
    with pytest.raises(IncompatibleAdapter, match="is not in the store"):
        store.add_adapter(good, "reach")
    stray = formats.validate_adapter(formats.parse_object(h.make_adapter(base, seed=3)), base)
    doc = sign_adapter(load_private_key(KEY), KEY.stem, str(stray.digest), "reach", str(digest_of(base)))
    with pytest.raises(ObjectNotFound, match=f"object {stray.digest} not found in store"):
        store.add_signature(stray, doc)  # validated, but never stored
    assert store.add_adapter(stray, "reach").adapter is stray  # stored as it is: not parsed again
