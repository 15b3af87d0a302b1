"""Meta-World environment factories and task names.

Training envs: ``gym.make("Meta-World/MT1", env_name=task, seed=s)``, which samples one
of the task's 50 goals at every reset. Evaluation envs use ``task_select="pseudorandom"``
so 50 episodes visit each of the 50 goals exactly once, in an order fixed by the seed.
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING, Any

import gymnasium as gym

from policylib.errors import UnknownTaskError
from policylib.train.gymenv import EnvSpec
from policylib.train.hyperparams import PPOHyperparams

if TYPE_CHECKING:  # SB3 (and torch) load when an env is built, not when task names are checked
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize


def list_tasks() -> list[str]:
    """All Meta-World v3 task names (for example ``pick-place-v3``), sorted."""
    import metaworld

    return sorted(metaworld.ALL_V3_ENVIRONMENTS)


def check_task(task: str) -> str:
    """Return ``task`` if Meta-World knows it.

    :raises UnknownTaskError: with the list of valid names.
    """
    valid = list_tasks()
    if task not in valid:
        raise UnknownTaskError(f"unknown task {task!r}; valid tasks: {', '.join(valid)}")
    return task


def make_env(task: str, seed: int, *, evaluation: bool = False, render: dict[str, Any] | None = None) -> gym.Env:
    """One Meta-World MT1 env for ``task``, seeded at construction.

    :param task: Meta-World task name.
    :param seed: seed of the env (goal sequence and simulation).
    :param evaluation: use pseudorandom goal selection (each of the 50 goals once per
        50 resets) instead of a uniformly random goal per reset.
    :param render: rendering arguments of ``gym.make`` (``render_mode``, ``width``, ``height``,
        ``camera_name``; :meth:`policylib.train.video.VideoSpec.render_kwargs`).
    :raises UnknownTaskError: if Meta-World does not know ``task``.
    """
    import metaworld  # noqa: F401  (registers the Meta-World/* ids)

    check_task(task)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        kwargs = {"task_select": "pseudorandom", **(render or {})} if evaluation else dict(render or {})
        env = gym.make("Meta-World/MT1", env_name=task, seed=seed, disable_env_checker=True, **kwargs)
        if evaluation:
            env.get_wrapper_attr("toggle_sample_tasks_on_reset")(True)
    return env


def make_train_vec_env(task: str, n_envs: int, seed: int, env: EnvSpec | None = None) -> DummyVecEnv:
    """``n_envs`` training envs in a ``DummyVecEnv`` (stepped in the trainer's own thread).

    Env ``i`` is seeded with ``seed + i``. Episode statistics come from the
    ``RecordEpisodeStatistics`` wrapper Meta-World already applies (SB3's ``Monitor`` for ``env``).

    :param env: a Gymnasium environment to build instead of Meta-World's ``task``.
    :raises UnknownTaskError: if Meta-World does not know ``task`` (without ``env``).
    """
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    if env is not None:
        return DummyVecEnv([lambda i=i: Monitor(env.make(seed + i)) for i in range(n_envs)])
    check_task(task)
    return DummyVecEnv([lambda i=i: make_env(task, seed + i) for i in range(n_envs)])


def make_vec_normalize(
    task: str, hp: PPOHyperparams, seed: int, *, lean: bool = True, env: EnvSpec | None = None
) -> VecNormalize:
    """The training envs: ``hp.n_envs`` Meta-World envs (or ``env``) under ``VecNormalize`` (obs and reward).

    :param task: Meta-World task name.
    :param hp: the hyperparameters (``n_envs``, normalization settings, ``gamma``).
    :param seed: seed of the first env.
    :param lean: use :class:`~policylib.train.vecnorm.LeanVecNormalize` (SB3's results, fewer
        NumPy calls per step) instead of SB3's ``VecNormalize``.
    :param env: a Gymnasium environment to train on instead of Meta-World's ``task``.
    """
    from stable_baselines3.common.vec_env import VecNormalize

    from policylib.train.vecnorm import LeanVecNormalize

    cls = LeanVecNormalize if lean else VecNormalize
    return cls(
        make_train_vec_env(task, hp.n_envs, seed, env),
        norm_obs=hp.norm_obs,
        norm_reward=hp.norm_reward,
        clip_obs=hp.clip_obs,
        gamma=hp.gamma,
    )
