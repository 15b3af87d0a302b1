"""Real (tiny) train-base / finetune / eval runs through the CLI, resume and bad input."""

import json
import signal
import subprocess
import sys
import time

import pytest

from tests.conftest import REPO, load_record, run_cli


def test_train_base_record_and_artifact(tiny_base):
    rec = load_record(tiny_base)
    assert rec["mode"] == "base" and rec["task"] == "pick-place-v3" and rec["seed"] == 3
    assert rec["timesteps"] >= 512 and rec["status"] in ("budget_exhausted", "solved")
    assert rec["eval_curve"] and rec["eval_curve"][0]["timesteps"] == 0
    assert rec["env_steps_per_second"] > 0 and rec["wall_seconds"] > 0
    assert rec["artifacts"]["base.safetensors"].startswith("sha256:")
    assert not any(p.suffix in (".zip", ".pkl") for p in tiny_base.rglob("*"))  # no pickle anywhere


def test_finetune_lora_outputs(tiny_adapter, tiny_base):
    rec = load_record(tiny_adapter)
    assert rec["mode"] == "lora" and rec["r"] == 4 and "rank" not in rec
    assert rec["lora_config"]["r"] == 4 and rec["config"]["lora_config"] == rec["lora_config"]
    assert rec["base_digest"] == load_record(tiny_base)["artifacts"]["base.safetensors"]
    assert set(rec["artifacts"]) == {"adapter.safetensors", "adapter.actor.safetensors"}
    fe = rec["final_eval"]
    assert 0.0 <= fe["wilson95"][0] <= fe["success_rate"] <= fe["wilson95"][1] <= 1.0


def test_eval_cli_prints_wilson(tiny_adapter, tiny_base):
    p = run_cli(
        "eval",
        "--policy",
        str(tiny_adapter / "adapter.actor.safetensors"),
        "--base",
        str(tiny_base / "base.safetensors"),
        "--task",
        "drawer-open-v3",
        "--episodes",
        "2",
        "--json",
    )
    out = json.loads(p.stdout)
    assert out["episodes"] == 2 and len(out["wilson95"]) == 2 and len(out["success_vector"]) == 2
    p = run_cli("eval", "--policy", str(tiny_base / "base.safetensors"), "--task", "pick-place-v3", "--episodes", "1")
    assert "95% Wilson" in p.stdout


def test_full_finetune_writes_base_format(tiny_base, tiny_hp, tmp_path):
    out = tmp_path / "full"
    run_cli(
        "finetune",
        "--base",
        str(tiny_base / "base.safetensors"),
        "--task",
        "window-open-v3",
        "--mode",
        "full",
        "--rollout",
        "sb3",
        "--max-timesteps",
        "512",
        "--eval-every",
        "512",
        "--eval-episodes",
        "1",
        "--hyperparams",
        str(tiny_hp),
        "--out",
        str(out),
    )
    rec = load_record(out)
    assert rec["config"]["rollout"] == "sb3"  # SB3's own collect_rollouts, chosen on the command line
    assert "policy.safetensors" in rec["artifacts"]
    from policylib.files.artifacts import load_base

    b = load_base(out / "policy.safetensors")
    assert b.meta["parent_base_digest"] == rec["base_digest"] and b.meta["task"] == "window-open-v3"


def test_screened_evals_and_a_full_final_eval(tiny_hp, tmp_path):
    out = tmp_path / "scratch"
    run_cli(
        "finetune",
        "--task",
        "drawer-open-v3",
        "--mode",
        "scratch",
        "--max-timesteps",
        "512",
        "--eval-every",
        "512",
        "--eval-episodes",
        "11",
        "--hyperparams",
        str(tiny_hp),
        "--out",
        str(out),
    )
    rec = load_record(out)
    first, final = rec["eval_curve"][0], rec["final_eval"]
    # an untrained policy fails drawer-open: after 10 episodes 98% of 11 is out of reach
    assert first["aborted"] is True and first["episodes"] == 10 and first["successes"] == 0
    assert "aborted" not in final and final["episodes"] == 11  # the last evaluation always runs in full
    assert rec["status"] == "budget_exhausted" and rec["timesteps_to_success"] is None
    assert rec["config"]["eval_screen"] is True


def test_sigint_then_resume(tiny_base, tiny_hp, tmp_path):
    out = tmp_path / "resume"
    args = [
        sys.executable,
        "-m",
        "policylib",
        "finetune",
        "--base",
        str(tiny_base / "base.safetensors"),
        "--task",
        "drawer-open-v3",
        "--mode",
        "lora",
        "--rank",
        "2",
        "--max-timesteps",
        "4096",
        "--eval-every",
        "512",
        "--eval-episodes",
        "1",
        "--hyperparams",
        str(tiny_hp),
        "--out",
        str(out),
    ]
    proc = subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # wait for the first checkpoint after t=0, then interrupt
    deadline = time.time() + 300
    while time.time() < deadline:
        pointer = out / "checkpoints" / "latest.json"
        if pointer.exists() and json.loads(pointer.read_text())["num_timesteps"] >= 512:
            break
        time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 128 + signal.SIGINT, err[-2000:]
    assert f"run the same command with --resume to continue (--out {out})" in err, err[-2000:]
    rec = load_record(out)
    assert rec["status"] == "interrupted" and rec["artifacts"] == {}
    stopped_at = rec["timesteps"]
    assert 512 <= stopped_at < 4096
    # without --resume the run directory is protected
    p = run_cli(*args[3:], check=False)
    assert p.returncode != 0 and "--resume continues it" in p.stderr
    # a fresh machine has only what git carries: drop the full checkpoint, resume from the light one
    import shutil

    assert (out / "resume" / "trainable.safetensors").stat().st_size < 64 * 1024
    shutil.rmtree(out / "checkpoints")
    p = run_cli(*args[3:], "--resume")
    assert "light checkpoint" in p.stderr
    rec = load_record(out)
    assert rec["status"] in ("budget_exhausted", "solved") and rec["sessions"] == 2
    assert rec["timesteps"] >= 4096 or rec["status"] == "solved"
    ts = [c["timesteps"] for c in rec["eval_curve"]]
    assert ts == sorted(ts) and ts[0] == 0
    assert (out / "adapter.safetensors").is_file()
    assert not (out / "resume").exists()  # finished runs keep only artifacts + run.json


def test_one_training_per_run_directory(tiny_base, tiny_hp, tmp_path):
    from policylib.train.rundir import RunDir

    out = tmp_path / "locked"
    args = [
        "finetune",
        "--base",
        str(tiny_base / "base.safetensors"),
        "--task",
        "drawer-open-v3",
        "--mode",
        "lora",
        "--rank",
        "2",
        "--max-timesteps",
        "1000000",
        "--eval-every",
        "512",
        "--eval-episodes",
        "1",
        "--hyperparams",
        str(tiny_hp),
        "--out",
        str(out),
    ]
    proc = subprocess.Popen(
        [sys.executable, "-m", "policylib", *args], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        deadline = time.time() + 300
        while time.time() < deadline and not (out / "checkpoints" / "latest.json").exists():
            time.sleep(0.5)
        assert RunDir(out).is_busy()
        p = run_cli(*args, "--resume", check=False)  # a second trainer on the same directory
        assert p.returncode != 0 and f"in use by another training (pid {proc.pid})" in p.stderr
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=300)
    assert proc.returncode == 128 + signal.SIGTERM, err[-2000:]
    assert not RunDir(out).is_busy() and load_record(out)["status"] == "interrupted"


def test_resume_without_checkpoint(tmp_path, tiny_hp):
    p = run_cli(
        "train-base",
        "--timesteps",
        "512",
        "--out",
        str(tmp_path / "none"),
        "--resume",
        "--hyperparams",
        str(tiny_hp),
        check=False,
    )
    assert p.returncode == 2 and "nothing to resume" in p.stderr


@pytest.mark.parametrize(
    "args,msg",
    [
        (
            ["train-base", "--task", "pick-place-v9", "--timesteps", "10", "--out", "X"],
            "unknown task 'pick-place-v9': not a Meta-World v3 task; did you mean pick-place-v3",
        ),
        (
            ["finetune", "--base", "B", "--task", "drawer-open-v3", "--mode", "lora", "--rank", "0", "--out", "X"],
            "LoRA r must be a positive integer",
        ),
        (
            ["finetune", "--base", "B", "--task", "drawer-open-v3", "--mode", "lora", "--out", "X"],
            "--mode lora needs --rank",
        ),
        (["finetune", "--base", "B", "--task", "drawer-open-v3", "--mode", "half", "--out", "X"], "--mode must be"),
        (
            ["finetune", "--base", "B", "--task", "drawer-open-v3", "--mode", "full", "--rollout", "jax", "--out", "X"],
            "rollout backend must be one of numpy, sb3, got 'jax'",
        ),
        (
            ["finetune", "--base", "/nope.safetensors", "--task", "drawer-open-v3", "--mode", "full", "--out", "X"],
            "not found",
        ),
        (["finetune", "--task", "drawer-open-v3", "--mode", "full", "--out", "X"], "needs a base policy"),
        (
            [
                "finetune",
                "--base",
                "B",
                "--task",
                "drawer-open-v3",
                "--mode",
                "lora",
                "--rank",
                "2",
                "--target",
                "foo",
                "--out",
                "X",
            ],
            "invalid LoRA target_modules ['foo']",
        ),
        (["eval", "--policy", "P", "--task", "nope-v3"], "unknown task"),
        (["train-base", "--timesteps", "0", "--out", "X"], "timesteps must be > 0"),
        (
            ["train-base", "--timesteps", "10", "--out", "X", "--log-format", "csv,xml"],
            "unknown log format(s) xml; expected some of stdout, csv, tensorboard, json, log",
        ),
    ],
)
def test_cli_bad_input(args, msg, tmp_path):
    args = [a if a != "X" else str(tmp_path / "x") for a in args]
    p = run_cli(*args, check=False)
    assert p.returncode == 2, p.stderr
    assert msg in p.stderr
    assert "Traceback" not in p.stderr
    assert p.stderr.strip().count("\n") == 0  # one clear line


def test_bad_hyperparams_yaml(tmp_path):
    y = tmp_path / "bad.yml"
    y.write_text("default:\n  n_steps: -5\n")
    p = run_cli("train-base", "--timesteps", "10", "--out", str(tmp_path / "o"), "--hyperparams", str(y), check=False)
    assert p.returncode == 2 and "n_steps" in p.stderr
    y.write_text("default:\n  learning_rate: !!python/object/apply:os.system ['true']\n")
    p = run_cli("train-base", "--timesteps", "10", "--out", str(tmp_path / "o"), "--hyperparams", str(y), check=False)
    assert p.returncode == 2 and "cannot read hyperparameters" in p.stderr
    y.write_text("default:\n  n_stepz: 5\n")
    p = run_cli("train-base", "--timesteps", "10", "--out", str(tmp_path / "o"), "--hyperparams", str(y), check=False)
    assert p.returncode == 2 and "n_stepz" in p.stderr


def test_finetune_publish_to_a_running_robot(tiny_base, tiny_hp, tmp_path):
    from adapters_store import Store
    from policylib.serve import zconfig
    from tests.service_helpers import client_for, start_server, stop_server

    store_dir = tmp_path / "robot-store"
    Store(store_dir).add_base(tiny_base / "base.safetensors")
    ep = zconfig.tcp_endpoint(zconfig.free_port())
    proc = start_server(store_dir, ep, "pub")
    zconf = tmp_path / "zenoh.json5"  # the endpoint comes from the file (its mode is kept: no --zenoh-mode)
    zconf.write_text(f'{{mode: "peer", connect: {{endpoints: ["{ep}"]}}}}')
    try:
        with client_for(ep, "pub") as c:
            c.wait_ready(timeout=60)
        p = run_cli(
            "finetune",
            "--base",
            str(tiny_base / "base.safetensors"),
            "--task",
            "reach-v3",
            "--mode",
            "lora",
            "--rank",
            "2",
            "--max-timesteps",
            "512",
            "--eval-every",
            "512",
            "--eval-episodes",
            "1",
            "--hyperparams",
            str(tiny_hp),
            "--out",
            str(tmp_path / "pub"),
            "--publish",
            "--force",  # a 512-step adapter is below the bar: publish it anyway
            "--robot",
            "pub",
            "--zenoh-config",
            str(zconf),
            "--publish-timeout",
            "30",
        )
        line = [ln for ln in p.stdout.splitlines() if ln.startswith("published")][0]
        digest = line.split(" -> ")[1].split()[0]
        assert digest == load_record(tmp_path / "pub")["artifacts"]["adapter.actor.safetensors"]
        with client_for(ep, "pub") as c:
            assert c.select("reach-v3").adapter == digest
    finally:
        stop_server(proc)
    p = run_cli(
        "finetune",
        "--base",
        "B",
        "--task",
        "reach-v3",
        "--mode",
        "full",
        "--out",
        str(tmp_path / "x"),
        "--publish",
        check=False,
    )
    assert p.returncode == 2 and "--publish pushes a LoRA adapter" in p.stderr
    for args, msg in (
        (["--zenoh-mode", "mesh"], "--zenoh-mode must be peer or client, got 'mesh'"),
        (["--zenoh-config", str(tmp_path / "nope.json5")], "nope.json5: no such file"),
    ):
        p = run_cli(
            "finetune",
            "--base",
            "B",
            "--task",
            "reach-v3",
            "--mode",
            "lora",
            "--rank",
            "2",
            "--out",
            str(tmp_path / "y"),
            "--publish",
            *args,
            check=False,
        )
        assert p.returncode == 2 and msg in p.stderr, p.stderr
        assert not (tmp_path / "y").exists()  # refused before any training


def test_no_early_stop_still_evaluates(tiny_hp, tmp_path):
    out = tmp_path / "no-stop"
    run_cli(
        "finetune",
        "--task",
        "reach-v3",
        "--mode",
        "scratch",
        "--max-timesteps",
        "512",
        "--eval-every",
        "512",
        "--eval-episodes",
        "1",
        "--no-early-stop",
        "--hyperparams",
        str(tiny_hp),
        "--out",
        str(out),
    )
    rec = load_record(out)
    assert [p["timesteps"] for p in rec["eval_curve"]] == [0, rec["timesteps"]]  # the curve is recorded
    assert rec["config"]["early_stop"] is False and rec["lora_config"] is None and rec["r"] is None


def test_log_formats_write_the_evaluation_into_sb3s_csv(tiny_hp, tmp_path):
    import csv

    out = tmp_path / "logged"
    args = ["finetune", "--task", "reach-v3", "--mode", "scratch", "--max-timesteps", "512", "--eval-every", "512"]
    p = run_cli(
        *args, "--eval-episodes", "2", "--hyperparams", str(tiny_hp), "--out", str(out), "--log-format", "csv", "-v"
    )
    rows = list(csv.DictReader((out / "logs" / "progress.csv").open()))
    evals = [r for r in rows if r.get("eval/success")]
    assert len(evals) == 2  # at step 0 and the final evaluation
    for r in evals:
        assert float(r["eval/success_lo"]) <= float(r["eval/success"]) <= float(r["eval/success_hi"])
        assert r["eval/episodes"] == "2"
    assert any(r.get("time/total_timesteps") == "512" for r in rows) and any(r.get("train/loss") for r in rows)
    assert "| time/" in p.stdout and "| eval/" in p.stdout and "success_lo" in p.stdout  # -v: the table
    assert load_record(out)["config"]["log_formats"] == ["stdout", "csv"]


def test_run_dir_states(tmp_path):
    from policylib.train.rundir import RunDir

    run = RunDir(tmp_path / "r")
    assert not run.is_resumable() and not run.is_finished() and not run.is_busy() and run.read_record() is None
    run.light.mkdir(parents=True)
    (run.light / "state.json").write_text("{}")
    assert run.is_resumable() and run.has_light_checkpoint() and not run.has_full_checkpoint()
    run.record.write_text('{"status": "interrupted"}')
    assert not run.is_finished()
    run.record.write_text('{"status": "budget_exhausted"}')
    assert run.is_finished()
    run.record.write_text("{not json")
    assert run.read_record() is None
    with run.lock():
        assert run.is_busy()
    assert not run.is_busy()
