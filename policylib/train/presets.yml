# Named training recipes: each is one change to the paper's configuration (ppo.yml, LoRA
# scaling 1 on the six hidden layers, log_std and observation statistics from the base),
# tried as a candidate cause of unreliable LoRA fine-tunes on the harder tasks. Without
# --preset a fine-tune runs the paper's configuration, the reproduction condition.
# Loaded with yaml.safe_load and validated by policylib.train.presets.Preset (unknown keys fail).
lora-hi-lr:
  about: adapter learning rate 1e-3, ten times the paper's 1e-4 (LoRA usually wants a higher rate)
  hyperparams: {learning_rate: 1.0e-3}
lora-alpha-2r:
  about: lora_alpha = 2 r (scaling 2 instead of 1)
  lora_alpha_per_r: 2.0
lora-critic-head:
  about: the critic's value head is adapted too (LoRA on value_net, a rank-1 head, so trained in full)
  extra_targets: [value_net]
lora-log-std-0:
  about: log_std starts at 0 (std 1) instead of the base's (about -0.3), for more exploration
  reset_log_std: true
lora-ent:
  about: entropy coefficient 0.005 instead of 0
  hyperparams: {ent_coef: 0.005}
lora-obs-base:
  about: the observation statistics keep the base's full count (they barely move) instead of one rollout's
  obs_norm_count: base
lora-eval-50k:
  about: evaluate every 50,000 steps instead of 100,000 (a run near the bar is caught sooner)
  eval_every: 50000
