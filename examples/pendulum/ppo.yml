# PPO settings of the Pendulum-v1 example (RL-Zoo's Pendulum entry, without gSDE).
# The network comes from the base (64 x 64, tanh); `finetune --env` overrides net_arch with it.
default:
  n_envs: 4
  n_steps: 1024
  batch_size: 256
  n_epochs: 10
  learning_rate: 1.0e-3
  gamma: 0.9
  gae_lambda: 0.95
  clip_range: 0.2
  net_arch:
    pi: [64, 64]
    vf: [64, 64]
