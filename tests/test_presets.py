"""Named training recipes (``finetune --preset``): every packaged preset loads and changes what it
says; a real tiny fine-tune with a preset records it; sweep plans name preset runs apart."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import run_cli

from policylib.errors import ConfigError
from policylib.lora.config import LoraConfig
from policylib.sweep.plan import load_plan
from policylib.train.config import TrainConfig, with_preset
from policylib.train.hyperparams import load_hyperparams
from policylib.train.presets import Preset, get_preset, load_presets

REPO = Path(__file__).resolve().parents[1]
DIGEST = "sha256:83fea7cda2668779b41006051292d29c4b3e474e8b1fdc82f5d72280dc2c990d"


def test_every_packaged_preset_is_valid_and_changes_something():
    presets = load_presets()
    assert {"lora-hi-lr", "lora-alpha-2r", "lora-critic-head", "lora-log-std-0", "lora-ent"} <= set(presets)
    paper = Preset(about="nothing")
    for name, p in presets.items():
        assert p.about and p != paper.model_copy(update={"about": p.about}), name
    hp = load_hyperparams("basketball-v3")
    assert get_preset("lora-hi-lr").apply_hyperparams(hp).learning_rate == pytest.approx(10 * hp.learning_rate)
    assert get_preset("lora-ent").apply_hyperparams(hp).ent_coef == pytest.approx(0.005)
    lora = LoraConfig(r=8)
    assert get_preset("lora-alpha-2r").apply_lora(lora).scaling == pytest.approx(2.0)
    assert get_preset("lora-critic-head").apply_lora(lora).target_modules[-1] == "value_net"
    assert get_preset("lora-hi-lr").apply_lora(lora) is lora


def test_bad_presets_are_clear_errors(tmp_path):
    with pytest.raises(ConfigError, match="unknown preset 'lora-fast'; known presets: lora-hi-lr"):
        get_preset("lora-fast")
    bad = tmp_path / "p.yml"
    bad.write_text("x:\n  about: a\n  learning_rate: 1\n")
    with pytest.raises(ConfigError, match="preset x: learning_rate: Extra inputs are not permitted"):
        load_presets(bad)
    bad.write_text("x:\n  about: a\n  extra_targets: [critic]\n")
    with pytest.raises(ConfigError, match="invalid LoRA target_modules"):
        load_presets(bad)
    bad.write_text("x:\n  about: a\n  hyperparams: {learning_rate: -1}\n")
    with pytest.raises(ConfigError, match="preset hyperparams: learning_rate: Input should be greater than 0"):
        get_preset("x", bad).apply_hyperparams(load_hyperparams("hammer-v3"))
    cfg = TrainConfig(task="hammer-v3", mode="scratch", out=tmp_path, timesteps=1, preset="lora-hi-lr")
    with pytest.raises(ConfigError, match="--preset applies to fine-tunes"):
        cfg.validate()
    full = TrainConfig(
        task="hammer-v3", mode="full", out=tmp_path, timesteps=1, base_path=tmp_path, preset="lora-alpha-2r"
    )
    with pytest.raises(ConfigError, match="preset lora-alpha-2r changes the LoRA settings: it needs --mode lora"):
        full.validate()
    with pytest.raises(ConfigError, match="it needs --mode lora and --rank"):
        with_preset(full)


def test_a_preset_sets_the_lora_settings_and_the_evaluation_interval(tmp_path):
    cfg = TrainConfig(
        task="hammer-v3", mode="lora", out=tmp_path, timesteps=1, lora_config=LoraConfig(r=4), preset="lora-eval-50k"
    )
    assert with_preset(cfg).eval_every == 50_000
    assert with_preset(cfg, eval_every_given=True).eval_every == cfg.eval_every
    alpha = with_preset(TrainConfig(**{**cfg.__dict__, "preset": "lora-alpha-2r"}))
    assert alpha.lora_config.lora_alpha == 8.0 and alpha.eval_every == cfg.eval_every
    assert with_preset(TrainConfig(**{**cfg.__dict__, "preset": None})) is not None


def test_a_fine_tune_with_a_preset_trains_and_records_it(tmp_path, tiny_base, tiny_hp):
    out = tmp_path / "run"
    args = ["finetune", "--base", str(tiny_base / "base.safetensors"), "--task", "drawer-open-v3", "--rank", "2"]
    args += ["--max-timesteps", "512", "--eval-every", "512", "--eval-episodes", "1", "--hyperparams", str(tiny_hp)]
    run_cli(*args, "--preset", "lora-log-std-0", "--out", str(out))
    rec = json.loads((out / "run.json").read_text())
    assert rec["preset"] == "lora-log-std-0" and rec["recipe"]["reset_log_std"] is True
    assert rec["config"]["preset"] == "lora-log-std-0" and rec["config"]["out"] == "run"
    assert rec["status"] in ("solved", "budget_exhausted") and rec["timesteps"] >= 512
    p = run_cli(*args, "--preset", "nope", "--out", str(tmp_path / "bad"), check=False)
    assert p.returncode == 2 and "unknown preset 'nope'" in p.stderr


def test_plans_name_preset_runs_apart(tmp_path):
    plan = tmp_path / "plan.yaml"
    plan.write_text(
        f"base: {DIGEST}\ngrid:\n  - {{tasks: [basketball-v3], modes: [lora], r: [8], seeds: [0], preset: lora-hi-lr}}\n"
        "  - {tasks: [basketball-v3], modes: [lora], r: [8], seeds: [0]}\n"
    )
    runs = load_plan(plan, tmp_path / "runs").runs
    assert [r.name for r in runs] == ["lora8-lora-hi-lr/basketball-v3-s0", "lora8/basketball-v3-s0"]
    cmd = runs[0].command("python", resume=False)
    assert cmd[cmd.index("--preset") + 1] == "lora-hi-lr" and "--preset" not in runs[1].command("python", resume=False)
    plan.write_text(f"base: {DIGEST}\nruns:\n  - {{task: hammer-v3, mode: full, seed: 0, preset: lora-alpha-2r}}\n")
    with pytest.raises(ConfigError, match=r"runs\[0\]: hammer-v3: preset lora-alpha-2r does not apply to mode full"):
        load_plan(plan, tmp_path / "runs")
    plan.write_text(f"base: {DIGEST}\nruns:\n  - {{task: hammer-v3, mode: lora, r: 1, seed: 0, preset: fast}}\n")
    with pytest.raises(ConfigError, match=r"runs\[0\]: hammer-v3: unknown preset 'fast'"):
        load_plan(plan, tmp_path / "runs")


def test_the_recipe_plan_runs_every_preset_on_three_seeds_of_both_hard_tasks(tmp_path):
    runs = load_plan(REPO / "runs" / "plans" / "recipe.yaml", tmp_path / "runs").runs
    by = {}
    for r in runs:
        by.setdefault((r.task, r.preset), set()).add(r.seed)
    assert {p for _, p in by} == set(load_presets())
    assert all(len(seeds) >= 3 and r in ("basketball-v3", "peg-unplug-side-v3") for (r, _), seeds in by.items())
    assert {r.r for r in runs} == {8}
