"""``policylib library sign``: the shipped library under a deployment's own key, in a real store,
verified by the trust layer that ``serve --trust`` uses."""

from __future__ import annotations

import pytest
from conftest import run_cli

from adapters_store import Store
from policylib.errors import AdapterError, ConfigError, UntrustedAdapterError
from policylib.library import LIBRARY_DIR, read_listing
from policylib.library.seed import seed_store
from policylib.library.signing import DEMO_PUBLIC_KEY, sign_library
from policylib.trust import TrustSet, generate_key

PENDULUM_LIBRARY = LIBRARY_DIR.parents[2] / "examples" / "pendulum" / "library"


def _verify_all(store: Store, trust: TrustSet) -> list[str]:
    """The tasks of the shipped library whose stored signatures ``trust`` accepts (as a select checks them)."""
    listing = read_listing(LIBRARY_DIR)
    accepted = []
    for task, entry in listing["tasks"].items():
        for document in store.signatures(entry["adapter"]):
            try:
                trust.verify(
                    document, adapter_digest=entry["adapter"], task=task, base_digest=listing["base"]["digest"]
                )
            except UntrustedAdapterError:
                continue
            accepted.append(task)
            break
    return sorted(accepted)


def test_sign_seeds_a_fresh_store_and_the_trust_set_accepts_every_task(tmp_path):
    private, public = generate_key("alice", tmp_path / "keys")
    store = Store(tmp_path / "store")
    tasks = sorted(read_listing(LIBRARY_DIR)["tasks"])
    alice = TrustSet.from_paths([public])
    added = sign_library(key=private, store=store)
    assert sorted(added) == tasks
    assert _verify_all(store, alice) == tasks
    assert _verify_all(store, TrustSet.from_paths([DEMO_PUBLIC_KEY])) == tasks  # the DEMO signature came along
    assert sign_library(key=private, store=store) == {}  # signing again adds nothing


def test_sign_into_an_already_seeded_store(tmp_path):
    store = Store(tmp_path / "store")
    seed_store(store)
    private, public = generate_key("bob", tmp_path / "keys")
    assert _verify_all(store, TrustSet.from_paths([public])) == []  # seeded: DEMO only
    sign_library(key=private, store=store)
    assert len(_verify_all(store, TrustSet.from_paths([public]))) == len(read_listing(LIBRARY_DIR)["tasks"])


def test_sign_refuses_a_store_of_another_base(tmp_path):
    store = Store(tmp_path / "store")
    seed_store(store, PENDULUM_LIBRARY)
    adapters = [e["adapter"] for e in read_listing(PENDULUM_LIBRARY)["tasks"].values()]
    before = [store.signatures(a) for a in adapters]
    private, _ = generate_key("alice", tmp_path / "keys")
    with pytest.raises(AdapterError, match=r"lacks library .*'s base: sign into a store seeded from the library"):
        sign_library(key=private, store=store)
    assert [store.signatures(a) for a in adapters] == before  # nothing signed, nothing lost


def test_sign_refuses_a_missing_key(tmp_path):
    with pytest.raises(ConfigError, match="nokey.key"):
        sign_library(key=tmp_path / "nokey.key", store=Store(tmp_path / "store"))


def test_library_sign_command(tmp_path):
    private, _ = generate_key("alice", tmp_path)
    env = {"POLICYLIB_STORE": str(tmp_path / "store")}
    p = run_cli("library", "sign", "--key", str(private), env=env)
    n = len(read_listing(LIBRARY_DIR)["tasks"])
    assert f"{n} of {n} tasks signed as alice" in p.stdout and "serve --trust" in p.stdout, p.stdout
    p = run_cli("library", "sign", "--key", str(private), env=env)
    assert f"0 of {n} tasks signed as alice" in p.stdout and f"({n} already were)" in p.stdout
    p = run_cli("library", "sign", "--key", str(tmp_path / "missing.key"), env=env, check=False)
    assert p.returncode == 2 and p.stderr.startswith("error: ") and len(p.stderr.strip().splitlines()) == 1
