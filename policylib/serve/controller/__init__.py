"""The robot side of the service: a fail-safe control loop with actions from the policy server.

A real controller runs at a fixed rate and must never execute an action that is late,
stale, computed for another task or adapter, or not finite. :class:`ControlLoop` does
that for one robot; the state machine is documented in ``docs/controller.md``:

- Each control period (``hz``) it sends the current observation to ``policylib/<robot>/act``
  with the task it is executing and a fresh ``seq``, and waits for the reply until the
  step's **deadline** (one period by default).
- A reply is used only if it arrived by the deadline, echoes this step's ``seq``, names the
  episode's task and the adapter acknowledged for the episode, and holds a finite action.
  Anything else is discarded and counted (late, stale, non-finite, timeout, error): a
  **miss**. On a miss the loop executes the **fallback** (hold: a zero action, which keeps
  Meta-World's delta-position arm where it is; configurable).
- After ``miss_limit`` (K) consecutive misses it enters **SAFE_STOP**, publishes a
  ``safe_stop`` event and stops stepping the environment. It keeps probing the server each
  period and resumes after ``resume_after`` (M) consecutive good replies (``reset="auto"``),
  or only when :meth:`ControlLoop.reset` is called (``reset="operator"``); it then publishes
  ``resumed``.
- A task switch (a ``task_mismatch`` reply, or a reply for another task or adapter) ends
  the episode as interrupted: the new task's actions never reach the old episode.

:class:`Controller` follows the active task (or a fixed one), keeps one environment per
task, and reports each counted episode on ``policylib/<robot>/events`` (the ``episode``
event, which ``policylib-supervisor run`` counts, with the loop's counters). Everything is
pure Python: the caller passes the environments (any object with the Gymnasium
``reset``/``step``/``close`` methods), so this module imports no simulator::

    from policylib import make_env
    from policylib.serve import CONTROLLER_SPIN_US, Controller, FailSafe, PolicyClient

    with PolicyClient("robot0", spin_us=CONTROLLER_SPIN_US) as client, Controller(
        client, lambda task: make_env(task, 1000, evaluation=True), failsafe=FailSafe(hz=50)
    ) as ctl:
        episode = ctl.episode()
"""

# ruff: noqa: F401  (every name imported here is re-exported: __all__ is computed from them below)
import types

from policylib.serve.controller.config import (
    FREE_RUN_DEADLINE_S,
    HOLD,
    MISS_LIMIT,
    RESETS,
    RESUME_AFTER,
    Env,
    Episode,
    FailSafe,
    State,
    Verdict,
)
from policylib.serve.controller.loop import ControlLoop, run_episode
from policylib.serve.controller.runner import Controller

#: Every public name imported above (the submodules are reached as attributes, not re-exported).
__all__ = sorted(n for n, v in globals().items() if not n.startswith("_") and not isinstance(v, types.ModuleType))
