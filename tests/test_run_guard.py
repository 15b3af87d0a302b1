"""Training into a directory that holds a run: refused unless --resume or --overwrite; publishing
below the success bar needs --force; an interrupted run says how to continue."""

import json
import shutil

import pytest

from policylib.errors import CheckpointError, ConfigError
from policylib.train.rundir import RunDir
from policylib.train.session import _check_resumable
from tests.conftest import REPO, load_record, run_cli

TINY = ("--eval-every", "512", "--eval-episodes", "1", "--seed", "5")


def test_a_committed_record_is_refused_without_resume_or_overwrite(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    shutil.copy(REPO / "runs" / "base" / "pick-place-v3-s0" / "run.json", out / "run.json")
    p = run_cli("train-base", "--timesteps", "512", "--out", str(out), check=False)
    assert p.returncode == 2, p.stderr
    assert p.stderr.startswith(f"error: {out} already holds a run (") and "--overwrite replaces it" in p.stderr
    assert (out / "run.json").read_bytes() == (REPO / "runs/base/pick-place-v3-s0/run.json").read_bytes()
    with pytest.raises(CheckpointError, match=r"already holds a run \(.*\): --resume continues it"):
        _check_resumable(RunDir(out), resume=False)
    with pytest.raises(ConfigError, match="give one of them"):
        _check_resumable(RunDir(out), resume=True, overwrite=True)
    with pytest.raises(CheckpointError, match="nothing to resume"):
        _check_resumable(RunDir(out), resume=True)
    _check_resumable(RunDir(tmp_path / "fresh"), resume=False)  # a fresh directory is fine


def test_overwrite_then_publish_below_the_bar_needs_force(tiny_hp, tiny_base, tmp_path):
    """One tiny fine-tune over a directory holding a run: --overwrite replaces it, the start banner
    and the evaluation line print without -v, and --publish refuses the 0% adapter."""
    out = tmp_path / "lora"
    out.mkdir()
    (out / "run.json").write_text(json.dumps({"status": "solved", "task": "drawer-open-v3"}))
    (out / "checkpoints").mkdir()
    (out / "checkpoints" / "stale").write_text("x")
    p = run_cli(
        "finetune", "--base", str(tiny_base / "base.safetensors"), "--task", "drawer-open-v3", "--rank", "2",
        "--max-timesteps", "512", "--hyperparams", str(tiny_hp), "--out", str(out), "--overwrite", "--publish",
        "--connect", "tcp/127.0.0.1:1", *TINY, check=False,
    )  # fmt: skip
    assert p.returncode == 1, p.stderr
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith("error: not published: the adapter reached 0%, below the 98% bar; --force publishes it")
    assert (out / "adapter.actor.safetensors").is_file()  # kept, for a later `policylib push`
    rec = load_record(out)
    assert rec["status"] != "solved" and rec["timesteps"] >= 512 and not (out / "checkpoints" / "stale").exists()
    assert "training drawer-open-v3 lora r=2" in p.stderr and "trainable parameters" in p.stderr, p.stderr
    assert "rounds up to a whole rollout" in p.stderr and "eval success" in p.stderr
