"""``policylib sweep`` on real, local Ray with tiny budgets: plans, a 2-run sweep, skips,
a run killed mid-run (its training, and its Ray worker) that resumes from its checkpoint,
busy run directories, the dry-run estimate, and bad plans refused before anything starts.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import psutil
import pytest

from policylib.errors import ConfigError
from policylib.sweep.driver import run_sweep
from policylib.sweep.plan import load_plan
from tests.conftest import REPO, load_record, run_cli

DIGEST = "sha256:83fea7cda2668779b41006051292d29c4b3e474e8b1fdc82f5d72280dc2c990d"


def write_plan(
    path: Path, base: Path | str | None, hp: Path | None, body: str, budget: int = 512, eval_every: int = 512
) -> Path:
    """A plan file with tiny defaults (with the tiny hyperparameters: rollouts of 512 steps; 1-episode evaluations)."""
    head = [] if base is None else [f"base: {base}"]
    head += ["defaults:", f"  max_timesteps: {budget}", f"  eval_every: {eval_every}", "  eval_episodes: 1"]
    if hp is not None:
        head.append(f"  hyperparams: {hp}")
    path.write_text("\n".join(head) + "\n" + body)
    return path


def sweep_cli(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    """``policylib sweep ARGS`` in a subprocess (the command function itself if no app mounts it)."""
    from policylib.cli.app import app

    if any(c.name == "sweep" for c in app.registered_commands):
        return run_cli("sweep", *args, check=check)
    code = "import typer; from policylib.cli.sweep import sweep_cmd; a = typer.Typer(); a.command()(sweep_cmd); a()"
    env = dict(os.environ, PYTHONWARNINGS="ignore", COLUMNS="200")
    p = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=REPO, env=env)
    if check and p.returncode != 0:
        raise AssertionError(f"policylib sweep {' '.join(args)} failed ({p.returncode}):\n{p.stderr[-3000:]}")
    return p


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory, tiny_base, tiny_hp):
    """A plan of two tiny runs (a LoRA fine-tune and PPO from scratch), swept once on local Ray."""
    d = tmp_path_factory.mktemp("sweep")
    body = "runs:\n  - {task: drawer-open-v3, mode: lora, rank: 2, seed: 0}\n  - {task: reach-v3, mode: scratch, seed: 1}\n"
    plan_path = write_plan(d / "plan.yaml", tiny_base / "base.safetensors", tiny_hp, body)
    runs = d / "runs"
    plan = load_plan(plan_path, runs)
    result = run_sweep(plan, num_cpus=2, refresh=0.5)
    return plan_path, runs, plan, result


def test_plan_expands_grids_seed_by_seed(tmp_path, tiny_hp):
    body = (
        "grid:\n  tasks: [hammer-v3, drawer-open-v3]\n  modes: [full, scratch, lora]\n  ranks: [1, 8]\n"
        "  seeds: [0-1, 5]\nruns:\n  - {task: hammer-v3, mode: lora, r: 2, seed: 0, max_timesteps: 4096, cpus: 2}\n"
    )
    plan = load_plan(write_plan(tmp_path / "p.yaml", DIGEST, tiny_hp, body), tmp_path / "runs")
    names = [r.name for r in plan.runs]
    assert len(names) == 2 * 4 * 3 + 1
    assert names[:8] == [
        f"{c}/{t}-s0" for t in ("hammer-v3", "drawer-open-v3") for c in ("full", "scratch", "lora1", "lora8")
    ]
    assert names[-1] == "lora2/hammer-v3-s0" and {n.rsplit("-s", 1)[1] for n in names} == {"0", "1", "5"}
    last = plan.runs[-1]
    assert (
        last.max_timesteps == 4096 and last.cpus == 2 and last.out == (tmp_path / "runs/lora2/hammer-v3-s0").resolve()
    )
    assert last.base.name == DIGEST.split(":")[1][2:] and last.hyperparams == tiny_hp.resolve()
    scratch = next(r for r in plan.runs if r.mode == "scratch")
    assert scratch.base is None and "--base" not in scratch.command("python", resume=False)
    cmd = last.command("python", resume=True)
    assert (
        cmd[-1] == "--resume" and cmd[cmd.index("--rank") + 1] == "2" and cmd[cmd.index("--eval-episodes") + 1] == "1"
    )
    for f in ("runs/plan.yaml", "runs/plans/paper-full.yaml"):  # the shipped plans are valid
        assert load_plan(REPO / f, tmp_path / "runs").runs
    assert len(load_plan(REPO / "runs/plans/paper-full.yaml", tmp_path / "runs").runs) == 3600


@pytest.mark.parametrize(
    "base,body,msg",
    [
        (
            DIGEST,
            "runs:\n  - {task: drawer-opn-v3, mode: lora, r: 8, seed: 0}\n",
            r"runs\[0\]: unknown task 'drawer-opn-v3'; did you mean 'drawer-open-v3'",
        ),
        (
            DIGEST,
            "runs:\n  - {task: hammer-v3, mode: lora, rank: 0, seed: 0}\n",
            r"runs\[0\]: hammer-v3: LoRA r must be a positive integer, got 0",
        ),
        (DIGEST, "runs:\n  - {task: hammer-v3, mode: lora, seed: 0}\n", r"hammer-v3 mode lora needs r"),
        (DIGEST, "grid: {tasks: [hammer-v3], modes: [lora], seeds: [0]}\n", r"grid\[0\]: mode lora needs r"),
        (DIGEST, "runs:\n  - {task: hammer-v3, mode: full, r: 4, seed: 0}\n", r"r applies to mode lora only"),
        (
            "nope/base.safetensors",
            "runs:\n  - {task: hammer-v3, mode: full, seed: 0}\n",
            r"base file .*nope/base.safetensors not found",
        ),
        (
            "sha256:" + "0" * 64,
            "runs:\n  - {task: hammer-v3, mode: full, seed: 0}\n",
            r"is not in the shipped library's store",
        ),
        (None, "runs:\n  - {task: hammer-v3, mode: full, seed: 0}\n", r"lora and full runs need a `base:`"),
        (
            DIGEST,
            "grid: {tasks: [hammer-v3], modes: [full], seeds: [0-1]}\nruns:\n  - {task: hammer-v3, mode: full, seed: 1}\n",
            r"runs\[0\]: run full/hammer-v3-s1 is listed twice \(also in grid\[0\]\)",
        ),
        (
            DIGEST,
            "grid: {tasks: [hammer-v3], modes: [full], seeds: [3-1]}\n",
            r"grid\.0\.seeds: .*a range A-B with A <= B",
        ),
        (
            DIGEST,
            "runs:\n  - {task: hammer-v3, mode: half, seed: 0}\n",
            r"runs\.0\.mode: Input should be 'lora', 'full' or 'scratch'",
        ),
        (
            DIGEST,
            "runs:\n  - {task: hammer-v3, mode: full, seed: 0, budget: 5}\n",
            r"runs\.0\.budget: Extra inputs are not permitted",
        ),
        (DIGEST, "", r"lists no runs"),
    ],
)
def test_bad_plan_is_refused_before_anything_starts(tmp_path, base, body, msg):
    plan = write_plan(tmp_path / "bad.yaml", base, None, body)
    with pytest.raises(ConfigError, match=msg):
        load_plan(plan, tmp_path / "runs")
    assert not (tmp_path / "runs").exists()


def test_bad_plan_cli_is_one_error_line(tmp_path):
    plan = write_plan(tmp_path / "bad.yaml", DIGEST, None, "runs:\n  - {task: hammer-v3, mode: lora, r: 0, seed: 0}\n")
    p = sweep_cli(str(plan), "--runs", str(tmp_path / "runs"), check=False)
    assert (
        p.returncode == 2 and p.stderr.strip() == "error: runs[0]: hammer-v3: LoRA r must be a positive integer, got 0"
    )
    assert not (tmp_path / "runs").exists()
    p = sweep_cli(str(tmp_path / "none.yaml"), check=False)
    assert p.returncode == 2 and "none.yaml not found" in p.stderr
    p = sweep_cli(str(plan), "--max-parallel", "0", check=False)
    assert p.returncode == 2 and "--max-parallel must be > 0" in p.stderr


def test_two_run_plan_finishes_with_both_records(two_runs, tiny_adapter):
    _, runs, plan, result = two_runs
    assert [v.state for v in result.views] == ["finished", "finished"], [v.detail for v in result.views]
    shape = set(load_record(tiny_adapter))
    for run in plan.runs:
        rec = load_record(run.out)
        assert rec["status"] in ("solved", "budget_exhausted") and set(rec) == shape
        assert (rec["task"], rec["mode"], rec["seed"]) == (run.task, run.mode, run.seed)
        assert rec["timesteps"] >= 512 or rec["status"] == "solved"
        assert rec["sessions"] == 1 and rec["config"]["eval_episodes"] == 1
        assert (run.out / "train.log").read_text().count("# sweep attempt") == 1
    assert set(load_record(runs / "lora2/drawer-open-v3-s0")["artifacts"]) == {
        "adapter.safetensors",
        "adapter.actor.safetensors",
    }
    assert set(load_record(runs / "scratch/reach-v3-s1")["artifacts"]) == {"base.safetensors"}
    assert result.summary().startswith("2 runs: 2 finished")


def test_rerun_skips_finished_runs(two_runs):
    import ray

    _, _, plan, _ = two_runs
    mtimes = [(r.out / "run.json").stat().st_mtime_ns for r in plan.runs]
    seen = []
    result = run_sweep(plan, num_cpus=2, refresh=0.5, on_update=lambda views: seen.append(ray.is_initialized()))
    assert [v.state for v in result.views] == ["skipped", "skipped"]
    assert seen == [False]  # nothing to run: Ray never started
    assert [(r.out / "run.json").stat().st_mtime_ns for r in plan.runs] == mtimes
    assert result.views[0].progress.steps == load_record(plan.runs[0].out)["timesteps"]


def test_dry_run_prints_runs_and_cpu_hours(two_runs, tmp_path):
    plan_path, runs, _, _ = two_runs
    p = sweep_cli(str(plan_path), "--runs", str(runs), "--dry-run")
    assert (
        "lora2/drawer-open-v3-s0" in p.stdout and "skipped" in p.stdout and "2 runs in the plan, 0 to train" in p.stdout
    )
    more = plan_path.read_text() + "  - {task: hammer-v3, mode: full, seed: 0}\n"
    bigger = tmp_path / "more.yaml"
    bigger.write_text(more)
    p = sweep_cli(str(bigger), "--runs", str(runs), "--dry-run", "--num-cpus", "2")
    assert "full/hammer-v3-s0" in p.stdout and "new" in p.stdout and "3 runs in the plan, 1 to train" in p.stdout
    assert "full: " in p.stdout and "no record of this mode: median of all 2 records" in p.stdout
    assert "CPU-hours: " in p.stdout and "on 2 CPUs" in p.stdout
    assert not (runs / "full").exists()  # a dry run starts nothing


def test_busy_run_is_reported_and_not_started(tmp_path, tiny_base, tiny_hp):
    from policylib.train.rundir import RunDir

    plan_path = write_plan(
        tmp_path / "p.yaml",
        tiny_base / "base.safetensors",
        tiny_hp,
        "runs:\n  - {task: hammer-v3, mode: lora, r: 1, seed: 0}\n",
    )
    plan = load_plan(plan_path, tmp_path / "runs")
    with RunDir(plan.runs[0].out).lock():  # another driver's training holds the directory
        result = run_sweep(plan, num_cpus=1)
    assert result.views[0].state == "busy" and "held by another training" in result.views[0].detail
    assert not (plan.runs[0].out / "run.json").exists() and not (plan.runs[0].out / "train.log").exists()


def _training_pid(out: Path) -> int | None:
    """The pid of the training that holds ``out`` (its lock file names it), if it is one of ours."""
    try:
        pid = int((out / ".lock").read_text().strip())
        cmd = psutil.Process(pid).cmdline()
    except (OSError, ValueError, psutil.Error):
        return None
    return pid if "finetune" in cmd and str(out) in cmd else None


def test_killed_run_resumes_from_its_checkpoint(tmp_path, tiny_base, tiny_hp, tiny_adapter):
    """SIGKILL the training of one run and the Ray worker of the other, mid-run: Ray retries
    both, each resumes from its checkpoint and ends with a complete record."""
    body = "runs:\n  - {task: hammer-v3, mode: lora, r: 2, seed: 0}\n  - {task: basketball-v3, mode: full, seed: 0}\n"
    plan = load_plan(
        write_plan(tmp_path / "p.yaml", tiny_base / "base.safetensors", tiny_hp, body, budget=3072, eval_every=1024),
        tmp_path / "runs",
    )
    lora, full = plan.runs
    killed: dict[str, int] = {}

    def kill_mid_run(views) -> None:
        for v in views:
            name = v.run.name
            if name in killed or v.state != "running" or (v.progress.steps or 0) < 1024:
                continue
            pid = _training_pid(v.run.out)
            if pid is None:
                continue
            victim = psutil.Process(pid) if v.run is lora else psutil.Process(pid).parent()
            assert v.run is lora or "ray" in " ".join(victim.cmdline()).lower(), victim.cmdline()
            killed[name] = v.progress.steps
            victim.send_signal(signal.SIGKILL)

    result = run_sweep(plan, num_cpus=2, refresh=0.5, on_update=kill_mid_run)
    assert set(killed) == {lora.name, full.name}, "a run finished before it could be killed"
    assert [v.state for v in result.views] == ["finished", "finished"], [v.detail for v in result.views]
    shape = set(load_record(tiny_adapter))
    for run in (lora, full):
        rec = load_record(run.out)
        assert set(rec) == shape and rec["status"] in ("solved", "budget_exhausted") and rec["artifacts"]
        assert rec["sessions"] >= 2  # resumed: a run restarted from zero would count one session
        ts = [c["timesteps"] for c in rec["eval_curve"]]
        assert ts[0] == 0 and ts == sorted(set(ts)) and any(t >= killed[run.name] for t in ts)
        assert rec["timesteps"] >= 3072 or rec["status"] == "solved"
        attempts = [ln for ln in (run.out / "train.log").read_text().splitlines() if ln.startswith("# sweep attempt")]
        assert len(attempts) >= 2 and "--resume" not in attempts[0] and attempts[-1].endswith("--resume")
    assert json.loads((full.out / "run.json").read_text())["artifacts"].keys() == {"policy.safetensors"}


def test_progress_lines_for_a_log_file(two_runs, caplog):
    """Output that is not a terminal: a line when a run starts, a report per period, the summary."""
    from policylib.cli.sweep import ProgressLines
    from policylib.sweep.driver import RunView
    from policylib.sweep.progress import Progress

    _, _, plan, _ = two_runs
    now = [0.0]
    lines = ProgressLines(every=100.0, clock=lambda: now[0])
    a, b = RunView(plan.runs[0]), RunView(plan.runs[1])

    def logged(views) -> list[str]:
        caplog.clear()
        with caplog.at_level("INFO", logger="policylib.cli.sweep"):
            lines(views)
        return [r.getMessage() for r in caplog.records]

    assert logged([a, b]) == ["2 runs: 2 queued"]  # the first call reports
    a.state, a.progress, a.fps = "running", Progress(steps=4096, success=0.2, sessions=2), 1234.4
    now[0] = 10.0
    assert logged([a, b]) == [
        "lora2/drawer-open-v3-s0 running: 4,096 steps, 1,234 env-steps/s, success 20%, 2 training sessions"
    ]
    assert logged([a, b]) == []  # still running, within the period: nothing new
    b.state = "running"
    now[0] = 100.0  # the period is over: every running run, then the summary
    assert logged([a, b]) == [
        "lora2/drawer-open-v3-s0 running: 4,096 steps, 1,234 env-steps/s, success 20%, 2 training sessions",
        "scratch/reach-v3-s1 running: starting",
        "2 runs: 2 running",
    ]
    a.state, a.progress = "finished", Progress(steps=8192, status="solved")
    now[0] = 150.0
    assert logged([a, b]) == []  # the driver logs a run's end
    a.state = "running"  # a retried run that starts again is announced again
    assert logged([a, b]) == ["lora2/drawer-open-v3-s0 running: 8,192 steps, 1,234 env-steps/s"]
    a.state, a.progress = "running", Progress(steps=8192, sessions=1)
    b.state = "finished"
    now[0] = 300.0
    assert logged([a, b])[0] == "lora2/drawer-open-v3-s0 running: 8,192 steps, 1,234 env-steps/s, 1 training session"


def test_cli_to_a_pipe_prints_the_final_table(two_runs):
    """``policylib sweep`` with its output captured (no terminal): the final table and the summary."""
    plan_path, runs, _, _ = two_runs
    p = sweep_cli(str(plan_path), "--runs", str(runs))
    assert "2 runs: 2 queued" not in p.stdout  # finished runs are skipped before Ray starts
    assert (
        f"sweep {plan_path}" in p.stdout and "lora2/drawer-open-v3-s0" in p.stdout and "scratch/reach-v3-s1" in p.stdout
    )
    assert p.stdout.rstrip().endswith("2 runs: 2 skipped")


def test_fps_is_measured_between_checkpoints_of_the_current_attempt(tmp_path, tiny_hp):
    """A resumed run's starting checkpoint is older than the attempt: it is not a measuring point."""
    import time

    from policylib.sweep.driver import RunView
    from policylib.train.rundir import LIGHT_STATE, RunDir

    body = "runs:\n  - {task: drawer-open-v3, mode: lora, rank: 2, seed: 0}\n"
    plan = load_plan(write_plan(tmp_path / "p.yaml", DIGEST, tiny_hp, body), tmp_path / "runs")
    light = RunDir(plan.runs[0].out).light
    light.mkdir(parents=True)

    def checkpoint(steps: int, mtime: float, sessions: int = 3) -> None:
        (light / LIGHT_STATE).write_text(json.dumps({"num_timesteps": steps, "run": {"sessions": sessions}}))
        os.utime(light / LIGHT_STATE, (mtime, mtime))

    now = time.time()
    checkpoint(958_464, now - 3600.0, sessions=2)  # written when the run was stopped, an hour ago
    view = RunView(plan.runs[0])
    view.refresh(running=True)
    assert view.state == "running" and view.progress.steps == 958_464 and view.fps is None
    assert view.progress.sessions == 3  # the attempt resuming from it is the third training session
    checkpoint(966_656, now + 10.0)  # the attempt's first checkpoint: the first measuring point
    view.refresh(running=True)
    assert view.fps is None and view.progress.sessions == 3
    checkpoint(974_848, now + 20.0)
    view.refresh(running=True)
    assert view.fps == pytest.approx(8192 / 10.0)
    view.refresh(running=False)  # between two attempts: measuring starts again
    checkpoint(974_848, now - 60.0)  # the next attempt resumes from a checkpoint older than itself
    view.refresh(running=True)
    checkpoint(991_232, now + 30.0)
    view.refresh(running=True)
    assert view.fps == pytest.approx(8192 / 10.0)  # the last figure stays until a new one is measured
    checkpoint(1_015_808, now + 40.0)
    view.refresh(running=True)
    assert view.fps == pytest.approx(24576 / 10.0)


def test_an_attempt_starts_when_its_training_takes_the_lock(tmp_path, tiny_hp):
    """A new run writes its step-0 checkpoint at once, often before the driver first sees it running:
    that checkpoint is the attempt's own (one training session, a measuring point)."""
    import time

    from policylib.sweep.driver import RunView
    from policylib.train.rundir import LIGHT_STATE, RunDir

    body = "runs:\n  - {task: drawer-open-v3, mode: lora, rank: 2, seed: 0}\n"
    plan = load_plan(write_plan(tmp_path / "p.yaml", DIGEST, tiny_hp, body), tmp_path / "runs")
    run = RunDir(plan.runs[0].out)
    assert run.locked_at() is None
    now = time.time()
    with run.lock():
        assert run.is_busy()
        os.utime(run.lock_file, (now - 20.0, now - 20.0))  # the training took the lock 20 s ago ...
        run.light.mkdir(parents=True)
        state = run.light / LIGHT_STATE
        for steps, age in ((0, 19.0), (8192, 9.0)):  # ... and wrote two checkpoints since
            state.write_text(json.dumps({"num_timesteps": steps, "run": {"sessions": 1}}))
            os.utime(state, (now - age, now - age))
            if steps == 0:
                view = RunView(plan.runs[0])
                view.refresh(running=run.is_busy())
                assert view.state == "running" and view.progress.sessions == 1 and view.fps is None
        view.refresh(running=run.is_busy())
    assert view.progress.sessions == 1 and view.fps == pytest.approx(8192 / 10.0)
    assert run.locked_at() == pytest.approx(now - 20.0)
