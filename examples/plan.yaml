# A task plan for `policylib-supervisor run examples/plan.yaml`.
# Each step selects a task, then waits until the first of:
#   duration: N       N seconds have passed
#   until: success    the controller reported a successful episode on policylib/<robot>/events
#   episodes: N       N episode reports of this task arrived
# bounded by timeout (seconds, default 300) for `until`/`episodes` steps.
robot: robot0
repeat: 1
prefetch: true     # load the next step's adapter while a step runs: every switch is a cached select
steps:
  - task: window-open-v3
    duration: 10
  - task: button-press-topdown-wall-v3
    until: success
    timeout: 120
  - task: hammer-v3
    episodes: 3
    timeout: 300
