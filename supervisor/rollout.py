"""Fleet rollout: select a task on many robots at once, or canaries first.

::

    from supervisor.rollout import FleetSupervisor

    with FleetSupervisor(config) as fleet:
        acks = fleet.select("drawer-open-v3", fleet.serving())        # every serving robot
        report = fleet.rollout("drawer-open-v3", ["r1", "r2", "r3"], canaries=1, until_success=2)
        report.ok, report.canaries, [a.source for a in report.acks]

:meth:`FleetSupervisor.select` sends the selects concurrently over one session and returns one
:class:`RobotAck` per robot: the digest, the select time, and whether the adapter was fetched from
the registry, already in the robot's cache, or loaded from its store; or the error.

:meth:`FleetSupervisor.rollout` selects on the canaries first and waits for their acks, and
with ``until_success`` for that many successful ``episode`` reports of the task from each canary
(within ``window_s``; a report delivered again, the same controller ``run`` and ``episode``, counts
once, as in a plan's ``until: success`` step); with ``max_errors``, a canary whose error count grows by more than that
over the window fails too. If a canary fails, every canary that took the new adapter is put back on the
adapter it served before (a select by digest), and the rollout stops: the other robots are
never touched. Otherwise it selects on the rest.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from typing import Any

import zenoh

from policylib.errors import ConfigError, ServiceError
from policylib.serve import protocol, zconfig
from policylib.serve.client import PolicyClient, serving_robots, subscribe_events

logger = logging.getLogger(__name__)

__all__ = ["FleetSupervisor", "RobotAck", "RobotPrefetch", "RolloutReport", "parse_robots"]


def parse_robots(text: str) -> list[str]:
    """``"r1,r2, r3"`` as robot ids (each valid, no repeats).

    :raises ConfigError: an empty list, an invalid id or a repeated one.
    """
    ids = [r.strip() for r in text.split(",") if r.strip()]
    if not ids:
        raise ConfigError("--robots names no robot")
    for r in ids:
        try:
            protocol.validate_robot(r)
        except protocol.BadRequest as e:
            raise ConfigError(str(e)) from None
    if len(set(ids)) != len(ids):
        raise ConfigError(f"a robot is named twice in {text!r}")
    return ids


@dataclass
class RobotAck:
    """One robot's answer to a select (or its error)."""

    robot: str
    ok: bool
    task: str | None = None
    adapter: str | None = None
    select_ms: float | None = None
    cached: bool = False
    fetched: bool = False
    registry: str | None = None
    previous: str | None = None
    error: str | None = None

    @property
    def source(self) -> str:
        """``fetched`` (from the registry), ``cached`` (in the robot's adapter cache) or ``loaded`` (its store)."""
        return "fetched" if self.fetched else "cached" if self.cached else "loaded"

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "source": self.source if self.ok else None}


@dataclass
class RobotPrefetch:
    """One robot's answer to a prefetch: a result per task (digest and source, or the error's code),
    and its active task and adapter after it (unchanged); or the error of the whole request."""

    robot: str
    results: list[protocol.PrefetchResult] = field(default_factory=list)
    active_task: str | None = None
    adapter: str | None = None
    error: str | None = None

    @property
    def ok(self) -> bool:
        """The robot answered and prefetched every task."""
        return self.error is None and all(r.ok for r in self.results)

    def to_json(self) -> dict[str, Any]:
        return {
            "robot": self.robot,
            "ok": self.ok,
            "results": [r.model_dump() for r in self.results],
            "active_task": self.active_task,
            "adapter": self.adapter,
            "error": self.error,
        }


@dataclass
class RolloutReport:
    """What a rollout did: the canaries' and the rest's acks, and why it stopped if it did."""

    task: str
    canaries: list[str]
    rest: list[str]
    acks: list[RobotAck] = field(default_factory=list)
    restored: list[RobotAck] = field(default_factory=list)
    failure: str | None = None

    @property
    def ok(self) -> bool:
        """The canaries passed and every robot acknowledged."""
        return self.failure is None and all(a.ok for a in self.acks)

    def to_json(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "canaries": self.canaries,
            "rest": self.rest,
            "ok": self.ok,
            "failure": self.failure,
            "acks": [a.to_json() for a in self.acks],
            "restored": [a.to_json() for a in self.restored],
        }


class FleetSupervisor:
    """Selects on many robots over one zenoh session.

    :param config: the zenoh config (default :func:`policylib.serve.zconfig.client_config`).
    :param timeout: seconds to wait for each robot's acknowledgement (a fetch included).
    :param session: an open session to share (not closed by :meth:`close`).
    """

    def __init__(
        self, config: zenoh.Config | None = None, *, timeout: float = 60.0, session: zenoh.Session | None = None
    ) -> None:
        self._own = session is None
        self.session = session if session is not None else zconfig.open_session(config)
        self.timeout = float(timeout)

    def close(self) -> None:
        if self._own and not self.session.is_closed():
            self.session.close()

    def __enter__(self) -> FleetSupervisor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def serving(self) -> list[str]:
        """The robots that serve now (their liveliness tokens), sorted."""
        return serving_robots(self.session)

    def _client(self, robot: str) -> PolicyClient:
        return PolicyClient(robot, session=self.session, timeout=self.timeout)

    def select_one(self, robot: str, task: str) -> RobotAck:
        """Select ``task`` on one robot: its ack (with the adapter it served before), or its error."""
        client = self._client(robot)
        try:
            previous = client.status().adapter
            a = client.select(task)
        except ServiceError as e:
            return RobotAck(robot, False, task=task, error=str(e))
        return RobotAck(robot, True, a.task, a.adapter, a.select_ms, a.cached, a.fetched, a.registry, previous)

    def select(self, task: str, robots: Sequence[str]) -> list[RobotAck]:
        """Select ``task`` on every robot, concurrently; one ack (or error) per robot, in order."""
        if not robots:
            return []
        with ThreadPoolExecutor(max_workers=min(16, len(robots))) as pool:
            return list(pool.map(lambda r: self.select_one(r, task), robots))

    def prefetch(self, tasks: Sequence[str], robots: Sequence[str]) -> list[RobotPrefetch]:
        """Prefetch ``tasks`` on every robot, concurrently (no active task changes); one answer per robot, in order."""

        def one(robot: str) -> RobotPrefetch:
            try:
                reply = self._client(robot).prefetch(list(tasks))
            except ServiceError as e:
                return RobotPrefetch(robot, error=str(e))
            return RobotPrefetch(robot, list(reply.results), reply.active_task, reply.adapter)

        if not robots:
            return []
        with ThreadPoolExecutor(max_workers=min(16, len(robots))) as pool:
            return list(pool.map(one, robots))

    def errors_of(self, robots: Sequence[str]) -> dict[str, int]:
        """Each robot's error count (``status``); a robot that does not answer is left out."""
        out = {}
        for r in robots:
            try:
                out[r] = self._client(r).status().errors
            except ServiceError as e:
                logger.warning("no status from robot %s: %s", r, e)
        return out

    def rollout(
        self,
        task: str,
        robots: Sequence[str],
        *,
        canaries: int | Sequence[str] = 1,
        until_success: int = 0,
        window_s: float = 120.0,
        max_errors: int | None = None,
    ) -> RolloutReport:
        """Select ``task`` on canaries first, check them, then on the rest (see the module docstring).

        :param robots: every robot of the rollout (the canaries among them).
        :param canaries: how many of ``robots`` go first (the first ones), or their ids.
        :param until_success: successful episodes of ``task`` each canary must report.
        :param window_s: seconds the canaries have for them (and the window of ``max_errors``).
        :param max_errors: most new error replies a canary may send over the window (``None``: no check).
        :raises ConfigError: no canary, or canaries that are not among ``robots``.
        """
        robots = list(robots)
        chosen = robots[:canaries] if isinstance(canaries, int) else list(canaries)
        if not chosen or any(c not in robots for c in chosen):
            raise ConfigError(f"the canaries {chosen} must be a non-empty subset of the robots {robots}")
        report = RolloutReport(task, chosen, [r for r in robots if r not in chosen])
        successes = {c: 0 for c in chosen}
        lock, done = threading.Lock(), threading.Event()

        seen: set[tuple[Any, ...]] = set()

        def on_event(ev: protocol.Event) -> None:
            extra = ev.model_extra or {}
            if ev.event == "episode" and ev.robot in successes and ev.task == task and extra.get("success"):
                report_id = (ev.robot, extra.get("run"), extra.get("episode"))
                with lock:
                    if None not in report_id[1:]:  # one report per controller run and episode, as plan steps count
                        if report_id in seen:
                            return
                        seen.add(report_id)
                    successes[ev.robot] += 1
                    if all(n >= until_success for n in successes.values()):
                        done.set()

        sub = subscribe_events(self.session, on_event) if until_success else None
        try:
            errors_before = self.errors_of(chosen) if max_errors is not None else {}
            report.acks = self.select(task, chosen)
            report.failure = self._check_canaries(report, successes, done, until_success, window_s)
            if report.failure is None and max_errors is not None:
                if not until_success:
                    time.sleep(window_s)
                report.failure = _error_growth(errors_before, self.errors_of(chosen), max_errors)
        finally:
            if sub is not None:
                sub.undeclare()
        if report.failure is not None:
            logger.warning("canary failed (%s): restoring %s; %s untouched", report.failure, chosen, report.rest)
            report.restored = self._restore(report.acks)
            return report
        report.acks += self.select(task, report.rest)
        return report

    @staticmethod
    def _check_canaries(
        report: RolloutReport, successes: dict[str, int], done: threading.Event, until_success: int, window_s: float
    ) -> str | None:
        failed = [a for a in report.acks if not a.ok]
        if failed:
            return "; ".join(f"{a.robot}: {a.error}" for a in failed)
        if until_success and not done.wait(window_s):
            short = {r: n for r, n in successes.items() if n < until_success}
            return f"within {window_s:g} s, {until_success} successful episode(s) did not come from {short}"
        return None

    def _restore(self, acks: Sequence[RobotAck]) -> list[RobotAck]:
        """Put each canary that took the new adapter back on the adapter it served before."""
        back = [a for a in acks if a.ok and a.previous and a.previous != a.adapter]
        with ThreadPoolExecutor(max_workers=max(1, min(16, len(back)))) as pool:
            return list(pool.map(lambda a: self.select_one(a.robot, str(a.previous)), back))


def _error_growth(before: dict[str, int], after: dict[str, int], max_errors: int) -> str | None:
    grown = {r: after[r] - before[r] for r in before if r in after and after[r] - before[r] > max_errors}
    return f"error replies grew by more than {max_errors}: {grown}" if grown else None
