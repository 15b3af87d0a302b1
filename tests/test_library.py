"""The shipped policy library (policylib/library/data): listing and store agree, objects verify,
and using the library never writes into the package."""

import gc
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO

from adapters_store import Store, formats
from adapters_store.errors import BadMetadata
from policylib.errors import AdapterError
from policylib.library import LIBRARY_DIR, listing_path, open_library, read_listing
from policylib.library.seed import read_object, seed_store


@pytest.fixture(scope="module")
def listing():
    return read_listing()


def _snapshot(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))}


def test_listing_matches_store(listing):
    base = read_object(listing["base"]["digest"])  # digest-verified read
    base_meta = formats.validate_base(base).meta
    assert listing["base"]["task"] == "pick-place-v3"
    for task, entry in listing["tasks"].items():
        ref = json.loads((LIBRARY_DIR / "store" / "refs" / "tasks" / f"{task}.json").read_text())
        assert ref["digest"] == entry["adapter"]  # the shipped store's ref agrees with the listing
        meta = formats.validate_adapter(read_object(entry["adapter"]), base_meta).meta
        assert meta["task"] == task and meta["actor_only"] is True
        assert meta["base_digest"] == listing["base"]["digest"]
        assert entry["early_stop_reached_bar"] == (entry["timesteps_to_success"] is not None)
        if entry["early_stop_reached_bar"]:
            assert entry["eval_success"] >= listing["success_bar"]


def test_marks_follow_the_heldout_intervals(listing):
    """``reached_bar`` is the held-out verdict, not the early-stopping one: basketball is below the bar."""
    from policylib.library.marks import BELOW_BAR, mark_of

    bar = listing["success_bar"]
    for entry in [listing["base"], *listing["tasks"].values()]:
        m = mark_of(entry, bar)
        assert (entry["bar_verdict"], entry["reached_bar"]) == (m.verdict, m.reached_bar)
        lo, hi = m.interval
        assert (m.verdict == BELOW_BAR) == (hi < bar)
    basketball = listing["tasks"]["basketball-v3"]
    assert basketball["reached_bar"] is False and basketball["early_stop_reached_bar"] is True
    assert (
        mark_of(basketball, bar).successes
        == basketball["heldout"]["successes"] + basketball["heldout_second"]["successes"]
    )


def test_selection_matches_a_recount_of_the_committed_records(listing):
    """Every task states the runs it was chosen among, as the records in runs/ count them."""
    from policylib.library.selection import config_name, load_run_records

    records = load_run_records(REPO / "runs")
    for task, entry in listing["tasks"].items():
        sel = entry["selection"]
        same = [r for r in records if r["task"] == task and config_name(r) == sel["config"]]
        finished = [r for r in same if r["status"] != "interrupted"]
        solved = [r for r in finished if r["timesteps_to_success"] is not None]
        stale = "run `policylib library recount --records runs` after new records land"
        assert (sel["runs_considered"], sel["runs_reached_bar"]) == (len(finished), len(solved)), (task, stale)
        assert entry["runs_considered"] == len(finished) and sel["rule"] and sel["statement"]
        assert sel["policylib_versions"] == sorted({r["policylib_version"] for r in finished})


V1_ADAPTER = Path(__file__).parent / "data" / "basketball-v3.format-v1.safetensors"


def test_shipped_adapters_are_format_v2(listing):
    """Every shipped adapter, current or in a task's history, is format version 2, and the listing names its ``r``."""
    objects = [p.read_bytes() for p in sorted((LIBRARY_DIR / "store" / "objects").rglob("*")) if p.is_file()]
    parsed = [formats.parse_object(data) for data in objects if not data.startswith(b"{")]  # not a signature
    adapters = [p for p in parsed if p.kind == "adapter"]
    assert len(adapters) == 8 and all(p.version == formats.FORMAT_V2 and "rank" not in p.meta for p in adapters)
    for entry in listing["tasks"].values():
        assert formats.parse_object(read_object(entry["adapter"])).lora_config["r"] == entry["r"]
        assert "rank" not in entry


def test_a_format_v1_adapter_still_serves_as_its_v2_upgrade(tmp_path, listing):
    """The basketball adapter as it shipped in format version 1 (flat ``rank``/``targets``) still validates,
    is taken by a store, upgrades to exactly the shipped version 2 object, and acts bit for bit like it."""
    from adapters_store.names import digest_of
    from policylib.serve.runtime import Runtime

    v1 = V1_ADAPTER.read_bytes()
    base = read_object(listing["base"]["digest"])
    parsed = formats.validate_adapter(v1, base)
    assert parsed.version == formats.FORMAT_V1 and parsed.meta["rank"] == 8 and parsed.lora_config["r"] == 8
    v2 = formats.upgrade_adapter(v1)
    assert str(digest_of(v2)) == listing["tasks"]["basketball-v3"]["adapter"]  # the shipped object is its upgrade
    assert formats.upgrade_adapter(v2) == v2
    store = Store(tmp_path / "store")
    store.put(base, kind="base")
    store.add_adapter(v1, "basketball-v1")
    store.add_adapter(v2, "basketball-v3")
    obs = np.random.default_rng(0).normal(size=(20, 39)).astype(np.float32)
    for merge in (False, True):
        rt = Runtime(store, merge=merge)
        acts = {}
        for task in ("basketball-v1", "basketball-v3"):
            rt.select(task)
            rt.settle(10)
            acts[task] = np.stack([rt.act(o).action for o in obs])
        rt.close()
        assert np.array_equal(acts["basketball-v1"], acts["basketball-v3"]), merge
    with pytest.raises(BadMetadata, match="wrong kind: expected an adapter, got 'base'"):
        formats.upgrade_adapter(base)


def test_an_older_listing_names_the_rank_r(tmp_path, listing):
    """A listing written with the older key ``rank`` reads as ``r``."""
    old = {
        **listing,
        "tasks": {t: {("rank" if k == "r" else k): v for k, v in e.items()} for t, e in listing["tasks"].items()},
    }
    tmp_path.joinpath("library.json").write_text(json.dumps(old))
    assert read_listing(tmp_path)["tasks"] == listing["tasks"]


def test_shipped_artifacts_stay_small(listing):
    total = sum(p.stat().st_size for p in (LIBRARY_DIR / "store").rglob("*") if p.is_file())
    assert total < 8 * 2**20


def test_seed_empty_store(tmp_path, listing):
    store = Store(tmp_path / "s")
    assert seed_store(store) == len(listing["tasks"])
    assert store.list_objects(kind="base") == [listing["base"]["digest"]]
    assert seed_store(store) == 0  # already has a base: untouched


def test_open_library_writes_nothing_in_the_package(listing):
    before = _snapshot(LIBRARY_DIR)
    store = open_library()
    assert store.list_objects(kind="base") == [listing["base"]["digest"]]
    assert {t: store.resolve(t) for t in listing["tasks"]} == {t: e["adapter"] for t, e in listing["tasks"].items()}
    copy = store.root
    assert LIBRARY_DIR not in copy.parents and copy.is_dir()
    assert _snapshot(LIBRARY_DIR) == before
    del store
    gc.collect()
    assert not copy.exists()  # the temporary copy goes with its store


def test_open_library_into_a_directory(tmp_path, listing):
    store = open_library(tmp_path / "robot")
    assert store.root == tmp_path / "robot" and set(store.refs()) == set(listing["tasks"])
    history = store.history(next(iter(listing["tasks"])))
    again = open_library(tmp_path / "robot")  # holds a base already: nothing is copied again
    assert again.history(next(iter(listing["tasks"]))) == history


def test_a_damaged_library_is_refused(tmp_path, listing):
    lib = tmp_path / "lib"
    shutil.copytree(LIBRARY_DIR, lib, ignore=shutil.ignore_patterns("tmp", "locks", "quarantine", "runtime"))
    task, entry = next(iter(listing["tasks"].items()))
    obj = lib / "store" / "objects" / "sha256" / entry["adapter"][7:9] / entry["adapter"][9:]
    os.chmod(obj, 0o644)
    obj.write_bytes(obj.read_bytes()[:-1] + b"!")
    with pytest.raises(AdapterError, match="corrupt library object .* does not hash to"):
        open_library(tmp_path / "s1", lib)
    obj.unlink()
    with pytest.raises(AdapterError, match=f"lacks object {entry['adapter']}"):
        read_object(entry["adapter"], lib)
    bad = dict(listing, tasks={task: dict(entry, adapter="sha256:nope")})
    listing_path(lib).write_text(json.dumps(bad))
    with pytest.raises(AdapterError, match="lists a malformed digest"):
        open_library(tmp_path / "s2", lib)


def test_missing_library(tmp_path):
    with pytest.raises(AdapterError, match="no policy library"):
        read_listing(tmp_path)
    with pytest.raises(AdapterError, match="no policy library"):
        open_library(tmp_path / "s", tmp_path)
    (tmp_path / "library.json").write_text("{not json")
    with pytest.raises(AdapterError, match="unreadable library listing"):
        read_listing(tmp_path)


def _copy_run(src, dst, **changes):
    import json
    import shutil

    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("checkpoints", "resume"))
    rec = json.loads((dst / "run.json").read_text())
    rec.update(changes)
    (dst / "run.json").write_text(json.dumps(rec))
    return dst


def test_library_build_picks_the_best_run_and_marks_the_bar(tmp_path, tiny_base, tiny_adapter):
    from conftest import run_cli

    fe_low = {"success_rate": 0.1, "successes": 5, "episodes": 50, "wilson95": [0.04, 0.21]}
    fe_ok = {"success_rate": 0.98, "successes": 49, "episodes": 50, "wilson95": [0.9, 1.0]}
    low = _copy_run(
        tiny_adapter, tmp_path / "low", status="budget_exhausted", timesteps_to_success=None, final_eval=fe_low, seed=0
    )
    ok = _copy_run(tiny_adapter, tmp_path / "ok", status="solved", timesteps_to_success=512, final_eval=fe_ok, seed=1)
    running = _copy_run(tiny_adapter, tmp_path / "running", status="interrupted", seed=2)
    lib = tmp_path / "lib"
    args = ("--base-run", str(tiny_base), str(low), str(ok), str(running), "--out", str(lib))
    run_cli("library", "build", *args, "--records", str(tmp_path))
    entry = read_listing(lib)["tasks"]["drawer-open-v3"]
    assert entry["run"] == "ok" and entry["seed"] == 1  # outside a repository a run is named, not located
    assert entry["early_stop_reached_bar"] and entry["reached_bar"] is None and entry["bar_verdict"] == "not measured"
    sel = entry["selection"]
    assert (sel["runs_considered"], sel["runs_reached_bar"], sel["runs_in_progress"], sel["candidates"]) == (2, 1, 1, 2)
    assert sel["statement"].startswith("best of 2: 1 of the 2 finished lora-4 runs") and entry["runs_considered"] == 2
    store = Store(lib / "store")
    history = store.history("drawer-open-v3")
    # a rebuild that picks the same adapter changes nothing, not even the history
    run_cli("library", "build", "--base-run", str(tiny_base), str(low), str(ok), "--out", str(lib))
    assert store.history("drawer-open-v3") == history
    # only the below-bar run: listed, and marked
    lib2 = tmp_path / "lib2"
    run_cli("library", "build", "--base-run", str(tiny_base), str(low), "--out", str(lib2))
    assert read_listing(lib2)["tasks"]["drawer-open-v3"]["early_stop_reached_bar"] is False
    # a run trained on another base is refused, and nothing is written
    other = _copy_run(tiny_adapter, tmp_path / "other", base_digest="sha256:" + "1" * 64)
    p = run_cli(
        "library", "build", "--base-run", str(tiny_base), str(other), "--out", str(tmp_path / "lib3"), check=False
    )
    assert p.returncode != 0 and "was trained on base sha256:1111" in p.stderr
    assert not (tmp_path / "lib3").exists()  # validated before anything was written
    p = run_cli(
        "library",
        "build",
        "--base-run",
        str(tiny_base),
        str(tmp_path / "nowhere"),
        "--out",
        str(tmp_path / "lib3"),
        check=False,
    )
    assert p.returncode == 2 and "is not a run directory: cannot read" in p.stderr, p.stderr
    assert not (tmp_path / "lib3").exists()


def test_library_seed_command(tmp_path, listing):
    from typer.testing import CliRunner

    from policylib.cli.library import library_app

    runner = CliRunner()
    res = runner.invoke(library_app, ["seed", "--store", str(tmp_path / "s")])
    assert res.exit_code == 0 and f"copied the library's base and {len(listing['tasks'])} adapters" in res.stdout
    assert set(Store(tmp_path / "s").refs()) == set(listing["tasks"])
    res = runner.invoke(library_app, ["seed", "--store", str(tmp_path / "s")])
    assert res.exit_code == 0 and "already holds a base: nothing copied" in res.stdout
    res = runner.invoke(library_app, ["seed", "--store", str(tmp_path / "t"), "--library", str(tmp_path / "none")])
    assert res.exit_code == 2 and res.stderr.startswith(f"error: no policy library at {tmp_path / 'none'}")
