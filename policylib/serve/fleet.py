"""What every robot of a serving process shares: the frozen base, the adapter cache, the folded copies.

A serving process may serve several robots (``policylib serve --robot r1 --robot r2``). Each
robot has its own :class:`~policylib.serve.runtime.Runtime` (its active task, persisted state
and select lock); all of them read one :class:`Fleet`:

- **The base, once.** Loaded and verified by digest, validated, its actor weights kept as
  read-only float32 arrays that every prepared policy of every robot reads.
- **The adapter cache.** An LRU with a byte budget; an entry holds only the adapter's own
  tensors (``lora_A``, ``scaling * lora_B``, the normalization statistics), so a robot's
  select of an adapter that another robot loaded reuses the entry. No robot's active adapter
  is evicted. One lock guards the index; store reads and validation run outside it.
- **Folded copies where they pay** (:data:`FOLD_MAX_ADAPTERS`). A folded (merged) copy of the
  actor weights, ``W + scaling * lora_B @ lora_A`` (~1.35 MB), acts faster than the low-rank
  terms over the shared base, but only while its weights stay in the core's cache. One
  background thread keeps one folded copy per adapter, shared by every robot that serves it,
  and only while the process serves at most :data:`FOLD_MAX_ADAPTERS` distinct adapters;
  beyond that every robot acts unmerged over the one shared base. The measurements behind
  the rule are in docs/performance-notes.md ("Many robots per process").

This module needs NumPy and the store, not torch or zenoh.
"""

from __future__ import annotations

import logging
import os
import resource
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from adapters_store import formats
from adapters_store.errors import IncompatibleAdapter, StoreError
from adapters_store.formats import ParsedObject
from policylib.errors import AdapterError, IncompatibleAdapterError
from policylib.family import BaseSpec
from policylib.serve.actor import Actor

logger = logging.getLogger(__name__)

DEFAULT_CACHE_BYTES = 256 * 2**20
#: Folded copies are kept only while the robots of the process serve at most this many distinct
#: adapters. Two folded copies (2.7 MB) no longer fit a core's 2 MB L2 cache beside each other, and
#: acting on them in turn is slower than the low-rank terms over the one shared base
#: (docs/performance-notes.md, "Many robots per process").
FOLD_MAX_ADAPTERS = 1


def find_base(store) -> str:
    """The digest of the only base in ``store``.

    :param store: an :class:`adapters_store.Store`.
    :raises AdapterError: none, or several (choose one with ``--base``).
    :return: the base's digest.
    """
    bases = [str(d) for d in store.list_objects(kind="base")]
    if len(bases) != 1:
        raise AdapterError(
            f"the store {store.root} holds {len(bases)} bases; choose one with --base "
            f"({', '.join(bases) or 'none: add one with policylib add-base'})"
        )
    return bases[0]


def process_rss() -> int:
    """The resident set size of this process, in bytes (Linux ``/proc/self/statm``; elsewhere the peak)."""
    try:
        with open("/proc/self/statm", "rb") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return int(peak) * (1 if os.uname().sysname == "Darwin" else 1024)


@dataclass(frozen=True)
class CachedAdapter:
    """A verified adapter in memory: its own tensors only (no copy of base weights)."""

    digest: str
    task: str
    meta: dict[str, Any]
    lowrank: dict[str, tuple[np.ndarray, np.ndarray]]  # layer -> (lora_A, scaling * lora_B)
    mean: np.ndarray
    var: np.ndarray
    nbytes: int


@dataclass(frozen=True)
class PreparedPolicy:
    """An immutable, ready-to-act policy: base actor + one adapter.

    Robots that serve the same folded copy hold one :class:`PreparedPolicy` each (their own task
    name) with the same ``actor`` and the same ``lock``: the actor's buffers are used by one act
    at a time.
    """

    task: str
    digest: str
    actor: Actor
    lock: threading.Lock = field(default_factory=threading.Lock, compare=False)


class FleetRuntime(Protocol):
    """What the fleet needs of a robot's :class:`~policylib.serve.runtime.Runtime`: its active policy, the
    adapters to keep, whether it folds, and the swap to a folded copy."""

    merge: bool

    @property
    def active(self) -> PreparedPolicy | None: ...

    def pinned_digests(self) -> tuple[str, ...]: ...

    def apply_fold(self, folded: dict[str, PreparedPolicy]) -> None: ...


class Fleet:
    """The frozen base, the adapter cache and the folded copies shared by the robots of one process.

    :param store: an :class:`adapters_store.Store`.
    :param base_digest: the base to hold; default: the only base in the store.
    :param cache_bytes: byte budget of the adapter cache (no robot's active adapter is evicted).
    :raises AdapterError: the base is missing, ambiguous or not a valid base.
    """

    def __init__(self, store, base_digest: str | None = None, *, cache_bytes: int = DEFAULT_CACHE_BYTES) -> None:
        self.store = store
        self.cache_bytes = int(cache_bytes)
        self.base_digest = base_digest or find_base(store)
        data = store.get(self.base_digest)
        try:
            parsed = formats.validate_base(data)
        except StoreError as e:
            raise AdapterError(f"base {self.base_digest}: {e}") from None
        self.base_meta = parsed.meta
        t = parsed.arrays()
        self.obs_dim = int(self.base_meta["obs_dim"])
        self.act_dim = int(self.base_meta["act_dim"])
        self.spec = BaseSpec.from_meta(self.base_meta)  # spaces and task family
        inf = float("inf")
        self.low = np.asarray([-inf if x is None else x for x in self.spec.action.low], np.float32)
        self.high = np.asarray([inf if x is None else x for x in self.spec.action.high], np.float32)
        # Weights kept in Fortran order (W^T contiguous): both the fold and the unmerged act then
        # run BLAS on contiguous memory in its faster layout.
        self.base_actor = {
            k: (np.asfortranarray(v) if v.ndim == 2 else v.copy())
            for k, v in t.items()
            if k.startswith(("mlp_extractor.policy_net.", "action_net."))
        }
        for v in self.base_actor.values():
            v.setflags(write=False)
        self.base_nbytes = sum(v.nbytes for v in self.base_actor.values())
        self._cache: OrderedDict[str, CachedAdapter] = OrderedDict()
        self._cache_lock = threading.Lock()  # guards the cache index and the robot list
        self._runtimes: list[FleetRuntime] = []
        self._folded: dict[str, PreparedPolicy] = {}  # replaced whole by the fold thread, read anywhere
        self._fold_cv = threading.Condition()
        self._fold_pending = self._fold_busy = self._closed = False
        self._folder: threading.Thread | None = None
        logger.info("base %s loaded (%d actor bytes)", self.base_digest, self.base_nbytes)

    # -- runtimes ----------------------------------------------------------------------
    def attach(self, runtime: FleetRuntime) -> None:
        """Register a robot's :class:`~policylib.serve.runtime.Runtime`: its active adapter is pinned in the cache and counts for the fold rule."""
        with self._cache_lock:
            if runtime not in self._runtimes:
                self._runtimes.append(runtime)

    def runtimes(self) -> list[FleetRuntime]:
        """The attached runtimes, in attach order."""
        with self._cache_lock:
            return list(self._runtimes)

    def _pinned(self) -> set[str]:
        """Digests no eviction may drop: every robot's active adapter and the one it is selecting."""
        return {d for rt in self._runtimes for d in rt.pinned_digests()}

    # -- the adapter cache -------------------------------------------------------------
    def load(self, digest: str, adapter: ParsedObject | None = None) -> CachedAdapter:
        """The cached adapter ``digest``, read, verified and validated against the base on a miss.

        :param adapter: the adapter ``digest`` names, already validated against this base (what a
            push or a fetch checked): on a miss it is cached as it is, not read from the store.

        :raises UnknownTask, StoreError: the store has no such object, or it fails its digest.
        :raises IncompatibleAdapterError: an adapter of another base.
        :raises AdapterError: not a usable adapter (a base, bad tensors or metadata).
        """
        with self._cache_lock:
            hit = self._cache.get(digest)
            if hit is not None:
                self._cache.move_to_end(digest)
                return hit
        entry = self._read(digest, adapter)
        with self._cache_lock:
            self._cache[digest] = entry
            self._evict(keep=digest)  # the adapter being selected stays until the swap
        return entry

    def preload(self, task: str, adapter: ParsedObject | None = None) -> CachedAdapter:
        """Verify and cache a task's adapter (resolved in the store) without activating it for any robot.

        :param adapter: the adapter the task names, already validated against this base (a push
            just stored it): cached as it is, not read back from the store.
        """
        return self.load(self.store.resolve(task), adapter)

    def _read(self, digest: str, adapter: ParsedObject | None) -> CachedAdapter:
        if adapter is not None and adapter.digest == digest and adapter.base_meta == self.base_meta:
            if adapter.meta["base_digest"] == self.base_digest:  # validated against this very base
                return self._entry(digest, adapter)
        data = self.store.get(digest)  # verified size + sha256
        try:
            parsed = formats.validate_adapter(formats.parse_object(data, digest=digest), self.base_meta)
        except IncompatibleAdapter as e:  # another base's shapes or kind
            raise IncompatibleAdapterError(f"adapter {digest}: {e}") from None
        except StoreError as e:  # not a usable adapter (e.g. a base, bad tensors or metadata)
            raise AdapterError(f"adapter {digest}: {e}") from None
        meta = parsed.meta
        if meta["base_digest"] != self.base_digest:
            raise IncompatibleAdapterError(
                f"adapter {digest} was trained on base {meta['base_digest']}, this runtime holds {self.base_digest}"
            )
        return self._entry(digest, parsed)

    def _entry(self, digest: str, parsed: ParsedObject) -> CachedAdapter:
        """The cache entry of an adapter validated against this base (copies: its bytes are not kept)."""
        meta, t = parsed.meta, parsed.arrays()
        lora = parsed.lora_config  # {"r", "lora_alpha", "target_modules"}, of either format version
        scaling = float(lora["lora_alpha"]) / int(lora["r"])
        lowrank = {}
        for target in lora["target_modules"]:
            if formats.is_critic_module(target):
                continue  # the critic is not served
            a = t[f"{target}.lora_A"].copy()
            b = np.ascontiguousarray(t[f"{target}.lora_B"] * np.float32(scaling))
            lowrank[target] = (a, b)
        mean, var = t["obs_rms.mean"].copy(), t["obs_rms.var"].copy()
        nbytes = sum(a.nbytes + b.nbytes for a, b in lowrank.values()) + mean.nbytes + var.nbytes
        for arr in (*[x for ab in lowrank.values() for x in ab], mean, var):
            arr.setflags(write=False)
        return CachedAdapter(digest, meta["task"], meta, lowrank, mean, var, nbytes)

    def _evict(self, keep: str | None = None) -> None:
        """Drop least recently used entries above the budget; never a pinned one or ``keep`` (lock held)."""
        pinned = self._pinned()
        total = sum(e.nbytes for e in self._cache.values())
        for d in list(self._cache):
            if total <= self.cache_bytes:
                break
            if d in pinned or d == keep:
                continue
            total -= self._cache.pop(d).nbytes

    def evict(self) -> None:
        """Bring the cache back within its budget (after a select unpinned the previous adapter)."""
        with self._cache_lock:
            self._evict()

    def is_cached(self, digest: str) -> bool:
        with self._cache_lock:
            return digest in self._cache

    def cached(self) -> list[str]:
        """The tasks of the cached adapters, least recently used first."""
        with self._cache_lock:
            return [e.task for e in self._cache.values()]

    def cache_nbytes(self) -> int:
        with self._cache_lock:
            return sum(e.nbytes for e in self._cache.values())

    def build(self, task: str, digest: str, merge: bool) -> PreparedPolicy:
        """A policy of the base and the adapter ``digest`` (loaded into the cache first).

        :param merge: fold the LoRA terms into a private copy of the weights (else: low-rank terms
            over the shared base weights).
        """
        entry = self.load(digest)
        norm = entry.meta["obs_norm"]
        actor = Actor(
            self.base_actor,
            entry.mean,
            entry.var,
            norm["clip"],
            norm["epsilon"],
            self.low,
            self.high,
            self.base_meta.get("activation", "tanh"),
            lowrank=entry.lowrank,
            merge=merge,
        )
        return PreparedPolicy(task=task, digest=digest, actor=actor)

    # -- folded copies -----------------------------------------------------------------
    def request_fold(self) -> None:
        """Ask the fold thread to apply the fold rule to every robot (after a select); never blocks."""
        with self._fold_cv:
            if self._closed:
                return
            self._fold_pending = True
            if self._folder is None:
                self._folder = threading.Thread(target=self._fold_loop, name="policylib-fold", daemon=True)
                self._folder.start()
            self._fold_cv.notify_all()

    def _fold_loop(self) -> None:
        cv = self._fold_cv
        while True:
            with cv:
                cv.wait_for(lambda: self._fold_pending or self._closed)
                if self._closed:
                    return
                self._fold_pending, self._fold_busy = False, True
            try:
                self._refold()
            except Exception as e:  # never let the thread die: the robots keep serving unmerged
                logger.warning("could not apply the fold rule: %s", e)
            finally:
                with cv:
                    self._fold_busy = False
                    cv.notify_all()

    def _refold(self) -> None:
        """Build the folded copies the rule asks for, drop the others, and swap each robot accordingly."""
        runtimes = self.runtimes()
        serving: dict[str, str] = {}  # digest -> a task name serving it
        for rt in runtimes:
            p = rt.active
            if p is not None:
                serving.setdefault(p.digest, p.task)
        wanted = set(serving) if len(serving) <= FOLD_MAX_ADAPTERS else set()
        wanted &= {p.digest for rt in runtimes if rt.merge and (p := rt.active) is not None}
        folded = {d: f for d, f in self._folded.items() if d in wanted}
        for d in sorted(wanted - set(folded)):
            try:
                folded[d] = self.build(serving[d], d, merge=True)
            except Exception as e:  # e.g. the adapter's object was removed meanwhile
                logger.warning("could not fold %s (%s); it keeps serving unmerged: %s", serving[d], d, e)
        self._folded = folded
        for rt in runtimes:
            rt.apply_fold(folded)

    def settle(self, timeout: float | None = None) -> bool:
        """Wait until the fold thread has applied the rule to the latest select; True if it has."""
        with self._fold_cv:
            return self._fold_cv.wait_for(lambda: not (self._fold_pending or self._fold_busy), timeout)

    def close(self) -> None:
        """Stop the fold thread (the robots still act, in the form they have)."""
        with self._fold_cv:
            self._closed = True
            self._fold_cv.notify_all()
            folder, self._folder = self._folder, None
        if folder is not None:
            folder.join(timeout=5)

    # -- memory ------------------------------------------------------------------------
    def fold_users(self, actor: Actor) -> int:
        """How many robots act with ``actor`` (a folded copy)."""
        return sum(1 for rt in self.runtimes() if (p := rt.active) is not None and p.actor is actor)

    def memory(self) -> dict[str, int]:
        """Bytes held once for the whole process: ``base`` (actor weights), ``adapters`` (the cache),
        ``folded`` (the folded copies), and ``rss`` (the process's resident set)."""
        folded = sum(f.actor.nbytes_private for f in self._folded.values())
        return {"base": self.base_nbytes, "adapters": self.cache_nbytes(), "folded": folded, "rss": process_rss()}
