"""SB3's ``VecNormalize`` with a leaner step: the same arithmetic, bit for bit, in fewer NumPy calls.

:class:`LeanVecNormalize` overrides only ``step_wait``, for the configuration training uses
(array observations, observation and reward normalization on). The running statistics go
through the operations of SB3's ``RunningMeanStd.update`` (``np.mean`` / ``np.var`` spelled as the
reductions they are) in the same order, so statistics, normalized observations and rewards
equal SB3's exactly (``tests/test_rollout.py``). Any other configuration uses SB3's ``step_wait``.
"""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import VecNormalize
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

_sum = np.add.reduce


def update_running_moments(rms: RunningMeanStd, arr: np.ndarray) -> None:
    """``rms.update(arr)``: the same floating-point operations as SB3's, without its call layers.

    :param rms: the running statistics to update in place.
    :param arr: a batch, one row per sample.
    """
    n = arr.shape[0]
    batch_mean = _sum(arr, axis=0) / n  # np.mean
    x = arr - _sum(arr, axis=0, keepdims=True) / n  # np.var: squared deviations from the batch mean
    np.multiply(x, x, out=x)
    batch_var = _sum(x, axis=0) / n
    delta = batch_mean - rms.mean
    tot_count = rms.count + n
    new_mean = rms.mean + delta * n / tot_count
    m_2 = rms.var * rms.count + batch_var * n + np.square(delta) * rms.count * n / (rms.count + n)
    rms.mean = new_mean
    rms.var = m_2 / (rms.count + n)
    rms.count = n + rms.count


class LeanVecNormalize(VecNormalize):
    """``VecNormalize`` whose ``step_wait`` computes exactly SB3's results with fewer NumPy calls."""

    def step_wait(self) -> VecEnvStepReturn:
        """Step the wrapped envs, update the statistics (in training) and normalize, as SB3's ``step_wait``."""
        if not (self.norm_obs and self.norm_reward and isinstance(self.obs_rms, RunningMeanStd)):
            return super().step_wait()
        obs, rewards, dones, infos = self.venv.step_wait()
        self.old_obs, self.old_reward = obs, rewards
        if self.training:
            update_running_moments(self.obs_rms, obs)
        norm_obs = self._normalize_obs(obs, self.obs_rms).astype(np.float32)
        if self.training:
            self.returns = self.returns * self.gamma + rewards
            update_running_moments(self.ret_rms, self.returns)
        norm_rewards = np.clip(rewards / np.sqrt(self.ret_rms.var + self.epsilon), -self.clip_reward, self.clip_reward)
        if dones.any():
            for idx in np.flatnonzero(dones):
                if "terminal_observation" in infos[idx]:
                    infos[idx]["terminal_observation"] = self.normalize_obs(infos[idx]["terminal_observation"])
            self.returns[dones] = 0
        return norm_obs, norm_rewards.astype(np.float32), dones, infos
