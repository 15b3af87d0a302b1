"""Train the Pendulum-v1 base of the example library with plain stable-baselines3.

This is what a user of their own policy does before ``policylib import-base``: an SB3
``PPO("MlpPolicy")`` on a Box environment, its ``VecNormalize`` statistics saved beside
the zip. Run (a few minutes on one core)::

    python examples/pendulum/train_base.py --out /tmp/pendulum --timesteps 200000
    policylib import-base /tmp/pendulum/pendulum.zip --vecnormalize /tmp/pendulum/vecnormalize.pkl \
        --family examples/pendulum/family.json --out base.safetensors
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="directory for pendulum.zip and vecnormalize.pkl")
    p.add_argument("--timesteps", type=int, default=200_000)
    p.add_argument("--g", type=float, default=9.81, help="gravity of the base environment")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(1)
    venv = VecNormalize(make_vec_env(lambda: gym.make("Pendulum-v1", g=args.g), n_envs=4, seed=args.seed), gamma=0.9)
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=1024,
        batch_size=256,
        gamma=0.9,
        gae_lambda=0.95,
        n_epochs=10,
        learning_rate=1e-3,
        clip_range=0.2,
        ent_coef=0.0,
        policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64])),
        seed=args.seed,
        device="cpu",
        verbose=1,
    )
    model.learn(args.timesteps)
    args.out.mkdir(parents=True, exist_ok=True)
    model.save(args.out / "pendulum.zip")
    venv.save(args.out / "vecnormalize.pkl")


if __name__ == "__main__":
    main()
