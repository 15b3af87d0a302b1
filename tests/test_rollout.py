"""The NumPy rollout samples what SB3's rollout samples: same actions, values, log-probs, statistics, learning."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import CallbackList
from stable_baselines3.common.vec_env import VecNormalize

from policylib.errors import ConfigError
from policylib.lora.config import LoraConfig
from policylib.lora.policy import LoRAActorCriticPolicy
from policylib.train.config import TrainConfig
from policylib.train.envs import make_train_vec_env, make_vec_normalize
from policylib.train.hyperparams import load_hyperparams
from policylib.train.model import build_ppo
from policylib.train.rollout import NumpyActor, RolloutPPO, rollout_noise
from policylib.train.vecnorm import LeanVecNormalize

TASK = "drawer-open-v3"
ATOL = 1e-5


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _hp(n_envs: int = 4, n_steps: int = 64, **extra):
    update = {"n_envs": n_envs, "n_steps": n_steps, "batch_size": n_envs * n_steps, **extra}
    return load_hyperparams(TASK).model_copy(update=update)


def _perturb(policy: torch.nn.Module, seed: int = 0) -> None:
    """Give the LoRA tensors and log_std values away from their zero/constant starts."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in policy.named_parameters():
            if "lora_B" in name:
                p.copy_(0.05 * torch.randn(p.shape, generator=gen))
            elif name == "log_std":
                p.copy_(-0.5 + 0.3 * torch.randn(p.shape, generator=gen))


def _started(model: PPO) -> CallbackList:
    """Set the model up for ``collect_rollouts`` as ``learn`` does; return the callback it needs."""
    model._setup_learn(10**7, callback=None)
    cb = CallbackList([])
    cb.init_callback(model)
    return cb


def _torch_forward(policy, obs: np.ndarray, seed: int):
    torch.manual_seed(seed)
    with torch.no_grad():
        actions, values, log_probs = policy(torch.as_tensor(obs))
    return actions.numpy(), values.numpy()[:, 0], log_probs.numpy()


def _plain_mlp(policy, obs: np.ndarray, activation: str) -> np.ndarray:
    """The rollout's action means as computed before it ran on the serving actor: ``x @ W^T + b`` per layer."""
    from policylib.files.artifacts import plain_state_dict

    state = {k: v.detach().numpy() for k, v in plain_state_dict(policy).items()}
    n = len({k.split(".")[2] for k in state if k.startswith("mlp_extractor.policy_net.")})
    x = obs.astype(np.float32)
    for name in [*(f"mlp_extractor.policy_net.{2 * i}" for i in range(n)), "action_net"]:
        x = x @ np.ascontiguousarray(state[f"{name}.weight"].T)
        x += state[f"{name}.bias"]
        if name != "action_net":
            x = np.tanh(x) if activation == "tanh" else np.maximum(x, np.float32(0.0))
    return x


def _numpy_forward(model: RolloutPPO, obs: np.ndarray, seed: int):
    actor = NumpyActor(model.policy)
    torch.manual_seed(seed)
    actions, mean = actor.sample(obs)
    return actions, model.values(obs), actor.log_prob(actions, mean)


@pytest.mark.parametrize("lora", [None, LoraConfig(r=4)], ids=["full", "lora"])
@pytest.mark.parametrize("activation", ["tanh", "relu"])
def test_numpy_actor_matches_the_torch_policy(lora, activation):
    hp = _hp(activation=activation)
    venv = make_vec_normalize(TASK, hp, 0)
    model = build_ppo(hp, venv, lora_config=lora, seed=0)
    _perturb(model.policy)
    obs = np.random.default_rng(1).normal(scale=2.0, size=(hp.n_envs, 39)).astype(np.float32)
    for seed in (5, 6):
        model.policy.set_training_mode(False)
        expected = _torch_forward(model.policy, obs, seed)
        for got, want in zip(_numpy_forward(model, obs, seed), expected, strict=True):
            assert got.shape == want.shape and got.dtype == np.float32
            np.testing.assert_allclose(got, want, atol=ATOL, rtol=0)
        assert np.array_equal(NumpyActor(model.policy).mean(obs), _plain_mlp(model.policy, obs, activation))
        # after an update the next snapshot (LoRA merged again) follows the new weights
        cb = _started(model)
        model.collect_rollouts(model.env, cb, model.rollout_buffer, n_rollout_steps=model.n_steps)
        model.train()
    venv.close()


def _rollout_buffer(model: PPO, n_steps: int):
    cb = _started(model)
    torch.manual_seed(123)  # the same noise for both rollouts
    assert model.collect_rollouts(model.env, cb, model.rollout_buffer, n_rollout_steps=n_steps)
    return model.rollout_buffer


@pytest.mark.parametrize(
    "n_envs,n_steps,lora",
    [(4, 510, LoraConfig(r=4)), (4, 510, None), (2, 80, LoraConfig(r=2))],
    ids=["lora-4envs-truncation", "full-4envs-truncation", "lora-2envs"],
)
def test_rollout_equals_sb3s(n_envs, n_steps, lora):
    """SB3's own PPO and VecNormalize against RolloutPPO and LeanVecNormalize, same seeds.

    510 steps cross the 500-step time limit, so the bootstrapped rewards are compared too;
    2 envs x 4 action dims draw their noise per step, 4 x 4 in one draw per rollout.
    """
    hp = _hp(n_envs, n_steps)
    assert (rollout_noise(1, n_envs, 4) is None) == (n_envs == 2)
    ref_env = make_vec_normalize(TASK, hp, 0, lean=False)
    assert type(ref_env) is VecNormalize
    kwargs = dict(hp.policy_kwargs())
    policy = "MlpPolicy"
    if lora is not None:
        kwargs["lora_config"], policy = lora, LoRAActorCriticPolicy
    ref = PPO(policy, ref_env, policy_kwargs=kwargs, seed=0, device="cpu", **hp.ppo_kwargs())
    new_env = make_vec_normalize(TASK, hp, 0)
    new = build_ppo(hp, new_env, lora_config=lora, seed=0)
    assert isinstance(new_env, LeanVecNormalize) and new.rollout_backend == "numpy"
    for m in (ref, new):
        _perturb(m.policy)
    a, b = _rollout_buffer(ref, n_steps), _rollout_buffer(new, n_steps)
    assert (a.episode_starts[1:].sum() > 0) == (n_steps > 500)
    np.testing.assert_array_equal(a.episode_starts, b.episode_starts)
    for key in ("observations", "actions", "rewards", "values", "log_probs", "advantages", "returns"):
        np.testing.assert_allclose(getattr(b, key), getattr(a, key), atol=ATOL, rtol=ATOL, err_msg=key)
    np.testing.assert_allclose(new_env.obs_rms.var, ref_env.obs_rms.var, rtol=1e-6)
    ref_env.close()
    new_env.close()


@pytest.mark.parametrize("training", [True, False])
def test_lean_vecnormalize_is_sb3s_bit_for_bit(training):
    ref = VecNormalize(make_train_vec_env(TASK, 4, 0), gamma=0.99, training=training)
    lean = LeanVecNormalize(make_train_vec_env(TASK, 4, 0), gamma=0.99, training=training)
    np.testing.assert_array_equal(ref.reset(), lean.reset())
    rng = np.random.default_rng(0)
    truncations = 0
    for _ in range(510):
        act = np.clip(rng.normal(size=(4, 4)), -1, 1).astype(np.float32)
        (o1, r1, d1, i1), (o2, r2, d2, i2) = ref.step(act), lean.step(act)
        for x, y in ((o1, o2), (r1, r2), (d1, d2)):
            assert x.dtype == y.dtype
            np.testing.assert_array_equal(x, y)
        for u, v in zip(i1, i2, strict=True):
            if "terminal_observation" in u:
                truncations += 1
                np.testing.assert_array_equal(u["terminal_observation"], v["terminal_observation"])
    for rms in ("obs_rms", "ret_rms"):
        a, b = getattr(ref, rms), getattr(lean, rms)
        np.testing.assert_array_equal(a.mean, b.mean)
        np.testing.assert_array_equal(a.var, b.var)
        assert a.count == b.count
    np.testing.assert_array_equal(ref.returns, lean.returns)
    assert truncations == 4
    ref.close()
    lean.close()


def test_unsupported_policies_and_backends_are_refused(tmp_path):
    hp = _hp()
    venv = make_vec_normalize(TASK, hp, 0)
    model = RolloutPPO("MlpPolicy", venv, use_sde=True, seed=0, device="cpu", n_steps=64, batch_size=64)
    with pytest.raises(ConfigError, match="NumPy rollouts need diagonal Gaussian actions"):
        NumpyActor(model.policy)
    with pytest.raises(ConfigError, match="rollout backend must be one of numpy, sb3, got 'jax'"):
        RolloutPPO("MlpPolicy", venv, rollout_backend="jax")
    cfg = TrainConfig(task=TASK, mode="scratch", out=tmp_path / "x", timesteps=10, rollout="jax")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="rollout backend must be one of numpy, sb3, got 'jax'"):
        cfg.validate()
    venv.close()


def _short_run(tiny_hp, tmp_path, base, rollout: str) -> tuple[dict, dict[str, torch.Tensor]]:
    from safetensors.torch import load_file

    from policylib.train.loop import train_policy

    cfg = TrainConfig(
        task="window-open-v3",
        mode="lora",
        out=tmp_path / rollout,
        timesteps=1024,
        base_path=base,
        lora_config=LoraConfig(r=2),
        seed=1,
        eval_every=512,
        eval_episodes=1,
        hyperparams_file=tiny_hp,
        rollout=rollout,  # type: ignore[arg-type]
    )
    rec = train_policy(cfg).record
    return rec, load_file(cfg.out / "adapter.safetensors")


def test_short_training_learns_the_same_with_either_rollout(tiny_hp, tiny_base, tmp_path):
    """A real (tiny) LoRA fine-tune: both rollouts finish with the same record and nearly the same adapter.

    Same seed, same noise: the two runs differ only by float32 rounding in the rollout, so after
    4 rollouts and updates the trained tensors still agree closely.
    """
    base = tiny_base / "base.safetensors"
    rec_new, new = _short_run(tiny_hp, tmp_path, base, "numpy")
    rec_old, old = _short_run(tiny_hp, tmp_path, base, "sb3")
    assert rec_new["config"]["rollout"] == "numpy" and rec_old["config"]["rollout"] == "sb3"
    assert set(rec_new) == set(rec_old) and rec_new["status"] == rec_old["status"]
    assert rec_new["timesteps"] == rec_old["timesteps"] >= 1024
    assert [p["timesteps"] for p in rec_new["eval_curve"]] == [p["timesteps"] for p in rec_old["eval_curve"]]
    assert set(new) == set(old)
    moved = 0.0
    for name in new:
        np.testing.assert_allclose(new[name].numpy(), old[name].numpy(), atol=1e-4, rtol=0, err_msg=name)
        if "lora_B" in name:
            moved = max(moved, float(new[name].abs().max()))
    assert moved > 1e-4  # the adapter did learn (lora_B starts at zero)
