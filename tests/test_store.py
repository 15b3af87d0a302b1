"""Unit and concurrency tests of adapters_store (store, names, formats)."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import stat
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import store_helpers as h

from adapters_store import (
    BadMetadata,
    BadTensor,
    CorruptObject,
    Digest,
    HeaderTooLarge,
    IncompatibleAdapter,
    InvalidName,
    NonFiniteValues,
    NotSafetensors,
    ObjectNotFound,
    Store,
    StoreError,
    UnknownTask,
    default_root,
    digest_of,
    formats,
)

ROOT = Path(__file__).resolve().parents[1]
FORK = mp.get_context("fork")


@pytest.fixture()
def store(tmp_path: Path) -> Store:
    return Store(tmp_path / "store")


@pytest.fixture(scope="module")
def small() -> dict[str, bytes]:
    base = h.make_base()
    return {
        "base": base,
        "adapter": h.make_adapter(base, seed=1),
        "adapter2": h.make_adapter(base, seed=2),
        "adapter3": h.make_adapter(base, seed=3),
        "actor": h.make_adapter(base, seed=4, actor_only=True),
    }


def _age(store: Store, digest: str, seconds: float) -> None:
    p = store.path(digest, verify=False)
    t = time.time() - seconds
    os.utime(p, (t, t))


# ============================================================================ isolation


def test_import_pulls_no_torch_or_zenoh() -> None:
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]); import adapters_store, adapters_store.store, "
        "adapters_store.formats, adapters_store.names, adapters_store.errors; "
        "bad = [m for m in ('torch', 'zenoh') if m in sys.modules]; "
        "assert not bad, bad; print('ok')"
    )
    r = subprocess.run([sys.executable, "-c", code, str(ROOT)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "ok"


# ============================================================================ names


BAD_NAMES = [
    "../x",
    "a/../../etc",
    "..",
    "/abs",
    "a\x00b",
    "",
    "a\\b",
    "x" * 129,
    ".hidden",
    "a..b",
    "-x",
    "a b",
    "abc\n",
    "a/b",
    "tâche",
]


@pytest.mark.parametrize("name", BAD_NAMES)
def test_invalid_task_names_rejected_everywhere(
    store: Store, small: dict[str, bytes], tmp_path: Path, name: str
) -> None:
    d = store.put(small["base"])
    for call in (
        lambda: store.set_ref(name, d),
        lambda: store.ref(name),
        lambda: store.history(name),
        lambda: store.remove_ref(name),
        lambda: store.rollback(name),
        lambda: store.add_adapter(small["adapter"], name),
    ):
        with pytest.raises(InvalidName, match="invalid task name"):
            call()
    with pytest.raises(InvalidName, match="invalid task name"):
        store.resolve(name)
    # nothing escaped the store
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]
    assert store.refs() == {}
    assert not (tmp_path / "x").exists() and not (tmp_path / "x.json").exists()


@pytest.mark.parametrize("name", ["a", "pick-place-v3", "Task_1.b", "A" * 128, "0"])
def test_valid_task_names(store: Store, small: dict[str, bytes], name: str) -> None:
    d = store.put(small["base"])
    store.set_ref(name, d)
    assert store.ref(name) == d
    assert store.resolve(name) == d


def test_digest_parsing() -> None:
    d = Digest("SHA256:" + "AB" * 32)
    assert d == "sha256:" + "ab" * 32 and d.hex == "ab" * 32
    for bad in ["sha256:" + "a" * 63, "sha1:" + "a" * 64, "a" * 64, "sha256:" + "g" * 64, "sha256:" + "a" * 64 + "\n0"]:
        with pytest.raises(InvalidName, match="invalid digest"):
            Digest(bad)


def test_default_root_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("POLICYLIB_STORE", str(tmp_path / "envstore"))
    assert default_root() == tmp_path / "envstore"
    assert Store().root == tmp_path / "envstore"
    monkeypatch.delenv("POLICYLIB_STORE")
    assert default_root().name == "store" and "policylib" in str(default_root())


# ============================================================================ put / get


def test_put_layout_readonly_and_dedupe(store: Store, small: dict[str, bytes]) -> None:
    data = small["base"]
    d = store.put(data)
    assert d == digest_of(data) == "sha256:" + __import__("hashlib").sha256(data).hexdigest()
    p = store.root / "objects" / "sha256" / d.hex[:2] / d.hex[2:]
    assert p.is_file() and store.path(d) == p
    assert stat.S_IMODE(p.stat().st_mode) == 0o444
    assert store.get(d) == data
    assert store.put(data) == d and store.put(data, kind="base") == d
    assert store.objects() == [d]
    assert list((store.root / "tmp").iterdir()) == []
    assert store.has(d) and not store.has("sha256:" + "0" * 64)


def test_add_base_from_a_file_and_info(store: Store, small: dict[str, bytes], tmp_path: Path) -> None:
    f = tmp_path / "base.safetensors"
    f.write_bytes(small["base"])
    d = store.add_base(f).digest
    info = store.info(d)
    assert info.kind == "base" and info.size == len(small["base"]) and info.base_digest is None
    assert info.meta["obs_dim"] == 5 and info.tensors["action_net.weight"] == (2, 8)
    json.dumps(info.to_json())
    with pytest.raises(StoreError, match="cannot read"):
        store.add_base(tmp_path / "missing.safetensors")


def test_get_errors(store: Store) -> None:
    with pytest.raises(ObjectNotFound, match="not found in store"):
        store.get("sha256:" + "1" * 64)
    with pytest.raises(InvalidName, match="invalid digest"):
        store.get("sha256:xyz")


def test_corrupt_read_quarantines_and_never_returns_bytes(store: Store, small: dict[str, bytes]) -> None:
    d = store.put(small["base"])
    p = store.path(d, verify=False)
    os.chmod(p, 0o644)
    raw = bytearray(p.read_bytes())
    raw[-1] ^= 0x01
    p.write_bytes(raw)
    with pytest.raises(CorruptObject, match="digest mismatch") as ei:
        store.get(d)
    assert ei.value.digest == d and ei.value.quarantined_to
    assert not store.has(d)
    q = list((store.root / "quarantine").iterdir())
    assert any(x.name.startswith(d.hex) and not x.name.endswith(".reason") for x in q)
    assert any(x.name.endswith(".reason") for x in q)
    with pytest.raises(ObjectNotFound):
        store.get(d)
    assert store.put(small["base"]) == d and store.get(d) == small["base"]


def test_truncated_object_detected_by_size(store: Store, small: dict[str, bytes]) -> None:
    d = store.put(small["base"])
    p = store.path(d, verify=False)
    os.chmod(p, 0o644)
    with open(p, "r+b") as f:
        f.truncate(100)
    with pytest.raises(CorruptObject, match="size check failed"):
        store.get(d)


def test_dedupe_put_repairs_corrupt_copy(store: Store, small: dict[str, bytes]) -> None:
    d = store.put(small["base"])
    p = store.path(d, verify=False)
    os.chmod(p, 0o644)
    p.write_bytes(b"garbage")
    assert store.put(small["base"]) == d
    assert store.get(d) == small["base"]
    assert stat.S_IMODE(store.path(d).stat().st_mode) == 0o444


def test_put_wrong_kind(store: Store, small: dict[str, bytes]) -> None:
    with pytest.raises(BadMetadata, match="wrong kind: expected an adapter"):
        store.put(small["base"], kind="adapter")
    store.put(small["base"])
    with pytest.raises(BadMetadata, match="wrong kind: expected a base"):
        store.put(small["adapter"], kind="base")
    assert store.objects() == [digest_of(small["base"])]


def test_adapter_needs_base(store: Store, small: dict[str, bytes]) -> None:
    with pytest.raises(IncompatibleAdapter, match="is not in the store"):
        store.put(small["adapter"])
    assert store.objects() == []
    d = store.put(small["adapter"], base=small["base"])
    assert store.has(digest_of(small["base"])) and store.has(d)
    other_base = h.make_base(seed=9)
    with pytest.raises(IncompatibleAdapter, match="was trained on base"):
        store.put(small["adapter2"], base=other_base)


def test_put_with_base_of_base_rejected(store: Store, small: dict[str, bytes]) -> None:
    with pytest.raises(StoreError, match="only meaningful for adapters"):
        store.put(small["base"], base=small["base"])


def test_paper_dims_roundtrip(store: Store) -> None:
    base = h.make_paper_base()
    adapter = h.make_paper_adapter(base)
    assert 2_000_000 < len(base) < 8_000_000
    store.put(base)
    r = store.add_adapter(adapter, "pick-place")
    info = store.info("pick-place")
    assert info.kind == "adapter" and info.meta["rank"] == 8 and info.lora_config["r"] == 8
    assert info.tensors["mlp_extractor.policy_net.0.lora_A"] == (8, 39)
    assert info.tensors["mlp_extractor.policy_net.4.lora_B"] == (400, 8)
    assert info.tensors["action_net.lora_B"] == (4, 8)
    assert info.tensors["value_net.lora_B"] == (1, 8)
    assert store.get(r.digest) == adapter
    assert store.verify() == []


def test_add_adapter_dry_run_writes_nothing(store: Store, small: dict[str, bytes]) -> None:
    store.put(small["base"])
    r = store.add_adapter(small["adapter"], "reach", dry_run=True)
    assert r.dry_run and r.digest == digest_of(small["adapter"]) and not r.existed
    assert not store.has(r.digest) and store.refs() == {}
    with pytest.raises(NotSafetensors):
        store.add_adapter(b"junk", "reach", dry_run=True)


# ============================================================================ formats: validation failures


def _base_parts(meta: dict | None = None) -> tuple[dict, dict[str, np.ndarray]]:
    meta = meta or h.base_meta()
    return meta, h.base_tensors(meta)


def test_valid_objects_validate(small: dict[str, bytes]) -> None:
    pb = formats.validate_base(small["base"])
    assert pb.kind == "base" and set(pb.tensors) == set(formats.expected_base_tensors(pb.meta))
    pa = formats.validate_adapter(small["adapter"], small["base"])
    assert pa.kind == "adapter"
    formats.validate_adapter(small["actor"], pb)
    formats.validate_adapter(small["adapter"], pb.meta)
    tensors, md, off = formats.read_header(small["base"])
    assert md[formats.KIND_KEY] == "base" and off > 8
    assert all(isinstance(v, tuple) and len(v) == 3 for v in tensors.values())


def test_linear_layer_shapes_paper_dims() -> None:
    m = h.paper_base_meta()
    shapes = formats.linear_layer_shapes(m)
    assert shapes == {
        "mlp_extractor.policy_net.0": (400, 39),
        "mlp_extractor.policy_net.2": (400, 400),
        "mlp_extractor.policy_net.4": (400, 400),
        "mlp_extractor.value_net.0": (400, 39),
        "mlp_extractor.value_net.2": (400, 400),
        "mlp_extractor.value_net.4": (400, 400),
        "action_net": (4, 400),
        "value_net": (1, 400),
    }
    assert set(formats.linear_layer_shapes(m, actor_only=True)) == {
        "mlp_extractor.policy_net.0",
        "mlp_extractor.policy_net.2",
        "mlp_extractor.policy_net.4",
        "action_net",
    }
    t = formats.expected_base_tensors(m)
    assert len(t) == 8 * 2 + 3 and t["log_std"] == (4,) and t["obs_rms.var"] == (39,)
    assert len(formats.expected_base_tensors(h.paper_base_meta(actor_only=True))) == 4 * 2 + 3


@pytest.mark.parametrize(
    "data, exc, match",
    [
        (b"", NotSafetensors, "not a safetensors file"),
        (b"hello", NotSafetensors, "not a safetensors file"),
        (b"PK\x03\x04" + b"\x00" * 60, HeaderTooLarge, "header too large"),
        (struct.pack("<Q", formats.MAX_HEADER_BYTES + 1) + b"{}", HeaderTooLarge, "header too large"),
        (struct.pack("<Q", 100) + b"{}", NotSafetensors, "truncated"),
        (struct.pack("<Q", 4) + b"[1] ", NotSafetensors, "does not start with a JSON object"),
        (struct.pack("<Q", 4) + b"{x: ", NotSafetensors, "not well-formed JSON"),
        (struct.pack("<Q", 3) + b"\xff\xfe{", NotSafetensors, "not UTF-8"),
    ],
)
def test_not_safetensors(data: bytes, exc: type, match: str, tmp_path: Path) -> None:
    with pytest.raises(exc, match=match):
        formats.parse_object(data)
    with pytest.raises(exc, match=match):
        Store(tmp_path / "s").put(data)


def test_header_bound_is_inclusive() -> None:
    hdr = b"{}" + b" " * (formats.MAX_HEADER_BYTES - 2)
    formats.read_header(struct.pack("<Q", len(hdr)) + hdr)  # exactly at the bound: OK (empty file)
    hdr2 = hdr + b" "
    with pytest.raises(HeaderTooLarge, match="at most 1048576"):
        formats.read_header(struct.pack("<Q", len(hdr2)) + hdr2)


def test_truncated_and_trailing(small: dict[str, bytes]) -> None:
    b = small["base"]
    with pytest.raises(NotSafetensors, match="truncated"):
        formats.validate_base(b[:-4])
    with pytest.raises(NotSafetensors, match="truncated"):
        formats.validate_base(b[:40])
    with pytest.raises(NotSafetensors, match="trailing bytes"):
        formats.validate_base(b + b"\x00\x00\x00\x00")


def _rewrite(data: bytes, mutate) -> bytes:
    hdr, body = h.split(data)
    mutate(hdr)
    return h.raw_safetensors(hdr, body)


def _first_tensor(hdr: dict) -> str:
    return sorted((k for k in hdr if k != "__metadata__"), key=lambda k: hdr[k]["data_offsets"][0])[0]


def test_bad_offsets(small: dict[str, bytes]) -> None:
    b = small["base"]

    def overlap(hdr: dict) -> None:
        names = sorted((k for k in hdr if k != "__metadata__"), key=lambda k: hdr[k]["data_offsets"][0])
        s, e = hdr[names[1]]["data_offsets"]
        hdr[names[1]]["data_offsets"] = [s - 4, e - 4]

    def gap(hdr: dict) -> None:
        names = sorted((k for k in hdr if k != "__metadata__"), key=lambda k: hdr[k]["data_offsets"][0])
        s, e = hdr[names[0]]["data_offsets"]
        hdr[names[0]]["data_offsets"] = [s + 4, e + 4]

    def span(hdr: dict) -> None:
        n = _first_tensor(hdr)
        s, e = hdr[n]["data_offsets"]
        hdr[n]["data_offsets"] = [s, e + 4]

    def reversed_(hdr: dict) -> None:
        n = _first_tensor(hdr)
        s, e = hdr[n]["data_offsets"]
        hdr[n]["data_offsets"] = [e, s]

    def out_of_bounds(hdr: dict) -> None:
        names = sorted((k for k in hdr if k != "__metadata__"), key=lambda k: hdr[k]["data_offsets"][0])
        last = names[-1]
        s, e = hdr[last]["data_offsets"]
        hdr[last]["data_offsets"] = [s + 8, e + 8]

    with pytest.raises(BadTensor, match="bad data_offsets.*overlap|bad data_offsets"):
        formats.read_header(_rewrite(b, overlap))
    with pytest.raises(BadTensor, match="bad data_offsets .*gap"):
        formats.read_header(_rewrite(b, gap))
    with pytest.raises(BadTensor, match="bad data_offsets .*needs"):
        formats.read_header(_rewrite(b, span))
    with pytest.raises(BadTensor, match="bad data_offsets"):
        formats.read_header(_rewrite(b, reversed_))
    with pytest.raises(NotSafetensors, match="data section has only"):
        formats.read_header(_rewrite(b, out_of_bounds))
    with pytest.raises(BadTensor, match="exactly the keys"):
        formats.read_header(_rewrite(b, lambda hdr: hdr[_first_tensor(hdr)].update(extra=1)))
    with pytest.raises(BadTensor, match="unknown dtype"):
        formats.read_header(_rewrite(b, lambda hdr: hdr[_first_tensor(hdr)].update(dtype="F31")))
    with pytest.raises(BadTensor, match="shape must be"):
        formats.read_header(_rewrite(b, lambda hdr: hdr[_first_tensor(hdr)].update(shape=[-1])))


def test_duplicate_header_key(small: dict[str, bytes]) -> None:
    hdr, body = h.split(small["base"])
    n = _first_tensor(hdr)
    text = json.dumps(hdr)
    dup = text[:-1] + ", " + json.dumps(n) + ": " + json.dumps(hdr[n]) + "}"
    data = struct.pack("<Q", len(dup)) + dup.encode() + body
    with pytest.raises(NotSafetensors, match="duplicate key"):
        formats.read_header(data)


def test_wrong_dtype() -> None:
    meta, t = _base_parts()
    t["log_std"] = t["log_std"].astype(np.float64)
    with pytest.raises(BadTensor, match="'log_std' has wrong dtype F64, expected F32"):
        formats.validate_base(h.to_bytes("base", meta, t))


def test_wrong_shape() -> None:
    meta, t = _base_parts()
    t["action_net.weight"] = np.zeros((3, 8), np.float32)
    with pytest.raises(BadTensor, match=r"'action_net.weight' has wrong shape \(3, 8\), expected \(2, 8\)"):
        formats.validate_base(h.to_bytes("base", meta, t))
    meta, t = _base_parts()
    t["log_std"] = np.zeros((2, 1), np.float32)
    with pytest.raises(BadTensor, match="wrong shape"):
        formats.validate_base(h.to_bytes("base", meta, t))


def test_unknown_and_missing_tensor() -> None:
    meta, t = _base_parts()
    t["evil.weight"] = np.zeros((1,), np.float32)
    with pytest.raises(BadTensor, match=r"unknown tensor name\(s\) \['evil.weight'\]"):
        formats.validate_base(h.to_bytes("base", meta, t))
    meta, t = _base_parts()
    del t["log_std"]
    with pytest.raises(BadTensor, match=r"missing tensor\(s\) \['log_std'\]"):
        formats.validate_base(h.to_bytes("base", meta, t))
    # actor-only base must not carry critic tensors
    meta = h.base_meta(actor_only=True)
    t = h.base_tensors(h.base_meta())
    with pytest.raises(BadTensor, match="unknown tensor name"):
        formats.validate_base(h.to_bytes("base", meta, t))
    formats.validate_base(h.to_bytes("base", meta, h.base_tensors(meta)))


@pytest.mark.parametrize(
    "value, match", [(np.nan, "non-finite.*NaN"), (np.inf, "non-finite.*Inf"), (-np.inf, "non-finite.*Inf")]
)
def test_non_finite(value: float, match: str, tmp_path: Path) -> None:
    meta, t = _base_parts()
    t["mlp_extractor.policy_net.2.weight"][3, 4] = value
    data = h.to_bytes("base", meta, t)
    with pytest.raises(NonFiniteValues, match="'mlp_extractor.policy_net.2.weight' has 1 " + match):
        formats.validate_base(data)
    s = Store(tmp_path / "s")
    with pytest.raises(NonFiniteValues):
        s.put(data)
    assert s.objects() == []


def test_negative_variance() -> None:
    meta, t = _base_parts()
    t["obs_rms.var"][0] = -1.0
    with pytest.raises(NonFiniteValues, match="obs_rms.var.*negative"):
        formats.validate_base(h.to_bytes("base", meta, t))


def test_adapter_non_finite(small: dict[str, bytes]) -> None:
    bmeta = formats.parse_object(small["base"]).meta
    meta = h.adapter_meta(small["base"])
    t = h.adapter_tensors(meta, bmeta)
    t["action_net.lora_B"][0, 0] = np.nan
    with pytest.raises(NonFiniteValues, match="action_net.lora_B"):
        formats.validate_adapter(h.to_bytes("adapter", meta, t), small["base"])


@pytest.mark.parametrize("key", [formats.KIND_KEY, formats.VERSION_KEY, formats.META_KEY])
def test_missing_safetensors_metadata_key(key: str) -> None:
    meta, t = _base_parts()
    md = formats.make_metadata("base", meta)
    del md[key]
    with pytest.raises(BadMetadata, match=f"missing metadata key '{key}'"):
        formats.validate_base(h.to_bytes("base", meta, t, metadata=md))


def test_no_metadata_at_all() -> None:
    meta, t = _base_parts()
    with pytest.raises(BadMetadata, match="missing metadata key 'policylib.kind'"):
        formats.validate_base(h.to_bytes("base", meta, t, metadata={}))


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda m: m.pop("obs_dim"), "missing metadata key 'obs_dim'"),
        (lambda m: m.pop("act_dim"), "missing metadata key 'act_dim'"),
        (lambda m: m.pop("net_arch"), "missing metadata key 'net_arch'"),
        (lambda m: m["net_arch"].pop("vf"), "missing metadata key 'net_arch.vf'"),
        (lambda m: m.pop("activation"), "missing metadata key 'activation'"),
        (lambda m: m.pop("obs_norm"), "missing metadata key 'obs_norm'"),
        (lambda m: m["obs_norm"].pop("epsilon"), "missing metadata key 'obs_norm.epsilon'"),
        (lambda m: m.update(obs_dim="5"), "'obs_dim' in base meta must be a positive integer"),
        (lambda m: m.update(obs_dim=True), "'obs_dim' in base meta must be a positive integer"),
        (lambda m: m.update(act_dim=0), "'act_dim' in base meta must be a positive integer"),
        (lambda m: m["net_arch"].update(pi=[]), "'net_arch.pi' in base meta must be a non-empty list"),
        (lambda m: m["net_arch"].update(pi=[8, 0]), "'net_arch.pi' in base meta must be a non-empty list"),
        (lambda m: m.update(activation=3), "'activation' in base meta must be a string"),
        (lambda m: m["obs_norm"].update(clip="10"), "'obs_norm.clip' in base meta must be a finite number"),
        (lambda m: m.update(actor_only="yes"), "'actor_only' in base meta must be a boolean"),
    ],
)
def test_bad_base_meta(mutate, match: str) -> None:
    meta = h.base_meta()
    t = h.base_tensors(meta)
    mutate(meta)
    with pytest.raises(BadMetadata, match=match):
        formats.validate_base(h.to_bytes("base", meta, t))


def test_bad_metadata_strings() -> None:
    meta, t = _base_parts()
    md = formats.make_metadata("base", meta)
    for key, value, match in [
        (formats.KIND_KEY, "policy", "unknown kind 'policy'"),
        (formats.VERSION_KEY, "3", "unsupported format version '3'"),
        (formats.META_KEY, "{not json", "'policylib.meta' is not well-formed JSON"),
        (formats.META_KEY, '{"obs_dim": NaN}', "not well-formed JSON"),
        (formats.META_KEY, "[1, 2]", "must hold a JSON object"),
    ]:
        bad = dict(md, **{key: value})
        with pytest.raises(BadMetadata, match=match):
            formats.validate_base(h.to_bytes("base", meta, t, metadata=bad))


def test_wrong_kind(small: dict[str, bytes]) -> None:
    with pytest.raises(BadMetadata, match="wrong kind: expected a base, got 'adapter'"):
        formats.validate_base(small["adapter"])
    with pytest.raises(BadMetadata, match="wrong kind: expected an adapter, got 'base'"):
        formats.validate_adapter(small["base"], small["base"])


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda m: m.pop("task"), "missing metadata key 'task'"),
        (lambda m: m.pop("rank"), "missing metadata key 'rank'"),
        (lambda m: m.pop("lora_alpha"), "missing metadata key 'lora_alpha'"),
        (lambda m: m.pop("targets"), "missing metadata key 'targets'"),
        (lambda m: m.pop("base_digest"), "missing metadata key 'base_digest'"),
        (lambda m: m.pop("actor_only"), "missing metadata key 'actor_only'"),
        (lambda m: m.pop("obs_norm"), "missing metadata key 'obs_norm'"),
        (lambda m: m.update(rank=0), "'rank' in adapter meta must be a positive integer"),
        (lambda m: m.update(lora_alpha=-1), "'lora_alpha' in adapter meta must be a number > 0"),
        (lambda m: m.update(targets=[]), "'targets' in adapter meta must be a non-empty list"),
        (lambda m: m.update(targets=["action_net", "action_net"]), "has duplicates"),
        (lambda m: m.update(targets=["foo"]), "unknown target module 'foo'"),
        (lambda m: m.update(base_digest="sha256:abc"), "'base_digest' in adapter meta must be 'sha256:<64 hex>'"),
        (lambda m: m.update(actor_only=1), "'actor_only' in adapter meta must be a boolean"),
        (lambda m: m.update(actor_only=True), "actor_only but targets critic module"),
    ],
)
def test_bad_adapter_meta(small: dict[str, bytes], mutate, match: str) -> None:
    bmeta = formats.parse_object(small["base"]).meta
    meta = h.adapter_meta(small["base"])
    t = h.adapter_tensors(meta, bmeta)
    mutate(meta)
    with pytest.raises(BadMetadata, match=match):
        formats.validate_adapter(h.to_bytes("adapter", meta, t), small["base"])


def test_adapter_dims_not_matching_base(small: dict[str, bytes], tmp_path: Path) -> None:
    other_meta = h.base_meta(obs_dim=6)
    h.make_base(other_meta)
    # adapter built for `other` (obs_dim 6) but labelled with the small base's digest
    meta = h.adapter_meta(small["base"])
    data = h.to_bytes("adapter", meta, h.adapter_tensors(meta, other_meta))
    with pytest.raises(IncompatibleAdapter, match=r"adapter dims do not match base sha256:.*needs \("):
        formats.validate_adapter(data, small["base"])
    s = Store(tmp_path / "s")
    s.put(small["base"])
    with pytest.raises(IncompatibleAdapter, match="adapter dims do not match base"):
        s.put(data)
    with pytest.raises(IncompatibleAdapter, match="adapter dims do not match base"):
        s.add_adapter(data, "reach")
    assert s.refs() == {} and s.objects() == [digest_of(small["base"])]


def test_adapter_rank_mismatch(small: dict[str, bytes]) -> None:
    bmeta = formats.parse_object(small["base"]).meta
    meta = h.adapter_meta(small["base"], r=2)
    t = h.adapter_tensors(dict(meta, rank=3), bmeta)
    with pytest.raises(BadTensor, match="does not match r=2"):
        formats.validate_adapter(h.to_bytes("adapter", meta, t), small["base"])


def test_adapter_target_not_in_base(small: dict[str, bytes]) -> None:
    bmeta = formats.parse_object(small["base"]).meta
    meta = h.adapter_meta(small["base"], targets=["mlp_extractor.policy_net.4"])
    t = h.adapter_tensors(h.adapter_meta(small["base"], targets=["action_net"]), bmeta)
    with pytest.raises(IncompatibleAdapter, match="'mlp_extractor.policy_net.4', which base .* does not have"):
        formats.validate_adapter(h.to_bytes("adapter", meta, t), small["base"])
    ab_meta = h.base_meta(actor_only=True)
    ab = h.make_base(ab_meta)
    ameta = h.adapter_meta(ab, targets=["value_net"])
    t = h.adapter_tensors(h.adapter_meta(ab, targets=["action_net"]), ab_meta)
    with pytest.raises(IncompatibleAdapter, match="'value_net', which base"):
        formats.validate_adapter(h.to_bytes("adapter", ameta, t), ab)


def test_adapter_unknown_and_missing_tensors(small: dict[str, bytes]) -> None:
    bmeta = formats.parse_object(small["base"]).meta
    meta = h.adapter_meta(small["base"])
    t = h.adapter_tensors(meta, bmeta)
    t["action_net.weight"] = np.zeros((2, 8), np.float32)
    with pytest.raises(BadTensor, match="unknown tensor name.*action_net.weight"):
        formats.validate_adapter(h.to_bytes("adapter", meta, t), small["base"])
    t = h.adapter_tensors(meta, bmeta)
    del t["value_net.lora_A"]
    with pytest.raises(BadTensor, match="missing tensor.*value_net.lora_A"):
        formats.validate_adapter(h.to_bytes("adapter", meta, t), small["base"])


def test_adapter_base_not_a_base(store: Store, small: dict[str, bytes]) -> None:
    store.put(small["base"])
    a = store.put(small["adapter"])
    bmeta = formats.parse_object(small["base"]).meta
    meta = h.adapter_meta(small["base"], base_digest=str(a))
    data = h.to_bytes("adapter", meta, h.adapter_tensors(meta, bmeta))
    with pytest.raises(IncompatibleAdapter, match="names a 'adapter', not a base"):
        store.put(data)


# ============================================================================ formats: version 2 adapter meta (lora_config)


def _v2_bytes(base: bytes, mutate=None, version: str | None = None) -> bytes:
    """A v2 adapter whose meta is changed by ``mutate`` after the tensors were built."""
    bmeta = formats.parse_object(base).meta
    meta = h.adapter_meta(base, version="2")
    t = h.adapter_tensors(meta, bmeta)
    if mutate is not None:
        mutate(meta)
    return h.to_bytes("adapter", meta, t, metadata=formats.make_metadata("adapter", meta, version=version or "2"))


def test_v1_and_v2_adapters_validate_to_the_same_view(small: dict[str, bytes]) -> None:
    v1 = h.make_adapter(small["base"], seed=5)
    v2 = h.make_adapter(small["base"], seed=5, version="2")
    p1 = formats.validate_adapter(v1, small["base"])
    p2 = formats.validate_adapter(v2, small["base"])
    assert (p1.version, p2.version) == ("1", "2")
    assert p1.metadata[formats.VERSION_KEY] == "1" and p2.metadata[formats.VERSION_KEY] == "2"
    expected = {"r": 2, "lora_alpha": 4.0, "target_modules": h.ALL_SMALL_TARGETS}
    assert formats.lora_config(p1.meta) == formats.lora_config(p2.meta) == expected
    assert p1.lora_config == p2.lora_config == expected
    assert "rank" not in p2.meta and "targets" not in p2.meta and p2.meta["lora_config"] == expected
    assert {k: v.shape for k, v in p1.tensors.items()} == {k: v.shape for k, v in p2.tensors.items()}
    up = formats.upgrade_adapter_meta(p1.meta)
    assert up == p2.meta and formats.lora_config(up) == expected


def test_v2_adapter_in_the_store(store: Store, small: dict[str, bytes]) -> None:
    store.put(small["base"])
    v1 = store.add_adapter(h.make_adapter(small["base"], seed=6), "v1-task")
    v2 = store.add_adapter(h.make_adapter(small["base"], seed=6, version="2"), "v2-task")
    assert v1.digest != v2.digest
    i1, i2 = store.info("v1-task"), store.info("v2-task")
    assert i1.lora_config == i2.lora_config == {"r": 2, "lora_alpha": 4.0, "target_modules": h.ALL_SMALL_TARGETS}
    assert store.info(str(v1.base_digest)).lora_config is None
    json.dumps(i2.to_json())
    assert store.verify() == []


def test_make_metadata_version() -> None:
    base = h.make_base()
    assert formats.make_metadata("base", h.base_meta())[formats.VERSION_KEY] == formats.FORMAT_VERSION == "2"
    assert formats.make_metadata("adapter", h.adapter_meta(base))[formats.VERSION_KEY] == "1"
    assert formats.make_metadata("adapter", h.adapter_meta(base, version="2"))[formats.VERSION_KEY] == "2"
    assert formats.make_metadata("base", h.base_meta(), version="1")[formats.VERSION_KEY] == "1"
    with pytest.raises(ValueError, match="unknown format version '7'"):
        formats.make_metadata("base", h.base_meta(), version="7")
    v1_base = h.to_bytes(
        "base", h.base_meta(), h.base_tensors(h.base_meta()), formats.make_metadata("base", h.base_meta(), version="1")
    )
    assert formats.validate_base(v1_base).version == "1"  # a base's meta is the same in both versions


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda m: m.pop("lora_config"), r"missing metadata key 'lora_config' in adapter meta \(format version 2\)"),
        (lambda m: m["lora_config"].pop("r"), "missing metadata key 'lora_config.r'"),
        (lambda m: m["lora_config"].pop("lora_alpha"), "missing metadata key 'lora_config.lora_alpha'"),
        (lambda m: m["lora_config"].pop("target_modules"), "missing metadata key 'lora_config.target_modules'"),
        (lambda m: m["lora_config"].update(r=0), "'lora_config.r' in adapter meta must be a positive integer, got 0"),
        (lambda m: m["lora_config"].update(r=-2), "'lora_config.r' in adapter meta must be a positive integer"),
        (lambda m: m["lora_config"].update(r=2.0), "'lora_config.r' in adapter meta must be a positive integer"),
        (lambda m: m["lora_config"].update(r=True), "'lora_config.r' in adapter meta must be a positive integer"),
        (
            lambda m: m["lora_config"].update(lora_alpha=0),
            "'lora_config.lora_alpha' in adapter meta must be a number > 0",
        ),
        (
            lambda m: m["lora_config"].update(target_modules="action_net"),
            "'lora_config.target_modules' in adapter meta must be a non-empty list of module names",
        ),
        (
            lambda m: m["lora_config"].update(target_modules=[]),
            "'lora_config.target_modules' in adapter meta must be a non-empty list",
        ),
        (
            lambda m: m["lora_config"].update(target_modules=["action_net", "value_net", "action_net"]),
            "'lora_config.target_modules' in adapter meta has duplicates",
        ),
        (
            lambda m: m["lora_config"].update(target_modules=["foo"]),
            "unknown target module 'foo' in adapter meta 'lora_config.target_modules'",
        ),
        (lambda m: m.update(lora_config=[2, 4.0]), "'lora_config' in adapter meta must be an object"),
        (
            lambda m: m["lora_config"].update(use_rslora=True),
            r"unknown key\(s\) \['use_rslora'\] in adapter meta 'lora_config'",
        ),
        (lambda m: m.update(rank=2), r"flat key\(s\) \['rank'\] in adapter meta belong to format version 1"),
        (lambda m: m.update(actor_only=True), "actor_only but targets critic module"),
    ],
)
def test_bad_v2_adapter_meta(small: dict[str, bytes], mutate, match: str) -> None:
    with pytest.raises(BadMetadata, match=match):
        formats.validate_adapter(_v2_bytes(small["base"], mutate), small["base"])


def test_version_stamp_must_match_the_meta_layout(small: dict[str, bytes], tmp_path: Path) -> None:
    v2_as_v1 = _v2_bytes(small["base"], version="1")
    with pytest.raises(
        BadMetadata,
        match="'lora_config' in adapter meta belongs to format version 2, but the object declares version 1",
    ):
        formats.validate_adapter(v2_as_v1, small["base"])
    meta = h.adapter_meta(small["base"])
    t = h.adapter_tensors(meta, formats.parse_object(small["base"]).meta)
    v1_as_v2 = h.to_bytes("adapter", meta, t, metadata=formats.make_metadata("adapter", meta, version="2"))
    with pytest.raises(BadMetadata, match=r"missing metadata key 'lora_config' in adapter meta \(format version 2\)"):
        formats.validate_adapter(v1_as_v2, small["base"])
    s = Store(tmp_path / "s")
    s.put(small["base"])
    for bad in (v2_as_v1, v1_as_v2):
        with pytest.raises(BadMetadata, match="lora_config"):
            s.put(bad)
    assert s.objects() == [digest_of(small["base"])]


def test_adapter_meta_v2_checks_its_arguments(small: dict[str, bytes]) -> None:
    kw = dict(
        task="reach",
        lora_alpha=16.0,
        target_modules=("action_net",),
        base_digest=str(digest_of(small["base"])),
        actor_only=True,
        obs_norm=h.OBS_NORM,
    )
    meta = formats.adapter_meta_v2(r=8, **kw)
    assert meta["lora_config"] == {"r": 8, "lora_alpha": 16.0, "target_modules": ["action_net"]}
    with pytest.raises(BadMetadata, match="'lora_config.r' in adapter meta must be a positive integer, got 0"):
        formats.adapter_meta_v2(r=0, **kw)
    with pytest.raises(BadMetadata, match=r"flat key\(s\) \['targets'\]"):
        formats.adapter_meta_v2(r=8, targets=["action_net"], **kw)
    with pytest.raises(BadMetadata, match="a base has no LoRA settings"):
        _ = formats.parse_object(small["base"]).lora_config


def test_lora_config_of_v1_meta_errors(small: dict[str, bytes]) -> None:
    meta = h.adapter_meta(small["base"])
    assert formats.lora_config(meta) == {"r": 2, "lora_alpha": 4.0, "target_modules": h.ALL_SMALL_TARGETS}
    with pytest.raises(BadMetadata, match="missing metadata key 'rank'"):
        formats.lora_config({k: v for k, v in meta.items() if k != "rank"})
    with pytest.raises(BadMetadata, match="adapter meta must be a JSON object"):
        formats.lora_config([1, 2])  # type: ignore[arg-type]


# ============================================================================ refs, history, rollback


def test_refs_and_resolve(store: Store, small: dict[str, bytes]) -> None:
    store.put(small["base"])
    r = store.add_adapter(small["adapter"], "reach")
    assert r.previous is None and not r.existed
    assert store.ref("reach") == r.digest and store.refs() == {"reach": r.digest}
    assert store.resolve("reach") == r.digest == store.resolve(r.digest) == store.resolve(r.digest[:14])
    ref_file = json.loads((store.root / "refs" / "tasks" / "reach.json").read_text())
    assert ref_file["digest"] == r.digest and ref_file["task"] == "reach"
    assert store.tasks_for(r.digest) == ["reach"]
    with pytest.raises(UnknownTask, match="unknown task 'nope'"):
        store.resolve("nope")
    assert store.ref("nope") is None
    with pytest.raises(ObjectNotFound):
        store.resolve("sha256:" + "f" * 64)
    with pytest.raises(InvalidName, match="invalid digest"):
        store.resolve("sha256:ab")
    with pytest.raises(ObjectNotFound, match="not found"):
        store.set_ref("reach", "sha256:" + "f" * 64)
    with pytest.raises(InvalidName):
        store.set_ref("reach", "not-a-digest")
    assert store.ref("reach") == r.digest


def test_history_and_rollback(store: Store, small: dict[str, bytes]) -> None:
    store.put(small["base"])
    a = store.add_adapter(small["adapter"], "t").digest
    b = store.add_adapter(small["adapter2"], "t").digest
    c = store.add_adapter(small["adapter3"], "t").digest
    hist = store.history("t")
    assert [e["digest"] for e in hist] == [a, b, c]
    assert [e["previous"] for e in hist] == [None, a, b]
    assert all(e["action"] == "set" and isinstance(e["time"], float) for e in hist)
    assert store.rollback("t") == b and store.ref("t") == b
    assert store.rollback("t") == a and store.ref("t") == a
    with pytest.raises(StoreError, match="no earlier version"):
        store.rollback("t")
    assert store.rollback("t", to=c) == c
    assert store.rollback("t", to=b[:15]) == b
    assert store.rollback("t") == c
    assert store.history("t")[-1]["action"] == "rollback"
    base_d = digest_of(small["base"])
    with pytest.raises(ObjectNotFound, match="not in the history"):
        store.rollback("t", to=base_d)
    with pytest.raises(UnknownTask):
        store.rollback("never")
    with pytest.raises(UnknownTask):
        store.history("never")


def test_remove_ref_and_restore(store: Store, small: dict[str, bytes]) -> None:
    store.put(small["base"])
    a = store.add_adapter(small["adapter"], "t").digest
    assert store.remove_ref("t") == a
    assert store.ref("t") is None and store.refs() == {}
    assert store.history("t")[-1] == {**store.history("t")[-1], "action": "remove", "digest": None, "previous": a}
    with pytest.raises(UnknownTask, match="no ref"):
        store.remove_ref("t")
    assert store.rollback("t") == a and store.ref("t") == a


def test_torn_history_line_is_tolerated(store: Store, small: dict[str, bytes]) -> None:
    d = store.put(small["base"])
    store.set_ref("t", d)
    hp = store.root / "refs" / "history" / "t.jsonl"
    with open(hp, "ab") as f:
        f.write(b'{"action": "set", "dig')  # crash mid-append
    d2 = store.put(h.make_base(seed=5))
    store.set_ref("t", d2)
    hist = store.history("t")
    assert [e["digest"] for e in hist] == [d, d2]
    assert len(hp.read_text().splitlines()) == 2  # the torn tail was dropped by the next append
    assert store.rollback("t") == d
    assert store.verify() == []
    with open(hp, "ab") as f:
        f.write(b'{"action": "se')
    assert store.verify() == []  # torn last line: crash residue, not reported
    assert [e["digest"] for e in store.history("t")] == [d, d2, d]
    with open(hp, "ab") as f:
        f.write(b"\nnot json\n")  # now the torn line is terminated: two malformed lines
    assert [p.what for p in store.verify()] == ["bad-history", "bad-history"]


def test_ref_never_names_adapter_without_base(store: Store, small: dict[str, bytes]) -> None:
    store.put(small["base"])
    a = store.put(small["adapter"])
    bp = store.path(digest_of(small["base"]), verify=False)
    os.unlink(bp)
    with pytest.raises(IncompatibleAdapter, match="its base .* is not in the store"):
        store.set_ref("t", a)
    assert store.ref("t") is None


# ============================================================================ gc


def test_gc_keeps_referenced_and_bases(store: Store, small: dict[str, bytes]) -> None:
    base = store.put(small["base"])
    a1 = store.add_adapter(small["adapter"], "t").digest
    a2 = store.add_adapter(small["adapter2"], "t").digest  # a1 now only in history
    other_base_bytes = h.make_base(seed=7)
    garbage = store.put(other_base_bytes)  # unreferenced
    young = store.put(h.make_base(seed=8))  # unreferenced but young
    for d in (base, a1, a2, garbage):
        _age(store, d, 7200)
    rep = store.gc(grace_seconds=3600, dry_run=True)
    assert rep.removed == [garbage] and store.has(garbage)
    rep = store.gc(grace_seconds=3600)
    assert rep.removed == [garbage] and rep.freed_bytes == len(other_base_bytes)
    assert all(store.has(d) for d in (base, a1, a2, young))
    rep = store.gc(grace_seconds=3600, prune_history=True)
    assert rep.removed == [a1]
    assert store.has(base) and store.has(a2) and store.has(young)  # base kept: a2 (referenced) needs it
    assert store.verify() == []
    with pytest.raises(ObjectNotFound, match="no longer in the store"):
        store.rollback("t")
    store.remove_ref("t")
    rep = store.gc(grace_seconds=3600, prune_history=True)
    assert sorted(rep.removed) == sorted([a2, base])
    assert store.objects() == [young]


def test_gc_keeps_base_of_young_adapter(store: Store, small: dict[str, bytes]) -> None:
    base = store.put(small["base"])
    a = store.put(small["adapter"])
    _age(store, base, 7200)
    assert store.gc(grace_seconds=3600).removed == []
    assert store.has(base) and store.has(a)
    with pytest.raises(StoreError, match=">= 0"):
        store.gc(-1)


def test_gc_sweeps_dead_temp(store: Store) -> None:
    dead = store.root / "tmp" / f"obj_999999999_abc_{__import__('socket').gethostname()}.tmp"
    dead.write_bytes(b"x")
    assert store.gc().swept_temp == 1 and not dead.exists()


# ============================================================================ verify


def test_verify_reports_every_problem(store: Store, small: dict[str, bytes]) -> None:
    assert store.verify() == []
    b = store.put(small["base"])
    a = store.add_adapter(small["adapter"], "t").digest
    bad = store.put(h.make_base(seed=3))
    store.set_ref("other", bad)
    assert store.verify() == []
    p = store.path(bad, verify=False)
    os.chmod(p, 0o644)
    raw = bytearray(p.read_bytes())
    raw[100] ^= 0xFF
    p.write_bytes(raw)
    (store.root / "objects" / "sha256" / "zz").mkdir()
    (store.root / "refs" / "tasks" / "ghost.json").write_text(
        json.dumps({"task": "ghost", "digest": "sha256:" + "9" * 64})
    )
    probs = store.verify()
    whats = sorted(x.what for x in probs)
    assert whats == ["corrupt", "dangling-ref", "dangling-ref", "permissions", "stray-file"] or whats == [
        "corrupt",
        "dangling-ref",
        "dangling-ref",
        "stray-file",
    ], probs
    assert any(x.digest == bad and x.what == "corrupt" for x in probs)
    assert store.has(bad)  # verify reports; it does not quarantine by default
    rep = store.verify_report(quarantine=True)
    assert not rep.ok and not store.has(bad)
    assert store.get(a) and store.get(b)


def test_verify_missing_base_and_permissions(store: Store, small: dict[str, bytes]) -> None:
    b = store.put(small["base"])
    a = store.put(small["adapter"])
    os.chmod(store.path(a, verify=False), 0o644)
    os.unlink(store.path(b, verify=False))
    whats = sorted(p.what for p in store.verify())
    assert whats == ["missing-base", "permissions"]


# ============================================================================ temp sweeping


def test_open_sweeps_only_stale_temp(tmp_path: Path) -> None:
    s = Store(tmp_path / "s")
    host = __import__("socket").gethostname()
    tmpd = s.root / "tmp"
    live = tmpd / f"obj_{os.getpid()}_aaaa_{host}.tmp"
    dead = tmpd / f"obj_999999999_bbbb_{host}.tmp"
    foreign = tmpd / "obj_999999999_cccc_some-other-host.tmp"
    old_live = tmpd / f"obj_{os.getpid()}_dddd_{host}.tmp"
    junk = tmpd / "whatever"
    for f in (live, dead, foreign, old_live, junk):
        f.write_bytes(b"partial")
    t = time.time() - 7200
    os.utime(old_live, (t, t))
    Store(tmp_path / "s")
    left = sorted(p.name for p in tmpd.iterdir())
    assert left == sorted([live.name, foreign.name, junk.name])
    Store(tmp_path / "s", tmp_max_age=0)
    assert list(tmpd.iterdir()) == []


def test_store_marker(tmp_path: Path) -> None:
    with pytest.raises(StoreError, match="no store at"):
        Store(tmp_path / "none", create=False)
    s = Store(tmp_path / "s")
    (s.root / "store.json").write_text('{"layout": 99}')
    with pytest.raises(StoreError, match="layout 99"):
        Store(tmp_path / "s")


# ============================================================================ concurrency (processes)


def _put_many(root: str, blobs: list[bytes], reps: int, out: mp.Queue) -> None:
    s = Store(root)
    res = []
    try:
        for _ in range(reps):
            for b in blobs:
                res.append(str(s.put(b)))
        out.put(("ok", res))
    except Exception as e:  # pragma: no cover - reported to the parent
        out.put(("err", repr(e)))


def _run_procs(procs: list, q: mp.Queue, timeout: float = 120) -> list:
    for p in procs:
        p.start()
    results = [q.get(timeout=timeout) for _ in procs]
    for p in procs:
        p.join(timeout)
        assert p.exitcode == 0
    return results


def test_concurrent_puts_same_bytes(tmp_path: Path, small: dict[str, bytes]) -> None:
    root = str(tmp_path / "s")
    Store(root).put(small["base"])
    q = FORK.Queue()
    procs = [FORK.Process(target=_put_many, args=(root, [small["adapter"]], 8, q)) for _ in range(4)]
    results = _run_procs(procs, q)
    assert all(r[0] == "ok" for r in results), results
    digests = {d for _, ds in results for d in ds}
    assert digests == {digest_of(small["adapter"])}
    s = Store(root)
    assert len(s.objects()) == 2 and s.verify() == []
    assert list((s.root / "tmp").iterdir()) == []


def test_concurrent_puts_different_bytes(tmp_path: Path) -> None:
    root = str(tmp_path / "s")
    blobs = [[h.make_base(seed=10 * w + i) for i in range(5)] for w in range(4)]
    q = FORK.Queue()
    procs = [FORK.Process(target=_put_many, args=(root, blobs[w] + blobs[(w + 1) % 4], 2, q)) for w in range(4)]
    results = _run_procs(procs, q)
    assert all(r[0] == "ok" for r in results), results
    s = Store(root)
    expected = {digest_of(b) for bs in blobs for b in bs}
    assert set(s.objects()) == expected and s.verify() == []
    assert list((s.root / "tmp").iterdir()) == []


def _ref_writer(root: str, base: bytes, seeds: list[int], out: mp.Queue) -> None:
    s = Store(root)
    try:
        for sd in seeds:
            r = s.add_adapter(h.make_adapter(base, seed=sd), "shared")
            try:
                s.get(r.digest)
                if sd % 3 == 0:
                    s.set_ref("shared", r.digest)
            except ObjectNotFound:
                # Legitimate: another writer moved the ref and gc(grace 0, prune_history) collected our
                # now-unreferenced object. set_ref must refuse a missing object rather than name it.
                if s.ref("shared") == r.digest:
                    raise
        out.put(("ok", len(seeds)))
    except Exception as e:  # pragma: no cover
        out.put(("err", repr(e)))


def _ref_checker(root: str, stop_after: float, out: mp.Queue) -> None:
    s = Store(root)
    checks = 0
    deadline = time.monotonic() + stop_after
    try:
        while time.monotonic() < deadline:
            with s._locked():  # a consistent view: ref and objects under the store lock
                d = s.ref("shared")
                if d is not None:
                    s.get(d)
                    base = s.info(d).base_digest
                    assert base is None or s.has(base)
            checks += 1
            rep = s.gc(grace_seconds=0, prune_history=True)
            assert rep.skipped_reason is None, rep.skipped_reason
            time.sleep(0.005)
        out.put(("ok", checks))
    except Exception as e:  # pragma: no cover
        out.put(("err", repr(e)))


def test_concurrent_ref_updates_with_gc(tmp_path: Path, small: dict[str, bytes]) -> None:
    root = str(tmp_path / "s")
    s = Store(root)
    s.put(small["base"])
    s.add_adapter(small["adapter"], "shared")
    q = FORK.Queue()
    procs = [
        FORK.Process(target=_ref_writer, args=(root, small["base"], list(range(100 + 20 * w, 120 + 20 * w)), q))
        for w in range(3)
    ]
    procs.append(FORK.Process(target=_ref_checker, args=(root, 3.0, q)))
    results = _run_procs(procs, q)
    assert all(r[0] == "ok" for r in results), results
    s = Store(root)
    d = s.ref("shared")
    assert d is not None and s.get(d)
    assert s.verify() == []
    assert len(s.history("shared")) >= 1 + 60


def _slow_putter(root: str, base: bytes, n: int, log_path: str, out: mp.Queue) -> None:
    s = Store(root)
    try:
        for i in range(n):
            d = s.put(h.make_adapter(base, seed=500 + i))
            with open(log_path, "a") as f:
                f.write(d + "\n")
            r = s.add_adapter(h.make_adapter(base, seed=900 + i), "live")
            if s.get(s.resolve("live")) is None or s.resolve("live") != r.digest:
                raise AssertionError("ref moved")
        out.put(("ok", n))
    except Exception as e:  # pragma: no cover
        out.put(("err", repr(e)))


def test_gc_against_concurrent_put(tmp_path: Path, small: dict[str, bytes]) -> None:
    root = str(tmp_path / "s")
    s = Store(root)
    base = s.put(small["base"])
    s.add_adapter(small["adapter"], "live")
    old_garbage = [s.put(h.make_base(seed=300 + i)) for i in range(3)]
    for d in [base, *old_garbage]:
        _age(s, d, 7200)
    log_path = str(tmp_path / "puts.log")
    q = FORK.Queue()
    p = FORK.Process(target=_slow_putter, args=(root, small["base"], 25, log_path, q))
    p.start()
    removed: set[str] = set()
    while p.is_alive():
        removed |= set(s.gc(grace_seconds=600).removed)
        time.sleep(0.01)
    status = q.get(timeout=60)
    p.join(60)
    assert status[0] == "ok", status
    assert removed == set(old_garbage)
    put_digests = Path(log_path).read_text().split()
    assert len(put_digests) == 25 and all(s.has(d) for d in put_digests)
    assert s.has(base) and s.get(s.resolve("live"))
    assert s.verify() == []
