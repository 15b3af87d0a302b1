# The recipe experiment: why does LoRA r=8 reach the bar on basketball and peg-unplug-side
# in only some seeds? Each grid tries one candidate cause, a named preset of
# policylib/train/presets.yml, on seeds 0-2 of both tasks. The paper's configuration on the
# same seeds is the comparison: runs/lora8/<task>-s0..s4 (and ten-runs.yaml's seeds 5-9).
# Runs train into runs/lora8-<preset>/<task>-s<seed>; the report counts each preset as its own
# configuration (lora-8+<preset>). Seeds already held in runs/ are skipped, so
# `policylib sweep runs/plans/recipe.yaml` continues where it stopped. Seed 0 of every preset
# comes first, so each candidate cause has a first answer before any gets its further seeds.
base: sha256:83fea7cda2668779b41006051292d29c4b3e474e8b1fdc82f5d72280dc2c990d
max_parallel: 2
defaults:
  max_timesteps: 2000000
  threads: 1
  cpus: 1
grid:
  - {tasks: [basketball-v3, peg-unplug-side-v3], modes: [lora], r: [8], seeds: [0], preset: lora-hi-lr}
  - {tasks: [basketball-v3, peg-unplug-side-v3], modes: [lora], r: [8], seeds: [0], preset: lora-alpha-2r}
  - {tasks: [basketball-v3, peg-unplug-side-v3], modes: [lora], r: [8], seeds: [0], preset: lora-critic-head}
  - {tasks: [basketball-v3, peg-unplug-side-v3], modes: [lora], r: [8], seeds: [0], preset: lora-log-std-0}
  - {tasks: [basketball-v3, peg-unplug-side-v3], modes: [lora], r: [8], seeds: [0], preset: lora-ent}
  - {tasks: [basketball-v3, peg-unplug-side-v3], modes: [lora], r: [8], seeds: [0], preset: lora-obs-base}
  - {tasks: [basketball-v3, peg-unplug-side-v3], modes: [lora], r: [8], seeds: [0], preset: lora-eval-50k}
  - {tasks: [basketball-v3, peg-unplug-side-v3], modes: [lora], r: [8], seeds: [1-2], preset: lora-hi-lr}
  - {tasks: [basketball-v3, peg-unplug-side-v3], modes: [lora], r: [8], seeds: [1-2], preset: lora-alpha-2r}
  - {tasks: [basketball-v3, peg-unplug-side-v3], modes: [lora], r: [8], seeds: [1-2], preset: lora-critic-head}
  - {tasks: [basketball-v3, peg-unplug-side-v3], modes: [lora], r: [8], seeds: [1-2], preset: lora-log-std-0}
  - {tasks: [basketball-v3, peg-unplug-side-v3], modes: [lora], r: [8], seeds: [1-2], preset: lora-ent}
  - {tasks: [basketball-v3, peg-unplug-side-v3], modes: [lora], r: [8], seeds: [1-2], preset: lora-obs-base}
  - {tasks: [basketball-v3, peg-unplug-side-v3], modes: [lora], r: [8], seeds: [1-2], preset: lora-eval-50k}
