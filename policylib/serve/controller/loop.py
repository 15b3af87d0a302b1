"""The fail-safe control loop: one request per period, judged against the deadline, the fallback, SAFE_STOP."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from policylib.errors import ProtocolError, ServiceError, ServiceTimeout
from policylib.serve import protocol
from policylib.serve.controller.config import Env, Episode, FailSafe, State, Verdict
from policylib.spec import EPISODE_STEPS

__all__ = ["ControlLoop", "run_episode"]

logger = logging.getLogger(__name__)

_COUNTER = {
    Verdict.LATE: "late",
    Verdict.STALE: "stale",
    Verdict.SWITCHED: "stale",
    Verdict.NONFINITE: "nonfinite",
    Verdict.TIMEOUT: "timeouts",
    Verdict.ERROR: "errors",
}


def _deadline_client(client: Any, deadline: float) -> Any:
    """A client whose act waits at most ``deadline`` seconds: a second querier on ``client``'s session."""
    if not hasattr(client, "session"):
        return client  # not a PolicyClient: its own timeout applies, late replies are still discarded
    from policylib.serve.client import PolicyClient

    return PolicyClient(
        client.robot,
        session=client.session,
        timeout=deadline,
        spin_us=client.spin_s * 1e6,
        act_dim=getattr(client, "act_dim", None),
    )


class ControlLoop:
    """The fail-safe control loop of one robot (see the module docstring and ``docs/controller.md``).

    :param client: a :class:`~policylib.serve.client.PolicyClient`; acts go through a second
        querier on its session whose timeout is the deadline, events through the client.
    :param failsafe: rate, deadline, K, M, reset mode and fallback (default :class:`FailSafe`).
    :param on_tick: called after every request as ``on_tick(verdict, rtt_s, state)`` (``rtt_s`` is
        ``None`` when no reply came).
    :ivar state: :attr:`State.RUNNING` or :attr:`State.SAFE_STOP` (kept across episodes).
    """

    def __init__(
        self,
        client: Any,
        failsafe: FailSafe | None = None,
        *,
        on_tick: Callable[[Verdict, float | None, State], None] | None = None,
    ) -> None:
        self.client = client
        self.failsafe = failsafe if failsafe is not None else FailSafe()
        self.deadline = self.failsafe.deadline
        self.on_tick = on_tick
        self.state = State.RUNNING
        self._act = _deadline_client(client, self.deadline)
        self._seq = 0
        self._rtt: float | None = None  # round trip of the last request's reply (None: no reply)
        self._streak = 0  # consecutive misses (RUNNING) or good replies (SAFE_STOP)
        self._stopped_at = 0.0  # perf_counter when SAFE_STOP was entered, or last accounted
        self._stop_began = 0.0  # perf_counter when the current SAFE_STOP was entered
        self._reset = threading.Event()
        #: the hold action of the served base's action space (what the ``HOLD`` fallback executes):
        #: set by :meth:`run_episode`'s ``hold``; else zeros the size of the last executed action
        self.hold: np.ndarray | None = None
        self._hold_given = False  # the hold came from the base's action space: replies must have its size

    def reset(self) -> None:
        """The operator's reset: leave SAFE_STOP at the next period (any thread may call it)."""
        self._reset.set()

    def close(self) -> None:
        """Close the act querier's client (the shared session stays open)."""
        if self._act is not self.client:
            self._act.close()

    # -- one request ---------------------------------------------------------------------
    def _request(self, ep: Episode, obs: Any) -> tuple[Verdict, Any, float]:
        """Send one act and judge its reply.

        :return: the verdict, the action (``OK`` only) and its age in seconds (from the
            request to this check, which is the last one before it is executed).
        """
        self._seq += 1
        seq = self._seq
        ep.acts += 1
        self._rtt = None
        clock = time.perf_counter
        t0 = clock()
        try:
            r = self._act.act(obs, task=ep.task, seq=seq)
        except protocol.RemoteTaskMismatch:
            return Verdict.SWITCHED, None, 0.0
        except protocol.RemoteBadPolicy:
            return Verdict.NONFINITE, None, 0.0
        except ServiceTimeout:
            return Verdict.TIMEOUT, None, 0.0
        except (ServiceError, ProtocolError) as e:
            logger.debug("act %d: %s", seq, e)
            return Verdict.ERROR, None, 0.0
        self._rtt = clock() - t0
        ep.latency_s.append(self._rtt)
        if r.task != ep.task or (ep.adapter is not None and r.adapter != ep.adapter):
            logger.info("act %d answered by %s (%s) during an episode of %s", seq, r.task, r.adapter, ep.task)
            return Verdict.SWITCHED, None, 0.0
        if r.seq != seq:
            return Verdict.STALE, None, 0.0
        a = r.action
        if self.hold is not None and self._hold_given and a.shape != self.hold.shape:
            logger.debug("act %d: an action of shape %s, the action space has %s", seq, a.shape, self.hold.shape)
            return Verdict.ERROR, None, 0.0
        if not np.isfinite(a).all():
            return Verdict.NONFINITE, None, 0.0
        age = clock() - t0
        if age > self.deadline:
            return Verdict.LATE, None, age
        if ep.adapter is None:
            ep.adapter = r.adapter  # acknowledged by the first reply
        if self.hold is None or (not self._hold_given and self.hold.shape != a.shape):
            self.hold = np.zeros(a.shape, np.float32)  # a base that did not say its action space
        return Verdict.OK, a, age

    def _count(self, ep: Episode, verdict: Verdict) -> None:
        if verdict is not Verdict.OK:
            ep.misses += 1
            name = _COUNTER[verdict]
            setattr(ep, name, getattr(ep, name) + 1)
        if self.on_tick is not None:
            self.on_tick(verdict, self._rtt, self.state)

    # -- state changes -------------------------------------------------------------------
    def _publish(self, event: str, **fields: Any) -> None:
        publish = getattr(self.client, "publish_event", None)
        if publish is None:
            return
        try:
            publish(event, **fields)
        except Exception as e:  # the loop never stops for an event
            logger.debug("could not publish %s: %s", event, e)

    def _enter_safe_stop(self, ep: Episode, verdict: Verdict) -> None:
        self.state = State.SAFE_STOP
        self._streak = 0
        self._reset.clear()  # an operator's reset applies to a SAFE_STOP in force
        self._stopped_at = self._stop_began = time.perf_counter()
        ep.safe_stops += 1
        logger.warning(
            "SAFE_STOP after %d consecutive misses (last: %s) in an episode of %s",
            self.failsafe.miss_limit,
            verdict.value,
            ep.task,
        )
        self._publish(
            "safe_stop", task=ep.task, adapter=ep.adapter, misses=self.failsafe.miss_limit, reason=verdict.value
        )

    def _account_safe_stop(self, ep: Episode) -> None:
        now = time.perf_counter()
        ep.safe_stop_s += now - self._stopped_at
        self._stopped_at = now

    def _leave_safe_stop(self, ep: Episode, by: str) -> None:
        self._account_safe_stop(ep)
        self.state = State.RUNNING
        self._streak = 0
        stopped = time.perf_counter() - self._stop_began
        logger.warning("resumed after %.3f s in SAFE_STOP (%s) in an episode of %s", stopped, by, ep.task)
        self._publish("resumed", task=ep.task, adapter=ep.adapter, safe_stop_s=round(stopped, 4), by=by)

    # -- one period ----------------------------------------------------------------------
    def _safe_stop_tick(self, ep: Episode, obs: Any) -> Verdict | None:
        """One period in SAFE_STOP: probe (``auto``) or wait for the operator; nothing is executed.

        :return: the probe's verdict (``None`` when no probe was sent).
        """
        if self._reset.is_set():
            self._reset.clear()
            self._leave_safe_stop(ep, "operator")
            return None
        if self.failsafe.reset != "auto":
            self._account_safe_stop(ep)
            return None
        verdict, _, _ = self._request(ep, obs)
        self._count(ep, verdict)
        self._streak = self._streak + 1 if verdict is Verdict.OK else 0
        if self._streak >= self.failsafe.resume_after:
            self._leave_safe_stop(ep, "replies")
        else:
            self._account_safe_stop(ep)
        return verdict

    def _running_tick(self, ep: Episode, obs: Any) -> tuple[Verdict, np.ndarray | None]:
        """One period while RUNNING: the action to execute (``None``: the episode was interrupted)."""
        verdict, action, age = self._request(ep, obs)
        self._count(ep, verdict)
        if verdict is Verdict.SWITCHED:
            return verdict, None
        if verdict is Verdict.OK:
            self._streak = 0
            ep.executed.append((self._seq, "policy", age))
            return verdict, action
        ep.fallbacks += 1
        ep.executed.append((self._seq, "fallback", 0.0))
        self._streak += 1
        action = self.failsafe.fallback_action(obs, self.hold)
        if self._streak >= self.failsafe.miss_limit:
            self._enter_safe_stop(ep, verdict)
        return verdict, action

    # -- one episode ---------------------------------------------------------------------
    def run_episode(
        self,
        env: Env,
        task: str,
        *,
        adapter: str | None = None,
        max_steps: int = EPISODE_STEPS,
        stop: threading.Event | None = None,
        hold: Any = None,
        success_return: float | None = None,
    ) -> Episode:
        """Run one episode of ``task`` on ``env`` (reset here), at the loop's rate.

        It ends at success (``info["success"]`` or ``info["is_success"]`` reaching 1), at
        ``terminated``/``truncated``, after ``max_steps`` executed actions, when ``stop`` is set
        (after the current period), when a task switch interrupts it, or after ``abort_after_s``
        in one SAFE_STOP.

        :param adapter: the adapter acknowledged for the episode (``status``); default: the
            first reply's.
        :param hold: the hold action of the base's action space (from ``status``: what the
            ``HOLD`` fallback executes); default: the loop's last one, or Meta-World's zeros.
        :param success_return: success is the episode's return reaching this (the episode then
            runs to its end), instead of an ``info`` key.
        :raises ConfigError: a callable fallback returned an unusable action.
        :return: the episode and its counters.
        """
        ep = Episode(task, adapter=adapter)
        if hold is not None:
            self.hold, self._hold_given = np.asarray(hold, np.float32), True
        obs, _ = env.reset()
        fs, clock = self.failsafe, time.perf_counter
        period, deadline = fs.period_s, self.deadline
        if self.state is State.SAFE_STOP:
            self._stopped_at = clock()
        next_t = clock()
        while ep.steps < max_steps and not (stop is not None and stop.is_set()):
            now = clock()
            if next_t > now:
                time.sleep(next_t - now)
            elif period and now - next_t >= period:
                ep.overruns += int((now - next_t) // period)
                next_t = now
            start = next_t if period else clock()
            if self.state is State.SAFE_STOP:
                if self._safe_stop_tick(ep, obs) is Verdict.SWITCHED:  # the next episode probes the new task
                    ep.interrupted = True
                    break
                if fs.abort_after_s is not None and self.state is State.SAFE_STOP:
                    if clock() - self._stop_began > fs.abort_after_s:
                        ep.aborted = True
                        break
                next_t = start + max(period, deadline)
                continue
            verdict, action = self._running_tick(ep, obs)
            if action is None:
                ep.interrupted = True
                break
            obs, reward, terminated, truncated, info = env.step(action)
            ep.steps += 1
            ep.episode_return += float(reward)
            # at a rate: one period; free-running: at once, or after the deadline on a miss
            next_t = start + (period or (0.0 if verdict is Verdict.OK else deadline))
            if success_return is None and _info_success(info):
                ep.success = True
                break
            if terminated or truncated:
                break
        if success_return is not None:
            ep.success = ep.episode_return >= success_return
        if self.state is State.SAFE_STOP:
            self._account_safe_stop(ep)
        return ep


def _info_success(info: dict[str, Any]) -> bool:
    """``info["success"]`` (Meta-World) or ``info["is_success"]`` (Gymnasium-Robotics) reached 1."""
    v = info.get("success", info.get("is_success", 0.0))
    return float(v) >= 1.0


def run_episode(
    env: Env,
    client: Any,
    task: str,
    max_steps: int = EPISODE_STEPS,
    stop: threading.Event | None = None,
    failsafe: FailSafe | None = None,
) -> Episode:
    """Run one episode of ``task`` on ``env`` with a new :class:`ControlLoop` (see :meth:`ControlLoop.run_episode`).

    :param failsafe: rate, deadline and fail-safe settings (default: free-running, 100 ms deadline).
    :return: the episode.
    """
    loop = ControlLoop(client, failsafe)
    try:
        return loop.run_episode(env, task, max_steps=max_steps, stop=stop)
    finally:
        loop.close()
