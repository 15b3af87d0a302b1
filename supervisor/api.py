"""Supervisor API: select tasks, read status, run plans.

A plan (YAML) is a sequence of steps; each step selects a task and then waits until the
first of: ``duration`` seconds elapsed, the controller reported a successful episode
(``until: success``), or ``episodes`` episode reports arrived, bounded by ``timeout``::

    robot: robot0            # optional; the CLI's --robot wins
    repeat: 1                # run the whole sequence this many times
    steps:
      - task: reach-v3
        duration: 10         # seconds
      - task: push-v3
        until: success       # the controller's {"event": "episode", "success": true} on events/controller
        timeout: 120
      - task: pick-place-v3
        episodes: 5          # wait for 5 episode reports of this task
        timeout: 300

While a step runs, the supervisor prefetches the next step's task (``prefetch``: the robot
loads and verifies its adapter, fetching it from the registry if it must, without changing
the active task), so every select inside a plan is a cached one; ``prefetch: false`` in
the plan (or ``run --no-prefetch``) turns that off. Each step's result names the prefetch it
started (``prefetch``: the next task, its source or its error); a prefetch that fails is
logged and the next select does the work itself.

Episode reports count for a step only if they name the step's task and arrive after the
select was acknowledged, and once each: a report delivered again (the same controller ``run``
id and ``episode`` number) is not counted twice.

Zenoh gives a subscriber no authenticated identity of an event's publisher (a sample's
``source_info`` is whatever the publisher wrote), so the supervisor does not judge who
sent an event: the deployment's access control does. With the configs of ``policylib
secure init``, only the operator role and the server may publish on ``events`` and the
controller only on ``events/controller`` (where server event kinds are ignored), so a peer
of another role, or without a certificate of the deployment's CA, cannot end a step (see
docs/protocol.md, "events").
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from policylib.errors import PolicylibError
from policylib.serve import protocol, zconfig
from policylib.serve.client import PolicyClient
from supervisor.targets import looks_like_digest, resolve_target, suggest_tasks

logger = logging.getLogger(__name__)

#: Largest plan file read.
MAX_PLAN_BYTES = 1 << 20
#: Default bound of an ``until``/``episodes`` step, in seconds.
DEFAULT_STEP_TIMEOUT = 300.0


class PlanError(PolicylibError):
    """A plan file that cannot be read or does not follow the schema."""


class PlanStep(BaseModel):
    """One step of a plan (see the module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    task: str = Field(min_length=1, max_length=128)
    duration: float | None = Field(None, gt=0)
    until: Literal["success"] | None = None
    episodes: int | None = Field(None, gt=0)
    timeout: float | None = Field(None, gt=0)

    @model_validator(mode="after")
    def _has_end(self) -> PlanStep:
        if self.duration is None and self.until is None and self.episodes is None:
            raise ValueError(f"step for {self.task!r} needs 'duration', 'until: success' or 'episodes'")
        return self

    @property
    def deadline_s(self) -> float:
        """Seconds after the select at which the step ends at the latest."""
        if self.until is None and self.episodes is None:
            return float(self.duration)  # type: ignore[arg-type]
        limit = self.timeout if self.timeout is not None else DEFAULT_STEP_TIMEOUT
        return min(limit, self.duration) if self.duration is not None else limit


class Plan(BaseModel):
    """A task plan."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    robot: str | None = None
    repeat: int = Field(1, gt=0)
    #: prefetch the next step's task while a step runs (see the module docstring)
    prefetch: bool = True
    steps: list[PlanStep] = Field(min_length=1)

    def sequence(self) -> list[PlanStep]:
        """Every step run, in order (``steps`` ``repeat`` times)."""
        return [step for _ in range(self.repeat) for step in self.steps]


def load_plan(path: Path | str) -> Plan:
    """Read a YAML plan.

    :raises PlanError: unreadable file, bad YAML, or a schema violation (with the field).
    """
    import yaml

    from adapters_store.errors import BadInputFile
    from adapters_store.readers import read_input_file

    p = Path(path)
    try:
        raw = yaml.safe_load(read_input_file(p, MAX_PLAN_BYTES, what="it").decode("utf-8", "replace"))
    except BadInputFile as e:
        raise PlanError(f"cannot read plan {p}: {e.reason}") from None
    except yaml.YAMLError as e:
        raise PlanError(f"plan {p} is not valid YAML: {e}") from None
    try:
        return Plan.model_validate(raw)
    except ValidationError as e:
        first = e.errors(include_url=False)[0]
        loc = ".".join(str(x) for x in first["loc"]) or "plan"
        raise PlanError(f"plan {p}: {loc}: {first['msg']}") from None


@dataclass
class StepResult:
    """What happened in one plan step.

    :ivar outcome: ``duration``, ``success``, ``episodes`` (the step's end condition was
        met) or ``timeout`` (an ``until``/``episodes`` step ran out of time).
    :ivar select_ms: the robot's own time in the select (its reply's ``select_ms``).
    :ivar round_trip_ms: the select's round trip, as the supervisor saw it.
    :ivar prefetch: the prefetch of the next step's task started during this step (``task``, ``ok``,
        ``source`` or ``error``), ``None`` when none was.
    """

    task: str
    adapter: str
    select_ms: float
    cached: bool
    outcome: str
    elapsed_s: float
    episodes: int = 0
    successes: int = 0
    reports: list[dict] = field(default_factory=list)
    round_trip_ms: float = 0.0
    prefetch: dict[str, Any] | None = None

    @property
    def ok(self) -> bool:
        """The step's end condition was met (it did not time out)."""
        return self.outcome != "timeout"

    def to_json(self) -> dict[str, Any]:
        """The result as a JSON-ready dict (what ``policylib-supervisor run --json`` prints per step)."""
        return {**asdict(self), "ok": self.ok}


class Supervisor:
    """Controls one robot over Zenoh.

    :param robot: robot id.
    :param config: zenoh config (default :func:`policylib.serve.zconfig.client_config`).
    :param timeout: seconds to wait for a select/status acknowledgement.
    """

    def __init__(
        self,
        robot: str = protocol.DEFAULT_ROBOT,
        config: zenoh.Config | None = None,
        *,
        timeout: float = 10.0,
        session: zenoh.Session | None = None,
    ) -> None:
        self.robot = robot
        self.client = PolicyClient(
            robot, config if config is not None else zconfig.client_config(), timeout=timeout, session=session
        )

    def close(self) -> None:
        self.client.close()

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def resolve(self, target: str, timeout: float | None = None) -> str:
        """What a select of ``target`` sends: a task name as given, a digest or digest prefix
        as the full digest (:func:`supervisor.targets.resolve_target`, against the robot's status).

        :raises ConfigError: a prefix that the robot's status cannot resolve to one digest.
        :raises ServiceError: the status request failed.
        :return: the task name or ``sha256:<64 hex>``.
        """
        if not looks_like_digest(target):
            return target.strip()
        return resolve_target(target, self.status(timeout=timeout), robot=f"robot {self.robot!r}")

    def select(self, task: str, timeout: float | None = None) -> protocol.SelectReply:
        """Switch the robot to ``task`` (a task name, a digest or an unambiguous digest prefix);
        returns the acknowledgement (digest, select time).

        A digest prefix is resolved to the full digest first (:meth:`resolve`), never sent as
        a task name; an unknown task's error names the robot's closest task names.

        :raises ConfigError: a digest prefix that cannot be resolved.
        :raises ServiceError: error reply (e.g. ``unknown_task``) or no reply in time.
        """
        target = self.resolve(task, timeout=timeout)
        try:
            return self.client.select(target, timeout=timeout)
        except protocol.RemoteUnknownTask as e:
            hint = self._suggestion(target, timeout)
            if not hint:
                raise
            raise protocol.RemoteUnknownTask(e.message + hint) from None

    def _suggestion(self, task: str, timeout: float | None) -> str:
        try:
            return suggest_tasks(task, self.status(timeout=timeout).tasks)
        except protocol.ServiceError as e:
            logger.debug("no task suggestions: %s", e)
            return ""

    def prefetch(self, tasks: list[str] | tuple[str, ...], timeout: float | None = None) -> protocol.PrefetchReply:
        """Load and verify ``tasks`` (task names, digests or digest prefixes) into the robot's adapter
        cache; the active task does not change (:meth:`policylib.serve.client.PolicyClient.prefetch`).

        :raises ConfigError: a digest prefix that cannot be resolved.
        :raises ServiceError: an error reply (a bad request) or no reply in time.
        """
        return self.client.prefetch([self.resolve(t, timeout=timeout) for t in tasks], timeout=timeout)

    def status(self, timeout: float | None = None) -> protocol.StatusReply:
        return self.client.status(timeout=timeout)

    def wait_ready(self, timeout: float = 30.0) -> protocol.StatusReply:
        return self.client.wait_ready(timeout=timeout)

    def run(
        self,
        plan: Plan,
        *,
        on_step: Callable[[StepResult], None] | None = None,
        on_event: Callable[[protocol.Event], None] | None = None,
    ) -> list[StepResult]:
        """Run every step of ``plan`` (``repeat`` times); returns one result per step run.

        A select that fails raises (the plan stops); a step that times out is recorded as
        ``timeout`` and the plan goes on.
        """
        events: queue.Queue[protocol.Event] = queue.Queue()

        def _on_event(ev: protocol.Event) -> None:
            events.put(ev)
            if on_event is not None:
                on_event(ev)

        sub = self.client.subscribe_events(_on_event)
        results: list[StepResult] = []
        steps = plan.sequence()
        try:
            for i, step in enumerate(steps):
                following = steps[i + 1].task if plan.prefetch and i + 1 < len(steps) else None
                r = self._run_step(step, events, following)
                results.append(r)
                logger.info(
                    "step %s: %s after %.1f s (%d/%d successful episodes)",
                    step.task,
                    r.outcome,
                    r.elapsed_s,
                    r.successes,
                    r.episodes,
                )
                if on_step is not None:
                    on_step(r)
        finally:
            try:
                sub.undeclare()
            except Exception as e:
                logger.debug("undeclare events subscriber: %s", e)
        return results

    def _prefetch_next(self, task: str) -> dict[str, Any]:
        """Prefetch the next step's task: its result as a dict (never raises: the next select will tell)."""
        try:
            (r,) = self.prefetch([task]).results
        except Exception as e:  # a thread of its own: whatever goes wrong, the step gets a result
            logger.warning("could not prefetch %s on robot %s: %s", task, self.robot, e)
            return {"task": task, "ok": False, "error": str(e)}
        if not r.ok:
            logger.warning("could not prefetch %s on robot %s: %s: %s", task, self.robot, r.error, r.message)
        return r.model_dump(exclude_none=True)

    def _run_step(self, step: PlanStep, events: queue.Queue, following: str | None = None) -> StepResult:
        s0 = time.perf_counter()
        ack = self.select(step.task)
        round_trip_ms = (time.perf_counter() - s0) * 1e3
        ahead: queue.Queue[dict[str, Any]] | None = None
        if following is not None and following != step.task:  # load the next adapter while this step runs
            ahead = queue.Queue(1)
            threading.Thread(
                target=lambda: ahead.put(self._prefetch_next(following)), daemon=True, name="policylib-prefetch"
            ).start()
        t0 = time.monotonic()
        while True:  # reports from before the acknowledged select do not count
            try:
                events.get_nowait()
            except queue.Empty:
                break
        res = StepResult(
            task=step.task,
            adapter=ack.adapter,
            select_ms=ack.select_ms,
            cached=ack.cached,
            outcome="duration",
            elapsed_s=0.0,
            round_trip_ms=round_trip_ms,
        )
        deadline = t0 + step.deadline_s
        end_by_event = step.until is not None or step.episodes is not None
        seen: set[tuple[Any, Any]] = set()
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                by_duration = step.duration is not None and step.duration <= step.deadline_s
                res.outcome = "duration" if by_duration or not end_by_event else "timeout"
                break
            try:
                ev = events.get(timeout=min(left, 0.5))
            except queue.Empty:
                continue
            if ev.event != "episode" or ev.task != ack.task:
                continue
            extra = ev.model_extra or {}
            key = (extra.get("run"), extra.get("episode"))
            if key[0] is not None and key[1] is not None:  # one report per controller run and episode
                if key in seen:
                    continue
                seen.add(key)
            success = bool(extra.get("success", False))
            res.episodes += 1
            res.successes += int(success)
            res.reports.append({"success": success, **{k: v for k, v in extra.items() if k != "success"}})
            if step.until == "success" and success:
                res.outcome = "success"
                break
            if step.episodes is not None and res.episodes >= step.episodes:
                res.outcome = "episodes"
                break
        res.elapsed_s = time.monotonic() - t0
        if ahead is not None:  # the next select waits for it: then it is a cache hit
            res.prefetch = ahead.get()
        return res
