"""Held-out evaluation of a library (``policylib library evaluate``), on real tiny policies and Meta-World."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from conftest import run_cli

import policylib
from policylib.errors import ConfigError, UnknownTaskError
from policylib.report.heldout import (
    HELDOUT_EPISODES,
    HELDOUT_SECOND_SEED,
    HELDOUT_SEED,
    evaluate_library,
    heldout_passes,
)
from policylib.report.library_section import heldout_lines
from policylib.spec import EVAL_EPISODES
from policylib.stats import wilson_interval


@pytest.fixture(scope="module")
def tiny_library(tmp_path_factory, tiny_base, tiny_adapter):
    """A library built from the tiny base (pick-place-v3) and the tiny drawer-open adapter."""
    from policylib.library.build import build_library

    root = tmp_path_factory.mktemp("heldout")
    runs = root / "runs"
    shutil.copytree(tiny_base, runs / "base", ignore=shutil.ignore_patterns("checkpoints"))
    shutil.copytree(tiny_adapter, runs / "lora", ignore=shutil.ignore_patterns("checkpoints"))
    build_library(runs / "base", [runs / "lora"], root / "library")
    return root / "library"


def test_passes_cover_every_goal_of_consecutive_seeds():
    assert HELDOUT_EPISODES == 4 * EVAL_EPISODES
    assert heldout_passes(HELDOUT_EPISODES) == [(HELDOUT_SEED + k, EVAL_EPISODES) for k in range(4)]
    assert heldout_passes(4) == [(HELDOUT_SEED, 4)]
    assert heldout_passes(120, first_seed=7) == [(7, 50), (8, 50), (9, 20)]
    with pytest.raises(ConfigError, match="at least 1 episode, got 0"):
        heldout_passes(0)


def test_heldout_seeds_are_disjoint_from_training_and_its_evaluations():
    from policylib.train.config import TrainConfig

    # a run of seed s trains on s .. s + n_envs - 1 and evaluates on 10_000 + s
    last = TrainConfig(task="reach-v3", mode="base", out=".", timesteps=1, seed=9_999)
    assert last.resolved_eval_seed < HELDOUT_SEED
    assert HELDOUT_SEED > 9_999 + 64  # any n_envs up to 64


def test_a_second_pass_over_one_seed_repeats_its_goals():
    """Why every pass has its own seed: an evaluation env's resets 51-100 replay resets 1-50."""
    from policylib.train.envs import make_env

    def resets(seed: int, n: int) -> np.ndarray:
        env = make_env("reach-v3", seed, evaluation=True)
        try:
            return np.array([env.reset()[0] for _ in range(n)])
        finally:
            env.close()

    first, second = np.split(resets(HELDOUT_SEED, 2 * EVAL_EPISODES), 2)
    assert all(np.any(np.all(first == obs, axis=1)) for obs in second)
    other = resets(HELDOUT_SEED + 1, EVAL_EPISODES)
    assert not any(np.any(np.all(first == obs, axis=1)) for obs in other)


def test_library_evaluate_records_heldout_figures(tiny_library):
    run_cli("library", "evaluate", "--library", str(tiny_library), "--episodes", "4")
    listing = json.loads((tiny_library / "library.json").read_text())
    for entry in (listing["base"], listing["tasks"]["drawer-open-v3"]):
        h = entry["heldout"]
        assert set(h) == {
            "episodes",
            "successes",
            "success",
            "wilson95",
            "seeds",
            "first_seed",
            "last_seed",
            "policylib_version",
        }
        assert h["episodes"] == 4 and 0 <= h["successes"] <= 4 and h["success"] == h["successes"] / 4
        assert tuple(h["wilson95"]) == wilson_interval(h["successes"], 4)
        assert h["seeds"] == f"{HELDOUT_SEED}, 4 episodes"
        assert h["policylib_version"] == policylib.__version__
        assert "eval_success" in entry  # the early-stopping figure stays beside it
    out = run_cli("library", "list", "--library", str(tiny_library)).stdout
    assert out.count("held-out ") == 2 and "/4)" in out
    md = "\n".join(heldout_lines(tiny_library))
    assert "| base | pick-place-v3 |" in md and f"seeds {HELDOUT_SEED}, policylib" in md


def test_a_second_independent_range_is_recorded_and_pooled(tiny_library):
    from policylib.library.marks import mark_of

    run_cli("library", "evaluate", "--library", str(tiny_library), "--episodes", "3", "--task", "drawer-open-v3")
    run_cli(
        "library", "evaluate", "--library", str(tiny_library), "--episodes", "2", "--second", "--task", "drawer-open-v3"
    )
    entry = json.loads((tiny_library / "library.json").read_text())["tasks"]["drawer-open-v3"]
    first, second = entry["heldout"], entry["heldout_second"]
    assert (first["first_seed"], second["first_seed"], second["episodes"]) == (HELDOUT_SEED, HELDOUT_SECOND_SEED, 2)
    m = mark_of(entry, 0.98)
    assert (m.successes, m.episodes, m.sets) == (first["successes"] + second["successes"], 5, 2)
    assert entry["bar_verdict"] == m.verdict and entry["reached_bar"] == m.reached_bar
    out = run_cli("library", "list", "--library", str(tiny_library)).stdout
    assert "/3) + " in out and "/2)" in out
    md = "\n".join(heldout_lines(tiny_library))
    assert f"seeds {HELDOUT_SECOND_SEED}, policylib" in md and "pooled over 2 seed ranges" in md


def test_held_out_ranges_stay_unseen_and_independent(tiny_library):
    with pytest.raises(ConfigError, match="held-out seeds start at 20000 or above"):
        evaluate_library(tiny_library, episodes=2, first_seed=10_001)
    evaluate_library(tiny_library, episodes=2, tasks=["drawer-open-v3"])  # set 1: seed 20000
    with pytest.raises(ConfigError, match="overlap the heldout seeds 20000-20000 of drawer-open-v3"):
        evaluate_library(tiny_library, episodes=2, tasks=["drawer-open-v3"], first_seed=HELDOUT_SEED, second=True)
    assert (
        json.loads((tiny_library / "library.json").read_text())["tasks"]["drawer-open-v3"]["heldout"]["episodes"] == 2
    )


def test_one_task_only_and_its_record_is_deterministic(tiny_library):
    before = json.loads((tiny_library / "library.json").read_text())
    res = evaluate_library(tiny_library, episodes=2, tasks=["drawer-open-v3"])
    assert list(res) == ["drawer-open-v3"] and res["drawer-open-v3"]["episodes"] == 2
    again = evaluate_library(tiny_library, episodes=2, tasks=["drawer-open-v3"])
    assert again == res
    after = json.loads((tiny_library / "library.json").read_text())
    assert after["base"] == before["base"]  # the base was not selected: its record is untouched


def test_bad_requests_are_clear_errors_before_anything_runs(tiny_library):
    before = (tiny_library / "library.json").read_text()
    with pytest.raises(ConfigError, match="at least 1 episode"):
        evaluate_library(tiny_library, episodes=0)
    with pytest.raises(UnknownTaskError, match=r"hammer-v3 name no policy of the library.*drawer-open-v3"):
        evaluate_library(tiny_library, episodes=2, tasks=["hammer-v3"])
    assert (tiny_library / "library.json").read_text() == before
    for args, msg in ((("--episodes", "0"), "at least 1 episode"), (("--task", "hammer-v3"), "name no policy")):
        proc = run_cli("library", "evaluate", "--library", str(tiny_library), *args, check=False)
        assert proc.returncode == 2 and proc.stderr.startswith("error: ") and msg in proc.stderr
