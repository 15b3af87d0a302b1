"""Hostile store entries and input files: every one is refused with a typed error, without
blocking or reading without bound, and nothing already stored is lost.

Entries are real: a FIFO (whose plain ``open`` would block forever), a directory, a
symbolic link to ``/dev/zero`` (endless), a sparse file larger than any object can be.
Each read runs in a helper thread with a generous join so that a regression hangs one
test, not the suite.
"""

from __future__ import annotations

import copy
import json
import os
import struct
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import store_helpers as h
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from adapters_store import (
    MAX_OBJECT_BYTES,
    BadInputFile,
    CorruptObject,
    ObjectNotFound,
    Store,
    StoreError,
    digest_of,
    formats,
    read_input_file,
)
from adapters_store.signatures import check_signature_document

HANG_GUARD_SECONDS = 120.0


def _run(fn: Callable[[], Any]) -> Any:
    """Run ``fn`` in a thread; fail (instead of hanging the suite) if it never returns."""
    out: dict[str, Any] = {}

    def target() -> None:
        try:
            out["value"] = fn()
        except BaseException as e:  # handed to the caller
            out["error"] = e

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(HANG_GUARD_SECONDS)
    assert not t.is_alive(), "the read blocked"
    if "error" in out:
        raise out["error"]
    return out.get("value")


def _make_fifo(p: Path) -> None:
    os.mkfifo(p)


def _make_dir(p: Path) -> None:
    p.mkdir()


def _make_dev_zero_link(p: Path) -> None:
    os.symlink("/dev/zero", p)


def _make_sparse(p: Path) -> None:
    with open(p, "wb") as f:
        f.truncate(MAX_OBJECT_BYTES + 1)


HOSTILE = {
    "fifo": (_make_fifo, "a FIFO"),
    "directory": (_make_dir, "a directory"),
    "dev-zero-link": (_make_dev_zero_link, "a symbolic link"),
    "sparse-oversized": (_make_sparse, "larger than the"),
}


@pytest.fixture()
def small() -> dict[str, bytes]:
    base = h.make_base()
    return {"base": base, "adapter": h.make_adapter(base, seed=1), "adapter2": h.make_adapter(base, seed=2)}


def _replace_entry(store: Store, digest: str, make: Callable[[Path], None]) -> Path:
    p = store.path(digest, verify=False)
    os.chmod(p, 0o644)
    p.unlink()
    make(p)
    return p


# ---------------------------------------------------------------------------- store entries


@pytest.mark.parametrize("kind", sorted(HOSTILE))
def test_hostile_object_entry_is_refused_and_quarantined(tmp_path: Path, small: dict[str, bytes], kind: str) -> None:
    make, what = HOSTILE[kind]
    s = Store(tmp_path / "s", fsync=False)
    base = s.put(small["base"])
    victim = s.add_adapter(small["adapter"], "t").digest
    healthy = s.add_adapter(small["adapter2"], "other").digest
    _replace_entry(s, victim, make)
    problems = _run(s.verify)  # reports without moving anything
    assert [(p.what, p.digest) for p in problems if p.what == "corrupt"] == [("corrupt", victim)]
    assert what in next(p.message for p in problems if p.what == "corrupt")
    with pytest.raises(CorruptObject, match=what) as ei:
        _run(lambda: s.get(victim))
    assert ei.value.quarantined_to is not None  # moved aside: it cannot wedge a later read
    with pytest.raises(ObjectNotFound):
        s.get(victim)
    assert s.get(healthy) == small["adapter2"] and s.get(base) == small["base"]
    assert s.add_adapter(small["adapter"], "t").digest == victim  # a put repairs it
    assert s.get(victim) == small["adapter"]


@pytest.mark.parametrize("kind", sorted(HOSTILE))
def test_hostile_entry_is_repaired_by_a_put(tmp_path: Path, small: dict[str, bytes], kind: str) -> None:
    make, _what = HOSTILE[kind]
    s = Store(tmp_path / "s", fsync=False)
    d = s.put(small["base"])
    _replace_entry(s, d, make)
    regular = kind == "sparse-oversized"  # present (has() does not verify), but never read
    assert s.has(d) is regular and s.objects() == ([d] if regular else []) and s.list_objects(kind="base") == []
    assert _run(lambda: s.put(small["base"])) == d
    assert s.get(d) == small["base"] and s.verify() == []


def test_symlinked_object_is_refused_by_read_and_verify_alike(tmp_path: Path, small: dict[str, bytes]) -> None:
    s = Store(tmp_path / "s", fsync=False)
    d = s.add_base(small["base"]).digest
    s.set_ref("t", d)
    outside = tmp_path / "elsewhere.safetensors"
    outside.write_bytes(small["base"])  # the right bytes, behind a link
    _replace_entry(s, d, lambda p: os.symlink(outside, p))
    whats = {p.what: p for p in s.verify()}
    assert set(whats) == {"corrupt", "dangling-ref"}
    assert "symbolic link" in whats["corrupt"].message and whats["corrupt"].digest == d
    assert not s.has(d)
    with pytest.raises(CorruptObject, match="symbolic link"):
        s.get(d)
    assert outside.read_bytes() == small["base"]  # the link was moved aside, its target untouched


def test_symlinked_fan_directory_is_refused(tmp_path: Path, small: dict[str, bytes]) -> None:
    s = Store(tmp_path / "s", fsync=False)
    d = s.put(small["base"])
    fan = s.path(d, verify=False).parent
    moved = tmp_path / "fan"
    fan.rename(moved)
    os.symlink(moved, fan)
    with pytest.raises(CorruptObject, match="not a plain directory"):
        s.get(d)
    assert (moved / d.hex[2:]).read_bytes() == small["base"]


def test_hostile_ref_file(tmp_path: Path, small: dict[str, bytes]) -> None:
    s = Store(tmp_path / "s", fsync=False)
    d = s.add_base(small["base"]).digest
    s.set_ref("good", d)
    os.mkfifo(s.root / "refs" / "tasks" / "fifo.json")
    assert _run(s.refs) == {"good": d}
    with pytest.raises(StoreError, match="a FIFO"):
        _run(lambda: s.ref("fifo"))
    assert "bad-ref" in {p.what for p in _run(s.verify)}
    rep = _run(lambda: s.gc(grace_seconds=0))
    assert rep.removed == [] and "cannot be read" in str(rep.skipped_reason)
    assert s.get(d) == small["base"]


def test_hostile_history_file(tmp_path: Path, small: dict[str, bytes]) -> None:
    s = Store(tmp_path / "s", fsync=False)
    d = s.add_base(small["base"]).digest
    os.mkfifo(s.root / "refs" / "history" / "t.jsonl")
    with pytest.raises(StoreError, match="a FIFO"):
        _run(lambda: s.history("t"))
    with pytest.raises(StoreError, match="not a regular file"):
        _run(lambda: s.set_ref("t", d))
    assert s.ref("t") is None
    assert [p.what for p in _run(s.verify)] == ["bad-history"]
    rep = _run(lambda: s.gc(grace_seconds=0))
    assert rep.removed == [] and "history" in str(rep.skipped_reason)
    assert _run(lambda: s.gc(grace_seconds=0, prune_history=True)).removed == [d]  # it names nothing then


def test_hostile_store_marker(tmp_path: Path) -> None:
    root = tmp_path / "s"
    root.mkdir()
    os.mkfifo(root / "store.json")
    with pytest.raises(StoreError, match="cannot read store marker.*a FIFO"):
        _run(lambda: Store(root))


# ---------------------------------------------------------------------------- input files


@pytest.mark.parametrize("kind", sorted(HOSTILE))
def test_hostile_input_file_is_refused(tmp_path: Path, small: dict[str, bytes], kind: str) -> None:
    make, what = HOSTILE[kind]
    what = "a character device" if kind == "dev-zero-link" else what  # an input link is followed
    p = tmp_path / "input.safetensors"
    make(p)
    s = Store(tmp_path / "s", fsync=False)
    s.put(small["base"])
    with pytest.raises(BadInputFile, match=what) as ei:
        _run(lambda: read_input_file(p))
    assert ei.value.path == str(p)
    with pytest.raises(BadInputFile, match=what):
        _run(lambda: s.add_adapter(p, "t"))
    with pytest.raises(BadInputFile, match=what):
        _run(lambda: s.add_base(p))
    ok = tmp_path / "ok.safetensors"
    ok.write_bytes(small["adapter"])
    with pytest.raises(BadInputFile, match=what):
        _run(lambda: s.add_adapter(ok, "t", base=p))
    assert s.refs() == {} and s.objects() == [digest_of(small["base"])]


def test_input_file_limits(tmp_path: Path, small: dict[str, bytes]) -> None:
    p = tmp_path / "a.safetensors"
    p.write_bytes(small["adapter"])
    assert read_input_file(p) == small["adapter"]
    link = tmp_path / "link.safetensors"
    os.symlink(p, link)
    assert read_input_file(link) == small["adapter"]  # a link to a regular file is fine
    with pytest.raises(BadInputFile, match="larger than the 100-byte limit"):
        read_input_file(p, limit=100)
    with pytest.raises(BadInputFile, match="cannot read .*No such file"):
        read_input_file(tmp_path / "missing")


# ---------------------------------------------------------------------------- gc and refs


def _tree(root: Path) -> dict[str, tuple[str, bytes | str]]:
    out: dict[str, tuple[str, bytes | str]] = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames:
            out[os.path.relpath(os.path.join(dirpath, name), root)] = ("dir", "")
        for name in filenames:
            p = os.path.join(dirpath, name)
            rel = os.path.relpath(p, root)
            out[rel] = ("link", os.readlink(p)) if os.path.islink(p) else ("file", Path(p).read_bytes())
    return out


def _age(s: Store, d: str, seconds: float = 7200) -> None:
    import time

    t = time.time() - seconds
    os.utime(s.path(d, verify=False), (t, t))


def test_gc_dry_run_changes_nothing(tmp_path: Path, small: dict[str, bytes]) -> None:
    s = Store(tmp_path / "s", fsync=False)
    base = s.put(small["base"])
    kept = s.add_adapter(small["adapter"], "t").digest
    garbage = s.put(h.make_base(seed=9))
    for d in (base, kept, garbage):
        _age(s, d)
    p = s.path(kept, verify=False)  # a corrupt kept adapter: a real gc quarantines it
    os.chmod(p, 0o644)
    raw = bytearray(p.read_bytes())
    raw[-1] ^= 1
    p.write_bytes(bytes(raw))
    (s.root / "tmp" / "obj_999999999_dead_otherhost.tmp").write_bytes(b"x")
    before = _tree(s.root)
    for prune in (False, True):
        rep = s.gc(grace_seconds=0, prune_history=prune, dry_run=True)
        assert rep.dry_run and rep.removed == [] and "could not be read" in str(rep.skipped_reason)
        assert _tree(s.root) == before
    p.write_bytes(bytes(raw[:-1]) + bytes([raw[-1] ^ 1]))  # repaired: the dry run now lists garbage
    before = _tree(s.root)
    rep = s.gc(grace_seconds=0, dry_run=True)
    assert rep.removed == [garbage] and _tree(s.root) == before
    assert s.gc(grace_seconds=0).removed == [garbage]


def test_malformed_ref_is_skipped_and_keeps_what_it_names(tmp_path: Path, small: dict[str, bytes]) -> None:
    s = Store(tmp_path / "s", fsync=False)
    base = s.put(small["base"])
    a = s.add_adapter(small["adapter"], "t").digest
    other = s.put(h.make_base(seed=4))
    for d in (base, a, other):
        _age(s, d)
    (s.root / "refs" / "tasks" / "t.json").write_text('{"digest": "' + a + '", "task": ')  # torn by hand
    assert s.refs() == {}
    with pytest.raises(StoreError, match="malformed"):
        s.ref("t")
    rep = s.gc(grace_seconds=0, prune_history=True)
    assert rep.removed == [other] and [p.what for p in rep.problems] == ["bad-ref"]
    assert s.has(a) and s.has(base)  # named in the malformed ref's text, and a's base
    assert json.loads(json.dumps(rep.to_json()))["problems"][0]["what"] == "bad-ref"
    assert [p.what for p in s.verify()] == ["bad-ref"]
    assert s.rollback("t", to=a) == a  # a rollback (or set_ref) replaces the bad ref
    assert s.refs() == {"t": a} and s.verify() == []


# ---------------------------------------------------------------------------- fuzzing the validators

FUZZ_BASE = h.make_base()
FUZZ_OBJECTS = {
    "base": FUZZ_BASE,
    "adapter-v1": h.make_adapter(FUZZ_BASE, seed=1),
    "adapter-v2": h.make_adapter(FUZZ_BASE, seed=2, version="2"),
}
FUZZ_SETTINGS = settings(max_examples=400, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
JSON_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(10**400), max_value=10**400)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12,
)
#: Values that break naive numeric code: too large for a float, the float limits, NaN, huge lists.
EXTREMES = st.sampled_from(
    [10**400, -(10**400), 2**64, -1, 0, 1e308, -1e308, 5e-324, float("nan"), float("inf"), "", [], {}, [0] * 50]
)
MUTATION_VALUES = st.one_of(EXTREMES, JSON_VALUES)


def _paths(obj: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _paths(v, (*prefix, i))
    return out


def _replace(obj: Any, path: tuple, value: Any) -> Any:
    if not path:
        return value
    obj = copy.deepcopy(obj)
    cur = obj
    for k in path[:-1]:
        cur = cur[k]
    cur[path[-1]] = value
    return obj


def _validators_raise_only_store_errors(data: bytes) -> None:
    base_meta = formats.parse_object(FUZZ_BASE).meta
    for check in (
        lambda: formats.parse_object(data),
        lambda: formats.validate_base(data),
        lambda: formats.validate_adapter(data, base_meta),
        lambda: formats.validate_adapter(data, FUZZ_BASE),
    ):
        try:
            check()
        except StoreError:
            pass  # the typed error of a malformed object (InvalidObject, IncompatibleAdapter)


@FUZZ_SETTINGS
@given(which=st.sampled_from(sorted(FUZZ_OBJECTS)), data=st.data())
def test_mutated_header_or_meta_raises_only_store_errors(which: str, data: st.DataObject) -> None:
    header, body = h.split(FUZZ_OBJECTS[which])
    if data.draw(st.booleans(), label="mutate the meta"):
        meta = json.loads(header["__metadata__"]["policylib.meta"])
        path = data.draw(st.sampled_from(_paths(meta)), label="meta path")
        meta = _replace(meta, path, data.draw(MUTATION_VALUES, label="value"))
        header = _replace(header, ("__metadata__", "policylib.meta"), json.dumps(meta))
    else:
        path = data.draw(st.sampled_from(_paths(header)), label="header path")
        header = _replace(header, path, data.draw(MUTATION_VALUES, label="value"))
    _validators_raise_only_store_errors(h.raw_safetensors(header, body))


@FUZZ_SETTINGS
@given(
    which=st.sampled_from(sorted(FUZZ_OBJECTS)),
    edits=st.lists(
        st.tuples(st.integers(0, 10**9), st.integers(0, 255), st.sampled_from("xid")), min_size=1, max_size=4
    ),
    value=st.floats(width=32, allow_nan=True, allow_infinity=True),
)
def test_mutated_bytes_raise_only_store_errors(which: str, edits: list, value: float) -> None:
    raw = bytearray(FUZZ_OBJECTS[which])
    struct.pack_into("<f", raw, len(raw) - 4, value)  # the last value: any float32 at all
    n = 8 + struct.unpack_from("<Q", raw)[0]
    for pos, byte, op in edits:
        i = pos % (n + 16)  # mostly the length prefix and the header
        if op == "x":
            raw[i % len(raw)] ^= byte or 1
        elif op == "i":
            raw.insert(i, byte)
        else:
            del raw[i % len(raw)]
    _validators_raise_only_store_errors(bytes(raw))


def test_deeply_nested_json_is_a_typed_error() -> None:
    deep = "[" * 100_000 + "]" * 100_000
    header, body = h.split(FUZZ_OBJECTS["adapter-v1"])
    text = json.dumps({**header, "x": 0}).replace('"x": 0', '"x": ' + deep).encode()
    with pytest.raises(StoreError, match="nested too deeply"):
        formats.parse_object(struct.pack("<Q", len(text)) + text + body)
    meta_deep = _replace(header, ("__metadata__", "policylib.meta"), deep)
    with pytest.raises(StoreError, match="nested too deeply"):
        formats.parse_object(h.raw_safetensors(meta_deep, body))
    with pytest.raises(StoreError, match="nested too deeply"):
        check_signature_document(b'{"statement": ' + b"[" * 8000 + b"]" * 8000 + b"}")


@FUZZ_SETTINGS
@given(doc=JSON_VALUES, raw=st.binary(max_size=64))
def test_signature_documents_raise_only_store_errors(doc: Any, raw: bytes) -> None:
    for data in (json.dumps(doc).encode(), json.dumps({"statement": doc}).encode(), b"{" + raw):
        try:
            check_signature_document(data)
        except StoreError:
            pass
