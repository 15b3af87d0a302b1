"""The fail-safe controller's settings, states, verdicts and per-episode report.

:class:`FailSafe` holds the rate, the deadline, K, M, the reset mode and the fallback;
:class:`State` and :class:`Verdict` name the loop's states and what became of one act
request; :class:`Episode` is what one episode did (``docs/controller.md``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Protocol

import numpy as np

from policylib.errors import ConfigError
from policylib.spec import ACT_DIM
from policylib.stats import Percentiles, percentiles

__all__ = [
    "FREE_RUN_DEADLINE_S",
    "HOLD",
    "MISS_LIMIT",
    "RESETS",
    "RESUME_AFTER",
    "Env",
    "Episode",
    "FailSafe",
    "State",
    "Verdict",
]

#: The hold fallback: a zero action (Meta-World's arm takes a delta position, so it stays put).
#: As a :class:`FailSafe`'s fallback it means the hold action of the served base's action space
#: (:meth:`policylib.family.Box.hold`: zero, moved into the bounds), of whatever size that space has.
HOLD: tuple[float, ...] = (0.0,) * ACT_DIM
#: Step deadline of a loop without a rate (``hz=None``), seconds.
FREE_RUN_DEADLINE_S = 0.1
#: Consecutive misses that enter SAFE_STOP (K), by default.
MISS_LIMIT = 5
#: Consecutive good replies that leave SAFE_STOP with ``reset="auto"`` (M), by default.
RESUME_AFTER = 10
RESETS = ("auto", "operator")
#: The fail-safe counters of an :class:`Episode` that its ``episode`` event carries, in order.
_EPISODE_COUNTERS = "acts misses late stale nonfinite timeouts errors fallbacks safe_stops safe_stop_s overruns".split()


class State(str, Enum):
    """The loop's state: stepping the environment, or stopped until the server answers again."""

    RUNNING = "running"
    SAFE_STOP = "safe_stop"


class Verdict(str, Enum):
    """What became of one act request."""

    OK = "ok"  # an action that may be executed
    TIMEOUT = "timeout"  # no reply by the deadline (or no server)
    LATE = "late"  # a reply after the deadline
    STALE = "stale"  # a reply for another seq
    SWITCHED = "switched"  # another task or adapter serves (task_mismatch, or the reply says so)
    NONFINITE = "nonfinite"  # a non-finite action, or the server's bad_policy
    ERROR = "error"  # any other error reply, or a malformed reply


class Env(Protocol):
    """What a controller needs of an environment (a Gymnasium ``Env`` has it)."""

    def reset(self) -> tuple[Any, dict[str, Any]]: ...

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class FailSafe:
    """How a :class:`ControlLoop` runs and fails safe.

    :param hz: control rate; ``None`` runs as fast as the environment and the replies allow
        (simulations, the demo), with misses and probes paced at the deadline.
    :param deadline_s: how long a step waits for its action; default one period (or
        :data:`FREE_RUN_DEADLINE_S` without ``hz``). At most one period.
    :param miss_limit: consecutive misses that enter SAFE_STOP (K).
    :param resume_after: consecutive good replies that leave SAFE_STOP (M), with ``reset="auto"``.
    :param reset: ``auto`` (leave SAFE_STOP once replies resume) or ``operator`` (only on
        :meth:`ControlLoop.reset`).
    :param fallback: the action executed on a miss: :data:`HOLD` (the hold action of the
        served base's action space), another fixed action, or a callable ``fallback(obs) -> action``.
    :param abort_after_s: end the episode (``aborted``) after this long in one SAFE_STOP;
        ``None``: wait (for the replies, or the operator, or the caller's ``stop``).
    :param act_dim: the size of a fixed ``fallback`` (the action size of the base served; default
        Meta-World's). :data:`HOLD` takes the size of the base's action space whatever this is.
    :raises ConfigError: a value out of range.
    """

    hz: float | None = None
    deadline_s: float | None = None
    miss_limit: int = MISS_LIMIT
    resume_after: int = RESUME_AFTER
    reset: str = "auto"
    fallback: Sequence[float] | Callable[[Any], Any] = HOLD
    abort_after_s: float | None = None
    act_dim: int = ACT_DIM

    def __post_init__(self) -> None:
        if self.hz is not None and not (math.isfinite(self.hz) and self.hz > 0):
            raise ConfigError(f"hz must be a positive number, got {self.hz}")
        if self.deadline_s is not None and not (math.isfinite(self.deadline_s) and self.deadline_s > 0):
            raise ConfigError(f"the deadline must be a positive number of seconds, got {self.deadline_s}")
        if self.hz is not None and self.deadline_s is not None and self.deadline_s > 1.0 / self.hz * (1 + 1e-9):
            raise ConfigError(f"the deadline ({self.deadline_s * 1e3:g} ms) must fit in one period at {self.hz:g} Hz")
        if self.miss_limit < 1 or self.resume_after < 1:
            raise ConfigError(f"miss_limit and resume_after must be >= 1, got {self.miss_limit}, {self.resume_after}")
        if self.reset not in RESETS:
            raise ConfigError(f"reset must be one of {', '.join(RESETS)}, got {self.reset!r}")
        if self.abort_after_s is not None and not self.abort_after_s > 0:
            raise ConfigError(f"abort_after_s must be > 0, got {self.abort_after_s}")
        if not callable(self.fallback):
            a = np.asarray(self.fallback, np.float64)
            if a.shape != (self.act_dim,) or not np.isfinite(a).all():
                raise ConfigError(f"the fallback action must be {self.act_dim} finite numbers, got {self.fallback!r}")

    @property
    def period_s(self) -> float:
        """Seconds per control period (0 without ``hz``)."""
        return 1.0 / self.hz if self.hz else 0.0

    @property
    def deadline(self) -> float:
        """The step deadline in seconds."""
        return float(self.deadline_s) if self.deadline_s is not None else (self.period_s or FREE_RUN_DEADLINE_S)

    def fallback_action(self, obs: Any, hold: Sequence[float] | None = None) -> np.ndarray:
        """The fallback for ``obs`` (float32, as many values as the action space has).

        :param hold: the hold action of the served base's action space (what :data:`HOLD`
            stands for; default: Meta-World's, :data:`~policylib.spec.ACT_DIM` zeros). A fixed
            or callable fallback must have its size.
        :raises ConfigError: the fallback has another size, or a non-finite value.
        """
        if self.fallback is HOLD:
            return np.asarray(HOLD if hold is None else hold, np.float32)
        n = self.act_dim if hold is None else len(hold)
        a = np.asarray(self.fallback(obs) if callable(self.fallback) else self.fallback, np.float32)
        if a.shape != (n,) or not np.isfinite(a).all():
            raise ConfigError(f"the fallback must give {n} finite values (the action size), got {a!r}")
        return a


@dataclass
class Episode:
    """One episode run with actions from the service, and what the fail-safe did.

    :ivar task: the task executed.
    :ivar adapter: the adapter acknowledged for the episode (by ``status`` or the first reply).
    :ivar success: ``info["success"]`` (or ``info["is_success"]``) reached 1 (the episode stops
        there), or, with a return threshold, the episode's return reached it.
    :ivar episode_return: the sum of the environment's rewards.
    :ivar steps: actions executed (the policy's and fallbacks).
    :ivar interrupted: a task switch ended it; it does not count.
    :ivar aborted: it stayed in SAFE_STOP longer than ``abort_after_s``; it does not count.
    :ivar acts: act requests sent (steps and SAFE_STOP probes).
    :ivar misses: requests without a usable action by the deadline.
    :ivar late, stale, nonfinite, timeouts, errors: the misses by cause (``stale`` includes
        replies for another task or adapter).
    :ivar fallbacks: fallback actions executed.
    :ivar safe_stops: times it entered SAFE_STOP.
    :ivar safe_stop_s: seconds spent in SAFE_STOP.
    :ivar overruns: periods skipped because a step (act + environment) took longer than one.
    :ivar latency_s: round trip of each reply received, on time or not (seconds).
    :ivar executed: ``(seq, source, age_s)`` of each executed action: source ``policy`` (age: from
        the request to the execution) or ``fallback`` (age 0).
    """

    task: str
    adapter: str | None = None
    success: bool = False
    episode_return: float = 0.0
    steps: int = 0
    interrupted: bool = False
    aborted: bool = False
    acts: int = 0
    misses: int = 0
    late: int = 0
    stale: int = 0
    nonfinite: int = 0
    timeouts: int = 0
    errors: int = 0
    fallbacks: int = 0
    safe_stops: int = 0
    safe_stop_s: float = 0.0
    overruns: int = 0
    latency_s: list[float] = field(default_factory=list)
    executed: list[tuple[int, str, float]] = field(default_factory=list)

    @property
    def latency_ms(self) -> Percentiles:
        """p50/p99 of the act round trips, in ms."""
        return percentiles(self.latency_s, 1e3)

    def counters(self) -> dict[str, Any]:
        """The fail-safe counters and act p50/p99 (ms), as the ``episode`` event carries them."""
        p = self.latency_ms
        counts = {name: getattr(self, name) for name in _EPISODE_COUNTERS}
        return {**counts, "safe_stop_s": round(self.safe_stop_s, 4), "act_p50_ms": p["p50"], "act_p99_ms": p["p99"]}
