"""Adapter signatures: keys, the canonical statement, strict parsing and the trust set."""

from __future__ import annotations

import base64
import json
import stat
from datetime import datetime, timezone

import pytest

from policylib.errors import ConfigError, UntrustedAdapterError
from policylib.trust import (
    TrustSet,
    generate_key,
    key_id,
    load_private_key,
    load_public_key,
    parse_signature,
    sign_adapter,
)
from policylib.trust.statement import MAX_SIGNATURE_BYTES, canonical_json

ADAPTER = "sha256:" + "a" * 64
OTHER_ADAPTER = "sha256:" + "b" * 64
BASE = "sha256:" + "c" * 64
OTHER_BASE = "sha256:" + "d" * 64
TASK = "drawer-open-v3"
WHEN = datetime(2025, 1, 31, 12, 0, 0, tzinfo=timezone.utc)


@pytest.fixture
def alice(tmp_path):
    priv, pub = generate_key("alice", tmp_path / "keys")
    return load_private_key(priv), pub


@pytest.fixture
def signed(alice) -> bytes:
    return sign_adapter(alice[0], "alice", ADAPTER, TASK, BASE, time=WHEN)


def _verify(trust: TrustSet, sig: bytes | None, adapter=ADAPTER, task=TASK, base=BASE):
    return trust.verify(sig, adapter_digest=adapter, task=task, base_digest=base)


# --------------------------------------------------------------------------- keys


def test_generate_key_writes_private_0600_and_public(tmp_path):
    priv, pub = generate_key("alice", tmp_path)
    assert (priv.name, pub.name) == ("alice.key", "alice.pub")
    assert stat.S_IMODE(priv.stat().st_mode) == 0o600
    assert b"BEGIN PRIVATE KEY" in priv.read_bytes()
    assert b"BEGIN PUBLIC KEY" in pub.read_bytes()
    assert key_id(load_private_key(priv)) == key_id(load_public_key(pub))
    assert key_id(load_public_key(pub)).startswith("ed25519:") and len(key_id(load_public_key(pub))) == 24


def test_generate_key_refuses_to_overwrite(tmp_path):
    priv, pub = generate_key("alice", tmp_path)
    before = priv.read_bytes(), pub.read_bytes()
    with pytest.raises(ConfigError, match="refusing to overwrite .*alice.key"):
        generate_key("alice", tmp_path)
    assert (priv.read_bytes(), pub.read_bytes()) == before
    priv.unlink()  # a lone public key is not overwritten either
    with pytest.raises(ConfigError, match="refusing to overwrite .*alice.pub"):
        generate_key("alice", tmp_path)
    assert not priv.exists()


def test_generate_key_rejects_bad_names(tmp_path):
    with pytest.raises(ConfigError, match="invalid signer name"):
        generate_key("../evil", tmp_path)


def test_load_key_errors(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_public_key(tmp_path / "missing.pub")
    (tmp_path / "junk.pub").write_text("not a key")
    with pytest.raises(ConfigError, match="not a PEM public key"):
        load_public_key(tmp_path / "junk.pub")
    priv, _ = generate_key("alice", tmp_path)
    with pytest.raises(ConfigError, match="not a PEM public key"):
        load_public_key(priv)


# --------------------------------------------------------------------------- statement


def test_signature_document_is_canonical_and_parses(signed, alice):
    doc = json.loads(signed)
    assert signed == canonical_json(doc)
    st = parse_signature(signed).statement
    assert (st.adapter, st.task, st.base, st.signer, st.v) == (ADAPTER, TASK, BASE, "alice", 1)
    assert st.key_id == key_id(alice[0])
    assert st.time == "2025-01-31T12:00:00Z" and st.signed_at == WHEN
    assert parse_signature(signed).to_bytes() == signed


def test_sign_rejects_bad_inputs(alice):
    with pytest.raises(ConfigError, match="invalid adapter digest"):
        sign_adapter(alice[0], "alice", "sha256:xyz", TASK, BASE)
    with pytest.raises(ConfigError, match="no timezone"):
        sign_adapter(alice[0], "alice", ADAPTER, TASK, BASE, time=datetime(2025, 1, 1))


def _mutate(signed: bytes, **changes) -> bytes:
    doc = json.loads(signed)
    doc["statement"].update(changes)
    return canonical_json(doc)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b"", "empty"),
        (b"\xff\xfe", "not UTF-8"),
        (b"{", "not JSON"),
        (b"[]", "must be a JSON object"),
        (b" " * (MAX_SIGNATURE_BYTES + 1), "over the"),
        (b'{"statement": {}, "signature": "", "extra": 1}', "exactly the keys"),
        (b'{"statement": {}, "statement": {}, "signature": ""}', "repeats the key"),
    ],
)
def test_parse_rejects_malformed_documents(data, match):
    with pytest.raises(UntrustedAdapterError, match=match):
        parse_signature(data)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"adapter": "sha256:ABC"}, "'adapter' is invalid"),
        ({"base": 7}, "'base' is invalid"),
        ({"task": "../x"}, "'task' is invalid"),
        ({"key_id": "rsa:00"}, "'key_id' is invalid"),
        ({"time": "2025-13-40T00:00:00Z"}, "not a valid date"),
        ({"time": "yesterday"}, "'time' is invalid"),
        ({"v": 2}, "version 2 is not supported"),
        ({"v": True}, "version True is not supported"),
        ({"extra": "x"}, "exactly the keys"),
    ],
)
def test_parse_rejects_bad_statements(signed, changes, match):
    with pytest.raises(UntrustedAdapterError, match=match):
        parse_signature(_mutate(signed, **changes))


def test_parse_rejects_bad_signature_field(signed):
    doc = json.loads(signed)
    doc["signature"] = "@@@"
    with pytest.raises(UntrustedAdapterError, match="not valid base64"):
        parse_signature(canonical_json(doc))
    doc["signature"] = base64.b64encode(b"x" * 10).decode()
    with pytest.raises(UntrustedAdapterError, match="10 bytes"):
        parse_signature(canonical_json(doc))


# --------------------------------------------------------------------------- trust set


def test_correct_signature_verifies(alice, signed):
    trust = TrustSet.from_paths([alice[1]])
    assert trust.enabled and len(trust) == 1
    st = _verify(trust, signed).statement
    assert st.signer == "alice" and trust.name_of(st.key_id) == "alice"


def test_unsigned_adapter_is_refused(alice):
    with pytest.raises(UntrustedAdapterError, match="has no signature"):
        _verify(TrustSet.from_paths([alice[1]]), None)


def test_untrusted_key_is_refused(tmp_path, alice):
    mallory, _ = generate_key("mallory", tmp_path / "other")
    sig = sign_adapter(load_private_key(mallory), "mallory", ADAPTER, TASK, BASE)
    with pytest.raises(UntrustedAdapterError, match=r"signed by 'mallory' .* not trusted \(trusted: alice"):
        _verify(TrustSet.from_paths([alice[1]]), sig)


def test_forged_statement_is_refused(alice, signed):
    forged = _mutate(signed, adapter=OTHER_ADAPTER)  # the statement changed, the signature did not
    with pytest.raises(UntrustedAdapterError, match="does not verify against key"):
        _verify(TrustSet.from_paths([alice[1]]), forged, adapter=OTHER_ADAPTER)


@pytest.mark.parametrize(
    ("offered", "match"),
    [
        ({"adapter": OTHER_ADAPTER}, f"covers adapter {ADAPTER}, not {OTHER_ADAPTER}"),
        ({"base": OTHER_BASE}, f"covers base {BASE}, not {OTHER_BASE}"),
        ({"task": "reach-v3"}, "covers task 'drawer-open-v3', not 'reach-v3'"),
    ],
)
def test_signature_for_something_else_is_refused(alice, signed, offered, match):
    with pytest.raises(UntrustedAdapterError, match=match):
        _verify(TrustSet.from_paths([alice[1]]), signed, **offered)


def test_rotation_two_trusted_keys_both_verify(tmp_path, alice, signed):
    bob_priv, bob_pub = generate_key("bob", tmp_path / "keys")
    by_bob = sign_adapter(load_private_key(bob_priv), "bob", ADAPTER, TASK, BASE)
    trust = TrustSet.from_paths([tmp_path / "keys"])  # a directory of *.pub
    assert trust.describe() == sorted(
        [f"alice ({key_id(load_public_key(alice[1]))})", f"bob ({key_id(load_public_key(bob_pub))})"]
    )
    assert _verify(trust, signed).statement.signer == "alice"
    assert _verify(trust, by_bob).statement.signer == "bob"
    only_bob = TrustSet.from_paths([bob_pub])  # alice's key removed from the set
    with pytest.raises(UntrustedAdapterError, match="not trusted"):
        _verify(only_bob, signed)


def test_empty_trust_set_is_disabled_and_bad_paths_fail(tmp_path):
    assert not TrustSet.from_paths([]).enabled
    with pytest.raises(ConfigError, match="does not exist"):
        TrustSet.from_paths([tmp_path / "nope.pub"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="holds no"):
        TrustSet.from_paths([tmp_path / "empty"])


# --------------------------------------------------------------------------- the signer's name, the time, bounded reads


def test_a_statement_naming_another_signer_than_its_key_is_refused(tmp_path, alice):
    bob_priv, bob_pub = generate_key("bob", tmp_path / "bob")
    trust = TrustSet.from_paths([alice[1], bob_pub])
    as_alice = sign_adapter(load_private_key(bob_priv), "alice", ADAPTER, TASK, BASE, time=WHEN)
    with pytest.raises(
        UntrustedAdapterError, match=r"declares signer 'alice', but its key ed25519:\w+ is trusted as 'bob'"
    ):
        _verify(trust, as_alice)
    assert (
        _verify(trust, sign_adapter(load_private_key(bob_priv), "bob", ADAPTER, TASK, BASE)).statement.signer == "bob"
    )


def test_a_statement_dated_in_the_future_is_refused(alice):
    from datetime import timedelta

    from policylib.trust.trustset import MAX_CLOCK_SKEW_S

    trust = TrustSet.from_paths([alice[1]])
    now = datetime.now(timezone.utc)
    late = sign_adapter(alice[0], "alice", ADAPTER, TASK, BASE, time=now + timedelta(seconds=MAX_CLOCK_SKEW_S + 60))
    with pytest.raises(UntrustedAdapterError, match=r"is dated \S+Z, in the future: more than the allowed clock skew"):
        _verify(trust, late)
    within = sign_adapter(alice[0], "alice", ADAPTER, TASK, BASE, time=now + timedelta(seconds=MAX_CLOCK_SKEW_S // 2))
    assert _verify(trust, within).statement.task == TASK


def test_verify_for_any_task_names_the_statements_task(alice, signed):
    assert _verify(TrustSet.from_paths([alice[1]]), signed, task=None).statement.task == TASK


def test_key_files_are_read_bounded(tmp_path, alice):
    import os

    from policylib.trust.keys import MAX_KEY_FILE, read_bounded

    fifo, zero, big = tmp_path / "fifo.pub", tmp_path / "zero.pub", tmp_path / "big.pub"
    os.mkfifo(fifo)
    zero.symlink_to("/dev/zero")
    with open(big, "wb") as f:
        f.truncate(10 << 30)  # sparse: 10 GiB that read nothing
    for path, why in ((fifo, "a FIFO"), (zero, "a character device"), (tmp_path, "a directory")):
        with pytest.raises(ConfigError, match=f"cannot read public key file {path}: it is {why}, not a regular file"):
            load_public_key(path)
    with pytest.raises(ConfigError, match=f"it is {10 << 30} bytes, larger than the {MAX_KEY_FILE}-byte limit"):
        load_private_key(big)
    with pytest.raises(ConfigError, match=r"public key file .*missing.pub does not exist"):
        load_public_key(tmp_path / "missing.pub")
    (tmp_path / "keys" / "evil.pub").symlink_to("/dev/zero")
    with pytest.raises(ConfigError, match="evil.pub: it is a character device"):
        TrustSet.from_paths([tmp_path / "keys"])
    assert read_bounded(alice[1], MAX_KEY_FILE, "public key file").startswith(b"-----BEGIN PUBLIC KEY")
