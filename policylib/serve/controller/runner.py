"""The episode runner: follow the active task, one environment per task, report each counted episode."""

from __future__ import annotations

import logging
import secrets
import threading
import time
from collections.abc import Callable
from typing import Any

from policylib.errors import ServiceTimeout
from policylib.family import Box
from policylib.serve import protocol
from policylib.serve.controller.config import Env, Episode, FailSafe, State, Verdict
from policylib.serve.controller.loop import ControlLoop
from policylib.spec import EPISODE_STEPS

__all__ = ["Controller"]

logger = logging.getLogger(__name__)


class Controller:
    """Runs episodes of the active task (or of ``task`` once it is active), one environment
    per task, through one :class:`ControlLoop`, and reports each counted episode on the
    robot's ``events``.

    :param client: a :class:`~policylib.serve.client.PolicyClient`.
    :param make_env: builds the environment of a task (called once per task).
    :param task: execute only this task (wait until it is active); default: follow the active task.
    :param max_steps: most actions per episode.
    :param wait_timeout: seconds :meth:`episode` waits for a task to be active (``None``: no limit).
    :param interval: seconds between two ``status`` reads while waiting.
    :param failsafe: the loop's rate and fail-safe settings (default: free-running, see :class:`FailSafe`).
    :param on_tick: passed to the :class:`ControlLoop`.
    :param success_return: an episode succeeds when its return reaches this (a family whose
        environments report no ``info["success"]``); default: ``info["success"]``/``info["is_success"]``.
    :ivar loop: the control loop (its ``state``, :meth:`ControlLoop.reset`).
    :ivar latency: act round trips (seconds) per task, interrupted episodes included.
    :ivar acts: act requests sent per task, interrupted episodes included.
    :ivar results: success of each counted episode per task.
    :ivar interrupted: episodes dropped because of a task switch.
    :ivar aborted: episodes dropped after too long in SAFE_STOP.
    :ivar totals: the counters of :meth:`Episode.counters` summed over every episode (``acts``,
        ``misses``, ...; no percentiles).
    """

    def __init__(
        self,
        client: Any,
        make_env: Callable[[str], Env],
        *,
        task: str | None = None,
        max_steps: int = EPISODE_STEPS,
        wait_timeout: float | None = None,
        interval: float = 0.05,
        failsafe: FailSafe | None = None,
        on_tick: Callable[[Verdict, float | None, State], None] | None = None,
        success_return: float | None = None,
    ) -> None:
        self.client, self.make_env, self.task = client, make_env, task
        self.success_return = success_return
        self.max_steps, self.wait_timeout, self.interval = max_steps, wait_timeout, interval
        self.loop = ControlLoop(client, failsafe, on_tick=on_tick)
        self.envs: dict[str, Env] = {}
        self.latency: dict[str, list[float]] = {}
        self.acts: dict[str, int] = {}
        self.results: dict[str, list[bool]] = {}
        self.interrupted = self.aborted = self.episodes = 0
        #: this controller's id in its ``episode`` events (with ``episode``, a report's identity)
        self.run_id = secrets.token_hex(6)
        self.totals: dict[str, float] = {}

    def _wait_active(self, stop: threading.Event | None) -> protocol.StatusReply | None:
        deadline = None if self.wait_timeout is None else time.monotonic() + self.wait_timeout
        while stop is None or not stop.is_set():
            st = self.client.status()
            active = st.active_task
            if active is not None and (self.task is None or active == self.task):
                return st
            if deadline is not None and time.monotonic() > deadline:
                raise ServiceTimeout(
                    f"waited {self.wait_timeout:g} s for {self.task or 'any task'} to be active (active: {active})"
                )
            time.sleep(self.interval)
        return None

    def episode(self, stop: threading.Event | None = None) -> Episode | None:
        """Run one episode of the active task (pinned to the adapter ``status`` names) and report it.

        Interrupted and aborted episodes are counted in :attr:`interrupted` / :attr:`aborted`,
        not reported.

        :param stop: ends the wait, or the episode after its current period, when set.
        :raises ServiceError: a ``status`` error reply, or no ``status`` reply in time.
        :return: the episode, or ``None`` when ``stop`` was set before one started.
        """
        st = self._wait_active(stop)
        if st is None:
            return None
        task = st.active_task
        if task not in self.envs:
            self.envs[task] = self.make_env(task)
        ep = self.loop.run_episode(
            self.envs[task],
            task,
            adapter=st.adapter,
            max_steps=self.max_steps,
            stop=stop,
            hold=_hold(st),
            success_return=self.success_return,
        )
        self.latency.setdefault(task, []).extend(ep.latency_s)
        self.acts[task] = self.acts.get(task, 0) + ep.acts
        counters = ep.counters()
        for k, v in counters.items():
            if not k.startswith("act_p"):
                self.totals[k] = self.totals.get(k, 0) + v
        if ep.interrupted or ep.aborted:
            self.interrupted += ep.interrupted
            self.aborted += ep.aborted
            logger.info(
                "episode of %s %s after %d steps", task, "interrupted" if ep.interrupted else "aborted", ep.steps
            )
            return ep
        self.episodes += 1
        self.results.setdefault(task, []).append(ep.success)
        self.client.publish_event(
            "episode",
            task=task,
            success=ep.success,
            steps=ep.steps,
            episode_return=round(ep.episode_return, 4),
            episode=self.episodes,
            run=self.run_id,
            adapter=ep.adapter,
            **counters,
        )
        logger.info(
            "episode %d %s: %s in %d steps (act p50 %.3f ms, p99 %.3f ms; %d misses, %d fallbacks, %d safe stops)",
            self.episodes,
            task,
            "success" if ep.success else "failure",
            ep.steps,
            counters["act_p50_ms"],
            counters["act_p99_ms"],
            ep.misses,
            ep.fallbacks,
            ep.safe_stops,
        )
        return ep

    def close(self) -> None:
        """Close every environment and the loop's act querier."""
        for env in self.envs.values():
            env.close()
        self.envs.clear()
        self.loop.close()

    def __enter__(self) -> Controller:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _hold(st: protocol.StatusReply) -> tuple[float, ...] | None:
    """The hold action of the action space a ``status`` reply names (``None`` from a server that names none)."""
    n = getattr(st, "act_dim", None)
    if n is None:
        return None
    low = getattr(st, "action_low", None) or [None] * n
    high = getattr(st, "action_high", None) or [None] * n
    return Box(n, tuple(low), tuple(high)).hold()
