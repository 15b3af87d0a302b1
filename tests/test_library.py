"""The shipped policy library (policylib/library): listing and store agree, objects verify."""

import pytest

from adapters_store import Store, formats
from policylib.errors import ArtifactError
from policylib.library import LIBRARY_DIR, read_listing, seed_store


@pytest.fixture(scope="module")
def listing():
    return read_listing()


def test_listing_matches_store(listing):
    store = Store(LIBRARY_DIR / "store")
    base = store.get(listing["base"]["digest"])  # digest-verified read
    base_meta = formats.validate_base(base).meta
    assert listing["base"]["task"] == "pick-place-v3"
    assert store.list_objects(kind="base") == [listing["base"]["digest"]]
    for task, entry in listing["tasks"].items():
        assert store.resolve(task) == entry["adapter"]
        meta = formats.validate_adapter(store.get(entry["adapter"]), base_meta).meta
        assert meta["task"] == task and meta["actor_only"] is True
        assert meta["base_digest"] == listing["base"]["digest"]
        assert entry["reached_bar"] == (entry["timesteps_to_success"] is not None)
        if entry["reached_bar"]:
            assert entry["eval_success"] >= listing["success_bar"]


def test_shipped_artifacts_stay_small(listing):
    total = sum(p.stat().st_size for p in (LIBRARY_DIR / "store").rglob("*") if p.is_file())
    assert total < 8 * 2**20


def test_seed_empty_store(tmp_path, listing):
    store = Store(tmp_path / "s")
    assert seed_store(store) == len(listing["tasks"])
    assert store.list_objects(kind="base") == [listing["base"]["digest"]]
    assert seed_store(store) == 0  # already has a base: untouched


def test_missing_library(tmp_path):
    with pytest.raises(ArtifactError, match="no policy library"):
        read_listing(tmp_path)
    (tmp_path / "library.json").write_text("{not json")
    with pytest.raises(ArtifactError, match="unreadable library listing"):
        read_listing(tmp_path)
