"""The supervisor: selects a robot's active task over Zenoh and runs task plans.

It depends only on the wire contract (:mod:`policylib.serve.protocol`, :mod:`policylib.serve.client`,
:mod:`policylib.serve.zconfig`), never on the runtime, so it can run anywhere on the network.

- ``policylib-supervisor select TASK``: select, wait for the ack, print digest and select time.
- ``policylib-supervisor status``: the robot's status.
- ``policylib-supervisor run PLAN.yaml``: a sequence of tasks, each for a duration or until
  the controller reports success (or N episodes) on the events key.

Importable API: :class:`supervisor.api.Supervisor`.
"""

from supervisor.api import Plan, PlanError, PlanStep, StepResult, Supervisor, load_plan

__all__ = ["Supervisor", "Plan", "PlanStep", "StepResult", "PlanError", "load_plan"]
