"""Rollouts with a NumPy copy of the actor: SB3's samples at a fraction of its per-step cost.

Per step, PPO's rollout needs a sampled action for each env; the value and the
log-probability of each step are only needed once the rollout is complete. So:

- :class:`NumpyActor` computes ``mean = action_net(pi_mlp(obs))`` for all envs in one
  batched forward of the serving actor (:class:`~policylib.serve.actor.Actor`) over a NumPy snapshot of the actor (LoRA folded into the weights, see
  :meth:`~policylib.lora.policy.LoRAActorCriticPolicy.merged_state_dict`), taken at the start of
  every rollout, so after every update; the action is ``mean + eps * exp(log_std)``.
- :class:`DeferredRolloutBuffer` stores the step, and at the end of the rollout computes all
  its values with the torch policy's own ``predict_values`` in one batch (under
  ``torch.inference_mode``, on the torch threads the run was given) and all its
  log-probabilities with SB3's Gaussian formula.

The noise ``eps`` comes from torch's global generator, drawn as SB3's ``Normal.rsample`` draws
it (:func:`rollout_noise`), so a seeded run takes the same actions as SB3's rollout would, to
float32 rounding; ``tests/test_rollout.py`` checks the whole rollout buffer against SB3's.

:class:`RolloutPPO` is SB3's ``PPO`` with ``collect_rollouts`` overridden: the loop is SB3's
(callbacks, info buffer, bootstrapping of episodes cut by the time limit, returns and
advantages), and the PPO update is SB3's, unchanged. The measured effect is in
``docs/benchmarks.md`` (``policylib bench train``), the levers tried in ``docs/performance-notes.md``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.distributions import DiagGaussianDistribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.common.vec_env import VecEnv

from policylib.errors import ConfigError
from policylib.files.artifacts import plain_state_dict
from policylib.serve.actor import ACTIVATIONS, Actor
from policylib.serve.batch import act_batch
from policylib.train.config import RolloutBackend, check_backend

_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))


def _check_supported(policy: ActorCriticPolicy) -> str:
    """The activation name of a policy :class:`NumpyActor` can copy.

    :raises ConfigError: for anything but an MLP policy with diagonal Gaussian actions.
    """
    name = getattr(policy.activation_fn, "__name__", "").lower()
    if name not in ACTIVATIONS:
        raise ConfigError(f"NumPy rollouts support tanh and relu MLPs, not {policy.activation_fn}")
    if not isinstance(policy.action_dist, DiagGaussianDistribution) or policy.squash_output:
        raise ConfigError(f"NumPy rollouts need diagonal Gaussian actions, got {type(policy.action_dist).__name__}")
    if not isinstance(policy.features_extractor, FlattenExtractor):
        raise ConfigError(f"NumPy rollouts need a flat observation, got {type(policy.features_extractor).__name__}")
    return name


class NumpyActor:
    """A NumPy snapshot of the actor of an SB3 MLP ``ActorCriticPolicy`` with diagonal Gaussian actions.

    ``mean = action_net(pi_mlp(obs))`` and ``std = exp(log_std)``, in float32 as SB3 computes them.

    :param policy: the policy (plain or LoRA; the LoRA update is folded in).
    :raises ConfigError: if the policy is not an MLP with diagonal Gaussian actions.
    """

    def __init__(self, policy: ActorCriticPolicy) -> None:
        state = plain_state_dict(policy)
        inf = np.float32(np.inf)  # the observations come normalized, and the sampled actions are clipped later
        self.actor = Actor(state, 0.0, 1.0, inf, 0.0, -inf, inf, activation=_check_supported(policy))
        self.log_std = state["log_std"].detach().to(torch.float32).numpy().copy()
        self.std = np.exp(self.log_std)
        self._two_var = 2 * self.std * self.std

    def mean(self, obs: np.ndarray) -> np.ndarray:
        """The deterministic actions ``(n, act_dim)`` of observations ``(n, obs_dim)``: the serving actor's
        batched pass (:func:`~policylib.serve.batch.act_batch`), without normalization or bounds."""
        x = np.asarray(obs, dtype=np.float32)
        return act_batch([0] * len(x), [self.actor] * len(x), x)

    def sample(self, obs: np.ndarray, eps: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Sampled actions ``mean + eps * std`` ``(n, act_dim)``, and their means.

        :param eps: the standard normal noise; by default ``torch.randn`` of the actions' shape,
            the draw SB3's ``Normal.rsample`` makes.
        """
        mean = self.mean(obs)
        if eps is None:
            eps = torch.randn(mean.shape).numpy()
        return mean + eps * self.std, mean

    def log_prob(self, actions: np.ndarray, mean: np.ndarray) -> np.ndarray:
        """Log-probabilities ``(n,)`` of ``actions`` under ``N(mean, std)``: SB3's formula, summed over dims."""
        d = actions - mean
        return np.sum(-(d * d) / self._two_var - self.log_std - np.float32(_LOG_SQRT_2PI), axis=1)


#: ``(step, env, terminal observation)`` of an episode cut by the time limit
Truncation = tuple[int, int, np.ndarray]
ValueFn = Callable[[np.ndarray], np.ndarray]


class DeferredRolloutBuffer(RolloutBuffer):
    """SB3's ``RolloutBuffer`` that takes each step's transition first and its values and log-probs at the end.

    :meth:`add_transition` stores a step with its action means; :meth:`finish` computes the
    values of all the rollout's observations and the log-probabilities of all its actions in one
    batch, with the policy the rollout ran. SB3's per-step ``add`` still works.
    """

    def reset(self) -> None:
        """Empty the buffer (SB3's reset) and the per-step action means."""
        super().reset()
        self.means = np.zeros((self.buffer_size, self.n_envs, self.action_dim), dtype=np.float32)

    def add_transition(
        self, obs: np.ndarray, action: np.ndarray, mean: np.ndarray, reward: np.ndarray, episode_start: np.ndarray
    ) -> None:
        """Store one step of all envs, without its values and log-probabilities (see :meth:`finish`)."""
        pos = self.pos
        self.observations[pos] = obs
        self.actions[pos] = action
        self.means[pos] = mean
        self.rewards[pos] = reward
        self.episode_starts[pos] = episode_start
        self.pos += 1
        if self.pos == self.buffer_size:
            self.full = True

    def finish(self, value: ValueFn, actor: NumpyActor, truncated: list[Truncation], gamma: float) -> None:
        """Fill in the values and log-probabilities, and bootstrap the episodes cut by the time limit.

        :param value: state values ``(n,)`` of observations ``(n, obs_dim)``.
        :param actor: the actor the rollout ran.
        :param truncated: the time-limit truncations of the rollout.
        :param gamma: the discount; a truncated step's reward gets ``gamma * V(terminal observation)``, as in SB3.
        """
        n, e = self.pos, self.n_envs
        self.values[:n] = value(self.observations[:n].reshape(n * e, -1)).reshape(n, e)
        lp = actor.log_prob(self.actions[:n].reshape(n * e, -1), self.means[:n].reshape(n * e, -1))
        self.log_probs[:n] = lp.reshape(n, e)
        if truncated:
            terminal_values = value(np.stack([obs for _, _, obs in truncated]))
            for (step, env, _), v in zip(truncated, terminal_values, strict=True):
                self.rewards[step, env] += np.float32(gamma) * v


def _truncations(step: int, dones: np.ndarray, infos: list[dict[str, Any]]) -> list[Truncation]:
    """The envs whose episode the time limit cut at ``step`` (SB3's test for bootstrapping)."""
    return [
        (step, int(i), infos[i]["terminal_observation"])
        for i in np.flatnonzero(dones)
        if infos[i].get("terminal_observation") is not None and infos[i].get("TimeLimit.truncated", False)
    ]


class RolloutPPO(PPO):
    """SB3's ``PPO`` whose rollouts run the actor as a NumPy snapshot and the critic once per rollout.

    Per step only the actor runs (:class:`NumpyActor`, one batched forward for all envs); the
    critic and the log-probabilities run once per rollout over all its steps
    (:class:`DeferredRolloutBuffer`). Everything else is SB3's loop; the callbacks' ``locals``
    hold no per-step ``values`` / ``log_probs``.

    Accepts every ``PPO`` argument plus:

    :param rollout_backend: ``numpy`` (default) or ``sb3`` (SB3's own ``collect_rollouts``).
    :raises ConfigError: on an unknown backend.
    """

    def __init__(self, *args: Any, rollout_backend: RolloutBackend = "numpy", **kwargs: Any) -> None:
        self.rollout_backend = check_backend(rollout_backend)
        kwargs.setdefault("rollout_buffer_class", DeferredRolloutBuffer)
        super().__init__(*args, **kwargs)

    def values(self, obs: np.ndarray) -> np.ndarray:
        """State values ``(n,)`` of observations ``(n, obs_dim)``: the torch critic under ``inference_mode``."""
        with torch.inference_mode():
            return self.policy.predict_values(torch.as_tensor(obs, dtype=torch.float32)).numpy()[:, 0]

    def collect_rollouts(
        self, env: VecEnv, callback: BaseCallback, rollout_buffer: RolloutBuffer, n_rollout_steps: int
    ) -> bool:
        """Fill ``rollout_buffer`` with ``n_rollout_steps`` steps per env, as SB3's ``collect_rollouts``.

        :return: True if the rollout is complete, False if a callback stopped it.
        """
        if self.rollout_backend == "sb3" or not isinstance(rollout_buffer, DeferredRolloutBuffer):
            return super().collect_rollouts(env, callback, rollout_buffer, n_rollout_steps)
        if self._last_obs is None or not isinstance(self.action_space, spaces.Box):
            raise ConfigError("RolloutPPO needs a started learn() and a Box action space")
        self.policy.set_training_mode(False)
        rollout_buffer.reset()
        callback.on_rollout_start()
        actor = NumpyActor(self.policy)  # after the callback, which may load weights
        low, high = self.action_space.low, self.action_space.high
        noise = rollout_noise(n_rollout_steps, env.num_envs, rollout_buffer.action_dim)
        truncated: list[Truncation] = []
        n_steps = 0
        while n_steps < n_rollout_steps:
            actions, mean = actor.sample(self._last_obs, None if noise is None else noise[n_steps])
            new_obs, rewards, dones, infos = env.step(np.minimum(np.maximum(actions, low), high))  # np.clip
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            if dones.any():
                truncated += _truncations(n_steps, dones, infos)
            n_steps += 1
            rollout_buffer.add_transition(self._last_obs, actions, mean, rewards, self._last_episode_starts)
            self._last_obs = new_obs
            self._last_episode_starts = dones
        rollout_buffer.finish(self.values, actor, truncated, self.gamma)
        last_values = torch.from_numpy(self.values(new_obs))
        rollout_buffer.compute_returns_and_advantage(last_values=last_values, dones=dones)
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True


def rollout_noise(n_steps: int, n_envs: int, action_dim: int) -> np.ndarray | None:
    """A rollout's Gaussian noise in one draw, when that draw equals SB3's one draw per step; else ``None``.

    Torch fills a standard normal tensor in blocks of 16 numbers, so ``randn(n, e, a)`` equals
    ``n`` successive ``randn(e, a)`` exactly when ``e * a`` is a multiple of 16 (4 envs x 4
    action dims). Otherwise the rollout draws per step (``None``).

    :return: ``(n_steps, n_envs, action_dim)`` float32 noise, or ``None``.
    """
    if (n_envs * action_dim) % 16:
        return None
    return torch.randn(n_steps, n_envs, action_dim).numpy()
