"""A user's own SB3 policy, end to end through the CLI: import-base, finetune --env, add-adapter,
serve, and the served actions against SB3's own ``predict`` of the exported model.

The environment is MountainCarContinuous-v0 (2 observations, 1 action), which nothing else in
policylib names; the budgets are tiny (the point is the path, not the policy).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from policylib.errors import AdapterError
from policylib.serve import zconfig
from tests.conftest import run_cli

sys.path.insert(0, str(Path(__file__).resolve().parent))
from service_helpers import client_for, start_server, stop_server  # noqa: E402

ENV = "MountainCarContinuous-v0"
HP = """default:
  n_envs: 2
  n_steps: 64
  batch_size: 64
  n_epochs: 1
  learning_rate: 1.0e-3
"""


def _sb3_model(tmp_path: Path, env_id: str = ENV, **ppo) -> tuple[Path, Path]:
    """A user's SB3 PPO zip and VecNormalize pickle (a 16 x 16 MLP, one short rollout)."""
    import gymnasium as gym
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    venv = VecNormalize(make_vec_env(lambda: gym.make(env_id), n_envs=2, seed=0))
    kw = dict(n_steps=64, batch_size=64, n_epochs=1, policy_kwargs=dict(net_arch=[16, 16]), device="cpu", seed=0)
    kw.update(ppo)
    model = PPO("MlpPolicy", venv, **kw)
    model.learn(128)
    model.save(tmp_path / "model.zip")
    venv.save(tmp_path / "vecnormalize.pkl")
    return tmp_path / "model.zip", tmp_path / "vecnormalize.pkl"


def test_import_refuses_what_it_cannot_serve(tmp_path):
    from policylib.files.sb3 import import_sb3

    zip_path, _ = _sb3_model(tmp_path, "CartPole-v1")
    with pytest.raises(AdapterError, match="only flat Box action spaces can be imported"):
        import_sb3(zip_path, tmp_path / "b.safetensors")
    zip_path, _ = _sb3_model(tmp_path, use_sde=True)
    with pytest.raises(AdapterError, match="gSDE policies"):
        import_sb3(zip_path, tmp_path / "b.safetensors")


@pytest.mark.slow
def test_own_policy_from_sb3_zip_to_served_adapter(tmp_path):
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    zip_path, vn_path = _sb3_model(tmp_path)
    base = tmp_path / "base.safetensors"
    run_cli("import-base", str(zip_path), "--vecnormalize", str(vn_path), "--out", str(base))
    (tmp_path / "hp.yml").write_text(HP)
    run = tmp_path / "run"
    args = ["--env", ENV, "--env-kwargs", "goal_velocity=0.0", "--success-return", "50"]
    run_cli(
        "finetune", "--base", str(base), "--task", "car-hill", *args, "--rank", "2", "--max-timesteps", "128",
        "--eval-every", "128", "--eval-episodes", "1", "--hyperparams", str(tmp_path / "hp.yml"), "--out", str(run),
    )  # fmt: skip
    rec = json.loads((run / "run.json").read_text())
    assert rec["config"]["env"]["id"] == ENV and rec["final_eval"]["episodes"] == 1
    adapter = run / "adapter.actor.safetensors"
    ev = run_cli("eval", "--policy", str(adapter), "--base", str(base), "--task", "car-hill", *args,
                 "--episodes", "1", "--json")  # fmt: skip
    assert json.loads(ev.stdout)["episodes"] == 1
    bad = run_cli("finetune", "--base", str(base), "--task", "x", "--env", "CartPole-v1", "--rank", "2",
                  "--out", str(tmp_path / "r2"), check=False)  # fmt: skip
    assert bad.returncode == 2 and "the action space must be a flat Box" in bad.stderr
    store = tmp_path / "store"
    run_cli("add-adapter", str(adapter), "--task", "car-hill", "--store", str(store), "--base", str(base))
    exported = run_cli("export", "--base", str(base), "--adapter", str(adapter), "--out", str(tmp_path / "x.zip"))
    model_zip, vn_pkl = exported.stdout.split()
    model = PPO.load(model_zip, device="cpu")
    vn = VecNormalize.load(vn_pkl, model.get_env() or _dummy())
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    proc = start_server(store, endpoint, "p31car", "--task", "car-hill", log=tmp_path / "serve.log")
    try:
        with client_for(endpoint, "p31car", timeout=20.0) as client:
            st = client.wait_ready(timeout=90)
            assert (st.obs_dim, st.act_dim, st.family, st.active_task) == (2, 1, "open", "car-hill")
            obs = np.random.default_rng(1).uniform([-1.2, -0.07], [0.6, 0.07], (16, 2)).astype(np.float32)
            got = np.stack([client.act(o, task="car-hill").action for o in obs])
    finally:
        stop_server(proc)
    want = np.stack([model.predict(vn.normalize_obs(o), deterministic=True)[0] for o in obs])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def _dummy():
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv

    return DummyVecEnv([lambda: gym.make(ENV)])
