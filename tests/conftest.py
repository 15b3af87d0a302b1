"""Shared fixtures: tiny-but-real PPO settings, a real tiny base trained through the CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _own_port_slice() -> None:
    """Give each pytest-xdist worker (and the processes it starts) its own slice of the ports
    ``zconfig.free_port`` draws from, so two workers never pick the same port before either binds it."""
    from policylib.serve import zconfig

    worker, count = os.environ.get("PYTEST_XDIST_WORKER", ""), os.environ.get("PYTEST_XDIST_WORKER_COUNT", "")
    if not (worker.startswith("gw") and count.isdigit()) or os.environ.get(zconfig.PORT_RANGE_ENV):
        return
    ports, i, n = zconfig.free_port_range(), int(worker[2:]), int(count)
    size = len(ports) // n
    os.environ[zconfig.PORT_RANGE_ENV] = f"{ports[i * size]}-{ports[i * size + size - 1]}"


_own_port_slice()

# Small PPO settings for tests: real Meta-World, real SB3, the paper's 3x400 architecture,
# but 2 envs x 256 steps per rollout so a "training run" takes seconds.
TINY_HP = """
default:
  n_envs: 2
  n_steps: 256
  batch_size: 128
  n_epochs: 2
  learning_rate: 1.0e-4
  vf_coef: 0.4
  clip_range: 0.15
  net_arch: {pi: [400, 400, 400], vf: [400, 400, 400]}
"""


@pytest.fixture(scope="session")
def tiny_hp(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("hp") / "tiny.yml"
    p.write_text(TINY_HP)
    return p


def run_cli(
    *args: str, check: bool = True, timeout: float = 600, env: dict | None = None
) -> subprocess.CompletedProcess:
    """Run ``policylib ARGS`` as a user would, in a subprocess."""
    e = dict(os.environ, PYTHONWARNINGS="ignore", **(env or {}))
    proc = subprocess.run(
        [sys.executable, "-m", "policylib", *args], capture_output=True, text=True, timeout=timeout, env=e, cwd=REPO
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"policylib {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc


@pytest.fixture(scope="session")
def tiny_base(tmp_path_factory, tiny_hp) -> Path:
    """A real base trained through ``policylib train-base`` for one tiny rollout."""
    out = tmp_path_factory.mktemp("base") / "run"
    run_cli(
        "train-base",
        "--task",
        "pick-place-v3",
        "--timesteps",
        "512",
        "--out",
        str(out),
        "--eval-every",
        "512",
        "--eval-episodes",
        "1",
        "--hyperparams",
        str(tiny_hp),
        "--seed",
        "3",
    )
    assert (out / "base.safetensors").is_file()
    return out


@pytest.fixture(scope="session")
def tiny_adapter(tmp_path_factory, tiny_hp, tiny_base) -> Path:
    """A real rank-4 LoRA fine-tune of ``tiny_base`` on drawer-open, through the CLI."""
    out = tmp_path_factory.mktemp("lora") / "run"
    run_cli(
        "finetune",
        "--base",
        str(tiny_base / "base.safetensors"),
        "--task",
        "drawer-open-v3",
        "--mode",
        "lora",
        "--rank",
        "4",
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
    return out


def load_record(run_dir: Path) -> dict:
    return json.loads((Path(run_dir) / "run.json").read_text())
