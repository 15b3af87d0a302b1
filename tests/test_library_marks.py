"""What the library states about each policy: marks from held-out intervals, selections recounted
from run records, portable paths, and the report sections built on them (real files, no mocks)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from policylib.library import LIBRARY_DIR, read_listing
from policylib.library.marks import AT_BAR, BELOW_BAR, NOT_MEASURED, UNDECIDED, apply_mark, below_bar_adapters, mark_of
from policylib.library.paths import portable_path
from policylib.library.selection import RULE, config_name, recount_listing, selection_of
from policylib.report.findings import previous_verdicts, render_findings
from policylib.report.recipes import recipe_lines
from policylib.report.versions import learning_settings, version_lines


def _set(k: int, n: int) -> dict:
    return {"successes": k, "episodes": n, "success": k / n}


@pytest.mark.parametrize(
    ("sets", "verdict", "reached"),
    [
        ({"heldout": _set(200, 200)}, AT_BAR, True),
        ({"heldout": _set(186, 200)}, BELOW_BAR, False),
        ({"heldout": _set(193, 200)}, UNDECIDED, True),
        ({"heldout": _set(193, 200), "heldout_second": _set(200, 200)}, UNDECIDED, True),
        ({"heldout": _set(186, 200), "heldout_second": _set(191, 200)}, BELOW_BAR, False),
        ({}, NOT_MEASURED, None),
    ],
)
def test_a_mark_is_the_pooled_heldout_interval_against_the_bar(sets, verdict, reached):
    entry = {"eval_success": 1.0, **sets}
    m = apply_mark(entry, 0.98)
    assert (m.verdict, m.reached_bar) == (verdict, reached)
    assert (entry["bar_verdict"], entry["reached_bar"]) == (verdict, reached)
    assert m.episodes == sum(s["episodes"] for s in sets.values())
    if sets:
        lo, hi = m.interval
        assert (lo >= 0.98) == (verdict == AT_BAR) and (hi < 0.98) == (verdict == BELOW_BAR)
        assert f"{m.successes}/{m.episodes} = " in m.text() and "98% bar" in entry["bar_basis"]
    else:
        assert "not measured" in m.text()


def test_the_shipped_library_marks_basketball_below_the_bar():
    below = below_bar_adapters()
    listing = read_listing()
    assert {task for task, _ in below.values()} == {
        t for t, e in listing["tasks"].items() if mark_of(e, listing["success_bar"]).verdict == BELOW_BAR
    }
    task, m = below[listing["tasks"]["basketball-v3"]["adapter"]]
    assert task == "basketball-v3" and m.interval[1] < 0.98 and "below the 98% bar: held-out" in m.text()
    assert below_bar_adapters(Path("/nonexistent-library")) == {}


def _record(task: str, seed: int, solved: bool, version: str = "0.2.0", **extra) -> dict:
    return {
        "task": task,
        "mode": "lora",
        "rank": 8,
        "seed": seed,
        "status": "solved" if solved else "budget_exhausted",
        "timesteps_to_success": 100 if solved else None,
        "final_eval": {"success_rate": 1.0 if solved else 0.5, "successes": 50 if solved else 25, "episodes": 50},
        "policylib_version": version,
        "hyperparameters": {"learning_rate": 1e-4},
        "config": {"eval_every": 100_000},
        **extra,
    }


def test_a_selection_counts_every_finished_run_of_the_configuration():
    recs = [_record("basketball-v3", s, s == 1, version="0.1.0" if s < 3 else "0.2.0") for s in range(5)]
    recs.append(dict(_record("basketball-v3", 5, False), status="interrupted"))
    recs.append(_record("basketball-v3", 0, True, preset="lora-hi-lr"))  # another configuration
    recs.append(_record("hammer-v3", 0, True))
    sel = selection_of("basketball-v3", recs[1], recs, candidates=2, records_root=Path("runs"))
    assert (sel["config"], sel["runs_considered"], sel["runs_reached_bar"], sel["runs_in_progress"]) == (
        "lora-8",
        5,
        1,
        1,
    )
    assert sel["final_success_range"] == [0.5, 1.0] and sel["policylib_versions"] == ["0.1.0", "0.2.0"]
    assert sel["rule"] == RULE and sel["records"] == "runs"
    assert sel["statement"] == (
        "best of 5: 1 of the 5 finished lora-8 runs of basketball-v3 reached the 98% bar in training; "
        "the build chose among 2 of them"
    )
    assert config_name(recs[6]) == "lora-8+lora-hi-lr"
    none = selection_of("peg-unplug-side-v3", _record("peg-unplug-side-v3", 0, False), recs, None, Path("runs"))
    assert none["runs_considered"] == 0 and "counts are unknown" in none["statement"]


def test_recount_restates_a_listing_from_records(tmp_path):
    lib = tmp_path / "lib"
    shutil.copytree(LIBRARY_DIR, lib, ignore=shutil.ignore_patterns("store"))
    runs = tmp_path / "runs" / "lora8"
    for s in range(4):
        (runs / f"basketball-v3-s{s}").mkdir(parents=True)
        (runs / f"basketball-v3-s{s}" / "run.json").write_text(json.dumps(_record("basketball-v3", s, s in (1, 2))))
    (runs / "bad-s0").mkdir()
    (runs / "bad-s0" / "run.json").write_text("{not json")  # skipped with a warning
    listing = recount_listing(lib, tmp_path / "runs")
    entry = listing["tasks"]["basketball-v3"]
    assert (entry["runs_considered"], entry["runs_reached_bar"]) == (4, 2)
    assert entry["selection"]["statement"].startswith("best of 4: 2 of the 4") and entry["early_stop_reached_bar"]
    assert entry["reached_bar"] is False and entry["bar_verdict"] == BELOW_BAR
    assert "selection" not in listing["tasks"]["hammer-v3"] or listing["tasks"]["hammer-v3"]["selection"]
    assert json.loads((lib / "library.json").read_text()) == listing


def test_portable_paths_name_no_directory_of_the_machine(tmp_path):
    repo = Path(__file__).resolve().parents[1]
    assert portable_path(repo / "runs" / "lora8" / "x") == "runs/lora8/x"
    assert portable_path(Path("runs/lora8/x")) == "runs/lora8/x"
    assert portable_path(tmp_path / "run") == "run"
    assert portable_path(tmp_path / "base.safetensors", fallback="sha256:ab") == "sha256:ab"
    assert portable_path(None) is None


def test_a_training_config_records_portable_paths(tmp_path):
    from adapters_store.names import digest_of
    from policylib.train.config import TrainConfig

    base = tmp_path / "base.safetensors"
    base.write_bytes(b"not a base, only bytes to hash")
    cfg = TrainConfig(task="reach-v3", mode="full", out=tmp_path / "out", timesteps=1, base_path=base)
    d = cfg.to_json()
    assert d["out"] == "out" and d["base_path"] == str(digest_of(base.read_bytes()))
    repo = Path(__file__).resolve().parents[1]
    inside = TrainConfig(
        task="reach-v3", mode="full", out=repo / "runs" / "x", timesteps=1, base_path=repo / "README.md"
    )
    assert (inside.to_json()["out"], inside.to_json()["base_path"]) == ("runs/x", "README.md")


def test_no_committed_record_holds_an_absolute_path():
    repo = Path(__file__).resolve().parents[1]
    files = [*sorted((repo / "runs").rglob("run.json")), repo / "policylib" / "library" / "data" / "library.json"]
    for p in files:
        text = p.read_text()
        for prefix in ('"/work', '"/tmp', '"/root', '"/home', '"/Users'):
            assert prefix not in text, f"{p} holds an absolute path"


def test_the_report_states_versions_per_configuration():
    recs = [_record("drawer-open-v3", s, s < 3, version="0.1.0") for s in range(3)]
    recs += [_record("drawer-open-v3", s, False, version="0.2.0", config={"eval_every": 50_000}) for s in (3, 4)]
    recs += [_record("hammer-v3", 0, True)]
    md = "\n".join(version_lines(recs))
    assert "1 of the 2 configurations (task x configuration) mix runs" in md
    assert "| drawer-open-v3 | lora-8 | 0.1.0: 3/3 [44%, 100%]; 0.2.0: 0/2 [0%, 66%] |" in md
    assert "evaluation interval (0.1.0: 100000; 0.2.0: 50000)" in md
    assert learning_settings(recs[0])["LoRA scaling"] == "1" and "hammer-v3" not in md


def test_the_report_says_which_verdicts_changed():
    from policylib.report.findings import paper_findings

    summary = {("basketball-v3", "lora-1"): {"runs": 10, "solved": 3, "failed": 7, "in_progress": 0}}
    rows = paper_findings(summary)
    first = "\n".join(render_findings(rows, summary, None))
    assert first.count("| new |") == len(rows)
    previous = previous_verdicts(first)
    assert previous == {f.claim: f.verdict for f in rows}
    changed = dict(previous, **{rows[2].claim: "undecided" if rows[2].verdict != "undecided" else "agrees"})
    again = "\n".join(render_findings(rows, summary, changed))
    assert again.count("| unchanged |") == len(rows) - 1 and "**changed** (was" in again
    assert previous_verdicts("") == {}


def test_the_recipe_section_compares_presets_with_the_paper_on_the_same_seeds():
    recs = [_record("basketball-v3", s, s == 0) for s in range(5)]
    recs += [_record("basketball-v3", s, True, preset="lora-hi-lr") for s in range(3)]
    md = "\n".join(recipe_lines(recs))
    assert "| basketball-v3 | lora-hi-lr (lora-8) | 3/3 [44%, 100%] | 1/3 [6%, 79%] | not distinguishable yet" in md
    assert "No run of a preset yet" in "\n".join(recipe_lines(recs[:5])) and "- `lora-hi-lr`: " in "\n".join(
        recipe_lines(recs[:5])
    )
