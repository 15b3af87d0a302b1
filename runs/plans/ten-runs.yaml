# Ten finished runs for every configuration that a verdict of docs/reproduction.md rests on:
# LoRA r=1 on the six tasks; r = 2, 4 and 8 on basketball and peg-unplug-side; the full
# fine-tune and training from scratch on drawer-open. Seeds already held in runs/ are
# skipped, so `policylib sweep runs/plans/ten-runs.yaml` continues where it stopped.
base: sha256:83fea7cda2668779b41006051292d29c4b3e474e8b1fdc82f5d72280dc2c990d
max_parallel: 2
defaults:
  max_timesteps: 2000000
  threads: 1
  cpus: 1
grid:
  - tasks: [window-open-v3, button-press-topdown-wall-v3, hammer-v3, drawer-open-v3, basketball-v3, peg-unplug-side-v3]
    modes: [lora]
    r: [1]
    seeds: [0-9]
  - {tasks: [basketball-v3, peg-unplug-side-v3], modes: [lora], r: [2, 4, 8], seeds: [0-9]}
  # last: a full or scratch run in progress keeps no checkpoint in git, a LoRA run does
  - {tasks: [drawer-open-v3], modes: [full, scratch], seeds: [0-9]}
