"""Deterministic evaluation and success accounting.

An evaluation runs a task's evaluation env (each of its 50 goals once per 50 episodes, in
an order fixed by the seed) with a deterministic actor: the policy's mean action after
frozen observation normalization (:func:`make_actor`). An episode succeeds if
``info["success"]`` is 1 at any step. Any other Gymnasium environment (an
:class:`~policylib.train.gymenv.EnvSpec`) is evaluated with its own success rule.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
from stable_baselines3.common.policies import ActorCriticPolicy

from policylib.errors import ConfigError
from policylib.files.artifacts import ObsNorm, plain_state_dict
from policylib.serve.actor import Actor
from policylib.spec import EPISODE_STEPS, EVAL_EPISODES
from policylib.stats import Z95, wilson_interval
from policylib.train.envs import make_env
from policylib.train.gymenv import EnvSpec, SuccessRule
from policylib.train.video import EpisodeVideo, VideoSpec

#: Evaluations end no earlier than this many episodes when screened (``abort_below``).
MIN_SCREEN_EPISODES = 10


@dataclass
class EvalResult:
    """Outcome of an evaluation: one success flag per episode, in episode order."""

    task: str
    seed: int
    successes: list[bool]
    episode_steps: list[int] = field(default_factory=list)
    #: ended before all requested episodes because the success bar was out of reach
    aborted: bool = False
    #: the return of each episode
    episode_returns: list[float] = field(default_factory=list)

    @property
    def mean_return(self) -> float:
        """Mean episode return (0 if none ran)."""
        return float(np.mean(self.episode_returns)) if self.episode_returns else 0.0

    @property
    def episodes(self) -> int:
        """Episodes run."""
        return len(self.successes)

    @property
    def success_rate(self) -> float:
        """Fraction of successful episodes (0 if none ran)."""
        return float(np.mean(self.successes)) if self.successes else 0.0

    def wilson_interval(self, z: float = Z95) -> tuple[float, float]:
        """95% Wilson score interval of the success rate (:func:`policylib.stats.wilson_interval`)."""
        return wilson_interval(sum(self.successes), self.episodes, z)


def make_actor(policy: ActorCriticPolicy, obs_norm: ObsNorm) -> Actor:
    """The deterministic NumPy :class:`~policylib.serve.actor.Actor` of an SB3 policy (LoRA merged).

    :param policy: a plain or LoRA ``ActorCriticPolicy``.
    :param obs_norm: the frozen observation statistics to apply first.
    :return: a callable mapping one raw observation to an action.
    """
    return Actor(
        plain_state_dict(policy),
        obs_norm.mean,
        obs_norm.var,
        obs_norm.clip,
        obs_norm.epsilon,
        policy.action_space.low,
        policy.action_space.high,
        policy.activation_fn.__name__.lower(),
    )


#: Meta-World's success rule: ``info["success"]`` reaches 1 at any step.
METAWORLD_SUCCESS = SuccessRule(("success",))


def _run_episode(
    env: gym.Env, act: Callable[[np.ndarray], np.ndarray], stop_on_success: bool, rule: SuccessRule, max_steps: int
) -> tuple[bool, int, float]:
    """One episode: (success, steps taken, return)."""
    obs, _ = env.reset()
    hit, ret = False, 0.0
    stop_on_success = stop_on_success and not rule.by_return
    for t in range(1, max_steps + 1):
        obs, reward, terminated, truncated, info = env.step(act(obs))
        ret += float(reward)
        hit = hit or rule.step_success(info)
        if (hit and stop_on_success) or terminated or truncated:
            return rule.episode_success(hit, ret), t, ret
    return rule.episode_success(hit, ret), max_steps, ret


def evaluate(
    act: Callable[[np.ndarray], np.ndarray],
    task: str,
    *,
    episodes: int = EVAL_EPISODES,
    seed: int = 1000,
    stop_on_success: bool = True,
    abort_below: float | None = None,
    min_episodes: int = MIN_SCREEN_EPISODES,
    on_episode: Callable[[bool], None] | None = None,
    gym_env: EnvSpec | None = None,
    video: VideoSpec | None = None,
) -> EvalResult:
    """Run ``episodes`` deterministic episodes and record success per episode.

    An episode succeeds if ``info["success"]`` is 1 at any step. Because the outcome is
    then fixed, ``stop_on_success`` ends the episode at its first success (saving
    simulation time) without changing the result.

    :param act: maps one raw (unnormalized) observation to an action; normalization with
        frozen statistics and deterministic action selection are the caller's job
        (see :func:`make_actor`).
    :param task: Meta-World task name.
    :param episodes: episodes to run (50 visit each of the task's goals once).
    :param seed: seeds the evaluation env; the same seed gives the same goal order and,
        on the same machine and software, the same success vector.
    :param stop_on_success: end an episode at its first success.
    :param abort_below: a success bar (e.g. 0.98): once so many episodes have failed that
        the full evaluation can no longer reach it, stop after at least ``min_episodes``
        (``aborted`` is then set and the rate covers the episodes run). Whether the bar is
        reached is decided exactly as by the full evaluation; only the estimate of a rate
        below the bar is coarser (and comes from the first goals of the fixed goal order).
    :param min_episodes: the fewest episodes of an aborted evaluation.
    :param on_episode: called with each episode's success as it ends (a progress bar).
    :param gym_env: a Gymnasium environment to evaluate on instead of Meta-World's ``task``
        (its first reset seeded with ``seed``), with its own success rule.
    :param video: record the first episodes (:class:`~policylib.train.video.EpisodeVideo`;
        Meta-World tasks only); the file is written when the evaluation ends.
    :raises UnknownTaskError: if Meta-World does not know ``task``.
    :raises ConfigError: a video of a ``gym_env``.
    :raises ConfigError: the video's OpenGL back-end cannot render.
    :return: the per-episode outcomes.
    """
    max_failures = episodes if abort_below is None else episodes - math.ceil(abort_below * episodes - 1e-9)
    if video is not None and gym_env is not None:
        raise ConfigError("a video records Meta-World tasks only, not --env environments")
    env = (
        make_env(task, seed, evaluation=True, render=video and video.render_kwargs())
        if gym_env is None
        else gym_env.make(seed)
    )
    if video is not None:
        env = EpisodeVideo(env, task, video)
    rule = METAWORLD_SUCCESS if gym_env is None else gym_env.success
    max_steps = EPISODE_STEPS if gym_env is None else gym_env.max_steps(env)
    result = EvalResult(task=task, seed=seed, successes=[])
    successes = result.successes
    try:
        for _ in range(episodes):
            success, t, ret = _run_episode(env, act, stop_on_success, rule, max_steps)
            successes.append(success)
            result.episode_steps.append(t)
            result.episode_returns.append(ret)
            if on_episode is not None:
                on_episode(success)
            failures = len(successes) - sum(successes)
            if len(successes) < episodes and failures > max_failures and len(successes) >= min_episodes:
                result.aborted = True
                break
    finally:
        env.close()
    return result
