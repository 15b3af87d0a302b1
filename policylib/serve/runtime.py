"""The policy a robot serves: one active adapter over the frozen base, chosen by :meth:`Runtime.select`.

- The base and the adapter cache live in a :class:`~policylib.serve.fleet.Fleet`, shared by
  every robot of the process (a runtime made without one gets a fleet of its own): the base's
  actor weights exist once, read-only, and a cached adapter holds only its own tensors (LoRA
  ``A``/``B`` of the actor layers, normalization statistics). Every robot's active adapter is
  pinned in the cache.
- :meth:`Runtime.select` does everything that can fail (ref lookup, store read with digest
  check, validation against the base, building the actor, persisting the new active task)
  *before* one reference assignment makes the new policy active. A failure leaves the
  previous policy serving and the persisted state naming it. Each runtime has its own select
  lock: a select on one robot never waits for, or changes, another robot's.
- :meth:`Runtime.act` reads the active reference once, so an action is always computed
  entirely by one adapter; it runs only the actor (see :mod:`policylib.serve.actor`) and
  never returns a non-finite action (:class:`~policylib.errors.BadPolicyError` instead).

This module needs NumPy and the store, not torch: the serving process never imports it.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from adapters_store.fsio import atomic_write_text
from policylib.errors import BadObservation, BadPolicyError, NoActiveTask, StorageError, TaskMismatch
from policylib.serve.fleet import DEFAULT_CACHE_BYTES, CachedAdapter, Fleet, PreparedPolicy, find_base

logger = logging.getLogger(__name__)

#: Largest runtime state file read (one JSON line).
MAX_STATE_BYTES = 64 * 1024

__all__ = [
    "DEFAULT_CACHE_BYTES",
    "ActResult",
    "CachedAdapter",
    "Fleet",
    "PreparedPolicy",
    "Runtime",
    "SelectResult",
    "find_base",
]


@dataclass(frozen=True)
class SelectResult:
    """The outcome of :meth:`Runtime.select`: the active task, its adapter, the select time, a cache
    hit, and whether the persisted state names the task (``False`` without a ``state_file``, or
    after a persist failure that ``must_persist=False`` tolerated)."""

    task: str
    digest: str
    select_ms: float
    cached: bool
    persisted: bool = False


class ActResult(NamedTuple):
    """One action and the policy that computed it (a tuple: cheap on the hot path)."""

    action: np.ndarray
    task: str
    digest: str


class Runtime:
    """One robot's active policy over a shared base and adapter cache.

    What the robots of a process share (the store, the base and its sizes, the cache) is the
    :attr:`fleet`'s, read there: a runtime holds only its own active task and state.

    :param store: an :class:`adapters_store.Store` (ignored when ``fleet`` is given: the fleet's).
    :param base_digest: the base to hold; default: the only base in the store (ignored with ``fleet``).
    :param cache_bytes: byte budget of the adapter cache (ignored with ``fleet``).
    :param state_file: where the active task is persisted (restored on restart).
    :param merge: let the fleet fold LoRA into a folded copy of the actor weights after each select,
        in the background, where the fold rule says it pays (:data:`~policylib.serve.fleet.FOLD_MAX_ADAPTERS`;
        alone in its fleet, a runtime always folds: the fastest act, ~1.35 MB);
        ``False`` keeps applying the low-rank terms at act time over the shared base weights.
    :param verify: called as ``verify(task, adapter_digest, base_digest, prefer)`` before a
        select builds the policy; it raises to refuse the adapter (the trust policy:
        :meth:`policylib.serve.trustcheck.AdapterTrust.verify`), or returns the verified
        statement (``.statement.task``). A select by digest then serves the adapter as the
        statement's task (``prefer``, the task whose ref names it, when a statement covers
        it), never as a task no verified statement names. ``None``: no check.
    :param fleet: the base and cache shared with the process's other robots; default: a fleet of
        this runtime's own (closed by :meth:`close`).
    """

    def __init__(
        self,
        store=None,
        base_digest: str | None = None,
        *,
        cache_bytes: int = DEFAULT_CACHE_BYTES,
        state_file: Path | None = None,
        merge: bool = True,
        verify: Callable[[str, str, str], object] | None = None,
        fleet: Fleet | None = None,
    ) -> None:
        self._owns_fleet = fleet is None
        self.fleet = fleet if fleet is not None else Fleet(store, base_digest, cache_bytes=cache_bytes)
        self.verify = verify
        self.state_file = Path(state_file) if state_file else None
        self.merge = merge
        self._select_lock = threading.Lock()
        self._active: PreparedPolicy | None = None
        self._unmerged: PreparedPolicy | None = None  # the active adapter's policy of this runtime's own
        self._pending: str | None = None  # the digest being selected (pinned in the cache until the swap)
        self._obs_shape = (self.fleet.obs_dim,)
        self._zeros = np.zeros(self.fleet.obs_dim, np.float32)
        self._act_zeros = np.zeros(self.fleet.act_dim, np.float32)
        self.fleet.attach(self)

    def prefetch(self, task: str) -> tuple[str, str, bool]:
        """Verify a task's adapter as :meth:`select` would (the store's digest check, the base, the trust
        policy) and load it into the cache, without activating it: the next select of it is a cache hit.

        :param task: a task name or an adapter digest (or unambiguous digest prefix).
        :raises UnknownTask, AdapterError, IncompatibleAdapterError, UntrustedAdapterError: as :meth:`select`;
            nothing changes.
        :return: the task it serves as, its adapter digest, and whether it was in the cache already.
        """
        digest = str(self.fleet.store.resolve(task))
        name = self._served_as(task, digest)
        was_cached = self.fleet.is_cached(digest)
        entry = self.fleet.load(digest)
        return name or entry.task, digest, was_cached

    def pinned_digests(self) -> tuple[str, ...]:
        """The adapters the cache must keep for this robot: the active one and the one being selected."""
        p = self._active
        return tuple(d for d in (p.digest if p is not None else None, self._pending) if d is not None)

    # -- select / act ------------------------------------------------------------------
    def prepare(self, task: str, merge: bool | None = None) -> PreparedPolicy:
        """Build (but do not activate) the policy of ``task``; raises on any problem.

        :param merge: fold the LoRA terms into private weights (default: the runtime's ``merge``).
        """
        return self.fleet.build(task, self.fleet.store.resolve(task), self.merge if merge is None else merge)

    def select(self, task: str, *, must_persist: bool = True) -> SelectResult:
        """Make ``task`` active. On failure the previous task stays active and the error propagates.

        A select is a transaction: the new policy is prepared, then the new active task is
        persisted to ``state_file`` (one atomic write), and only then swapped in. So the
        persisted state always names the task that serves, and a select that cannot persist
        changes nothing.

        The swap installs the unmerged policy (shared base weights plus the adapter's
        low-rank terms: the cheapest to build). With ``merge``, the fleet's fold thread then
        swaps in the folded copy of the same adapter where the fold rule allows, if the task is
        still active: faster per action (results equal to float32 rounding). :meth:`settle`
        waits for it.

        :param task: a task name or an adapter digest (or unambiguous digest prefix). A digest makes
            the task whose ref points at it active (the result's ``task``), else the task its
            metadata names; the persisted state keeps the digest, so a restart serves that adapter.
        :param must_persist: ``True``: a failed persist raises :class:`StorageError` and the
            previous task keeps serving. ``False``: the task serves anyway and the failure is
            logged (``persisted`` is then ``False``): what ``policylib serve --task`` does at start.
        :raises StorageError: the state could not be written (a full disk, a read-only file system).
        :raises UnknownTask, AdapterError, IncompatibleAdapterError: the task's adapter cannot serve.
        :return: the outcome.
        """
        return self._select(task, "required" if must_persist else "best_effort")

    def _select(self, task: str, persist: str) -> SelectResult:
        """:meth:`select` with ``persist`` one of ``required``, ``best_effort``, ``skip`` (the state names it)."""
        t0 = time.perf_counter()
        with self._select_lock:
            try:
                digest = self._pending = str(self.fleet.store.resolve(task))
                name = self._served_as(task, digest)
                was_cached = self.fleet.is_cached(digest)
                name = name or self.fleet.load(digest).task  # an adapter no ref names: its metadata's task
                prepared = self.fleet.build(name, digest, merge=False)
                persisted = persist == "skip" and self.state_file is not None
                if persist != "skip":
                    persisted = self._persist(task, required=persist == "required")
                self._active = self._unmerged = prepared  # the swap: one reference assignment
            finally:
                self._pending = None
            select_ms = (time.perf_counter() - t0) * 1e3
            self.fleet.evict()  # the previous task is now evictable
        if any(rt.merge for rt in self.fleet.runtimes()):
            self.fleet.request_fold()  # this select may change what the other robots fold
        logger.info(
            "selected %s (%s) in %.3f ms%s", name, prepared.digest, select_ms, " (cached)" if was_cached else ""
        )
        return SelectResult(name, prepared.digest, select_ms, was_cached, persisted)

    def _served_as(self, task: str, digest: str) -> str | None:
        """The task a select of ``task`` (resolved to ``digest``) serves, after the trust policy's check.

        :raises UntrustedAdapterError: the trust policy refuses the adapter.
        """
        name = self._ref_task(task, digest)
        if self.verify is not None:
            signed = self.verify(task, digest, self.fleet.base_digest, name)
            if signed is not None:
                name = signed.statement.task  # a digest select serves the task a trusted statement names
        return name

    def _ref_task(self, requested: str, digest: str) -> str | None:
        """The task a select of ``requested`` serves: a task name as given; for a digest, the task whose
        ref points at it (the active task if it is one of several), or ``None`` when no ref does."""
        if not requested.lower().startswith("sha256:"):
            return requested
        tasks = sorted(self.fleet.store.tasks_for(digest))
        active = self._active.task if self._active is not None else None
        return active if active in tasks else (tasks[0] if tasks else None)

    # -- folded copies -----------------------------------------------------------------
    def apply_fold(self, folded: dict[str, PreparedPolicy]) -> None:
        """Serve the fleet's folded copy of the active adapter if there is one (and ``merge``), else unmerged.

        Called by the fleet's fold thread. The swap happens under the select lock and only while
        the adapter the runtime selected is still active.

        :param folded: digest -> folded policy, as the fold rule keeps them.
        """
        with self._select_lock:
            p, own = self._active, self._unmerged
            if p is None or own is None or p.digest != own.digest:
                return
            fold = folded.get(p.digest) if self.merge else None
            if fold is not None:
                if p.actor is not fold.actor:
                    self._active = PreparedPolicy(task=own.task, digest=own.digest, actor=fold.actor, lock=fold.lock)
            elif p is not own and p.actor.merged:
                self._active = own

    def settle(self, timeout: float | None = None) -> bool:
        """Wait until the fold thread has applied the fold rule to the latest select; True if it has."""
        return self.fleet.settle(timeout)

    def close(self) -> None:
        """Stop folding for this robot (it still acts, unmerged after its next select); a fleet of its own stops."""
        self.merge = False
        if self._owns_fleet:
            self.fleet.close()

    @property
    def active(self) -> PreparedPolicy | None:
        return self._active

    def own_nbytes(self) -> int:
        """The policy bytes this robot holds beyond what the fleet shares: its share of the folded copy
        it acts with (the copy's bytes over the robots that act with it), or 0 when it acts unmerged."""
        p = self._active
        if p is None or not p.actor.merged:
            return 0
        return p.actor.nbytes_private // max(1, self.fleet.fold_users(p.actor))

    def act(self, obs: np.ndarray, task: str | None = None) -> ActResult:
        """Deterministic action of the active task for one raw observation.

        :param task: if given, must equal the active task (the controller never executes
            another task's action).
        :raises NoActiveTask, TaskMismatch, BadObservation:
        :raises BadPolicyError: the policy computed a non-finite action (checked on every
            action, independently of the adapter's validation; the action is never returned).
        """
        action, p = self._compute(obs, task)
        s = float(action.dot(self._act_zeros))  # NaN/Inf anywhere makes the dot NaN
        if s != s:
            raise BadPolicyError(f"the policy of {p.task} ({p.digest}) computed a non-finite action; it is not sent")
        return ActResult(action=action, task=p.task, digest=p.digest)

    def _compute(self, obs: np.ndarray, task: str | None) -> tuple[np.ndarray, PreparedPolicy]:
        """The action of the active policy before its finite check, and that policy (:meth:`act` checks it).

        :raises NoActiveTask, TaskMismatch, BadObservation:
        """
        p = self.check(obs, task)
        with p.lock:
            action = p.actor.act_into(obs).copy()
        return action, p

    def check(self, obs: np.ndarray, task: str | None = None) -> PreparedPolicy:
        """The active policy, read once, after the checks of :meth:`act` on the request (the batched
        act path computes with it: :mod:`policylib.serve.batched`).

        :raises NoActiveTask, TaskMismatch, BadObservation:
        """
        p = self._active  # read once: the whole action comes from this policy
        if p is None:
            raise NoActiveTask("no task selected")
        if task is not None and task != p.task:
            raise TaskMismatch(f"active task is {p.task!r}, request is for {task!r}")
        if obs.shape != self._obs_shape:
            raise BadObservation(f"observation must have {self.fleet.obs_dim} values, got shape {obs.shape}")
        s = float(obs.dot(self._zeros))  # NaN/Inf anywhere makes the dot NaN
        if s != s:
            raise BadObservation("observation contains NaN or Inf")
        return p

    # -- persistence ---------------------------------------------------------------------
    def _persist(self, task: str, required: bool) -> bool:
        """Write ``task`` as the active task to ``state_file`` (atomically: the old state or the new one).

        :param required: raise on failure; otherwise log it and return ``False``.
        :raises StorageError: the write failed and ``required``; no temporary file is left.
        :return: whether the state file now names ``task`` (``False`` without a state file).
        """
        if self.state_file is None:
            return False
        try:
            self.state_file.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(
                self.state_file, json.dumps({"active_task": task, "base": self.fleet.base_digest, "time": time.time()})
            )
        except OSError as e:
            prev = self._active.task if self._active is not None else None
            what = f"cannot persist the active task {task!r} to {self.state_file}: {e.strerror or e}"
            if required:
                raise StorageError(f"{what}; {prev or 'no task'} stays active") from e
            logger.warning("%s; %s serves, but a restart will not restore it", what, task)
            return False
        return True

    def restore(self) -> SelectResult | None:
        """Re-select the task persisted in ``state_file`` (after a restart); None if none."""
        if self.state_file is None or not self.state_file.is_file():
            return None
        from adapters_store.readers import read_input_file

        try:  # the one bounded reader: a FIFO or a device swapped in is refused, never read
            task = json.loads(read_input_file(self.state_file, MAX_STATE_BYTES, what="the state file"))["active_task"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            logger.warning("ignoring unreadable runtime state %s: %s", self.state_file, e)
            return None
        return self._select(task, "skip")  # the state already names it: nothing to write
