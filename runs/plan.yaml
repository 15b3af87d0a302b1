# The training plan of this repository's reproduction (docs/reproduction.md), in priority
# order: `policylib sweep runs/plan.yaml`. Finished runs are skipped and interrupted ones
# resume, so re-running the plan continues it; two trainings at a time share the 2 cores.
# The base is the pick-place-v3 base (runs/base/pick-place-v3-s0), resolved in the
# shipped library's store.
base: sha256:83fea7cda2668779b41006051292d29c4b3e474e8b1fdc82f5d72280dc2c990d
max_parallel: 2
defaults:
  max_timesteps: 2000000
  threads: 1
  cpus: 1
grid:
  # the six target tasks: rank 8 and the full fine-tune, 3 seeds
  - {tasks: [window-open-v3, button-press-topdown-wall-v3, hammer-v3], modes: [full, lora], r: [8], seeds: [0-2]}
  # the rank sweep on window-open
  - {tasks: [window-open-v3], modes: [lora], r: [1, 2, 4, 12], seeds: [0-2]}
  # rank 1 on button-press-topdown-wall and hammer, 5 seeds
  - {tasks: [button-press-topdown-wall-v3, hammer-v3], modes: [lora], r: [1], seeds: [0-4]}
  # drawer-open: transfer (scratch) against rank 1, rank 8 and the full fine-tune, 5 seeds
  - {tasks: [drawer-open-v3], modes: [scratch, full, lora], r: [1, 8], seeds: [0-4]}
  # the two hard tasks: ranks 2 to 8 on basketball, 4, 8 and full on peg-unplug-side, 5 seeds
  - {tasks: [basketball-v3], modes: [lora], r: [2, 4, 8], seeds: [0-4]}
  - {tasks: [peg-unplug-side-v3], modes: [full, lora], r: [4, 8], seeds: [0-4]}
  # rank 1 on the two hard tasks, 5 seeds: the findings "need a rank of about 2 to 8" and
  # "rank 1 struggles on basketball" compare against it
  - {tasks: [basketball-v3, peg-unplug-side-v3], modes: [lora], r: [1], seeds: [0-4]}
  # one seed of the other configurations on basketball
  - {tasks: [basketball-v3], modes: [full, lora], r: [12], seeds: [0]}
