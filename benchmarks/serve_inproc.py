"""The in-process rows of ``policylib bench serve``: :meth:`Runtime.act`, the cost of its finite-action check,
SB3's ``policy.predict`` and cold selects.

Rows that are compared run interleaved in blocks, in alternating order, so they see the same machine.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import sb3_predict
from policylib.errors import ServingError
from policylib.serve.runtime import ActResult, Runtime
from policylib.stats import percentiles

#: Idle time between in-process acts in the "cache-cold" row (about one Zenoh round trip).
GAP_S = 300e-6
#: Untimed acts per runtime before the timed blocks.
WARMUP = 500
#: The fewest block pairs of the check-cost rows (the spread of their p50s is the noise).
MIN_CHECK_BLOCKS = 10


class UncheckedRuntime(Runtime):
    """A :class:`Runtime` whose :meth:`act` skips the finite-action check; for the benchmark only.

    Its :meth:`act` is :meth:`Runtime.act` without the final dot-product test of the action (the
    same computation, ``Runtime._compute``), so the difference between the two is the check's cost.
    """

    def act(self, obs: np.ndarray, task: str | None = None) -> ActResult:
        """:meth:`Runtime.act` without the check of the action (the observation is still checked).

        :raises NoActiveTask, TaskMismatch, BadObservation:
        """
        action, p = self._compute(obs, task)
        return ActResult(action=action, task=p.task, digest=p.digest)


def sb3_predict_row(store_dir: Path, obs: np.ndarray, n: int) -> dict[str, float]:
    """SB3 ``policy.predict`` of the ``reach-v3`` policy (LoRA merged), percentiles in µs."""
    from adapters_store import Store
    from policylib.files.artifacts import build_policy, load_adapter, load_base
    from policylib.serve.runtime import find_base

    store = Store(store_dir)
    base = load_base(store.get(find_base(store)))
    policy = build_policy(base, load_adapter(store.get(store.resolve("reach-v3")), base))
    return percentiles(sb3_predict(policy, obs, n), 1e6)


def _timed_block(act: Callable[[np.ndarray], Any], obs: np.ndarray, block: int, gap_s: float = 0.0) -> list[float]:
    """Seconds per call of ``block`` calls of ``act`` over ``obs`` (cycled), ``gap_s`` idle before each."""
    out = []
    for i in range(block):
        o = obs[i % len(obs)]
        if gap_s:
            time.sleep(gap_s)  # idle like a server between requests: caches go cold meanwhile
        t0 = time.perf_counter()
        act(o)
        out.append(time.perf_counter() - t0)
    return out


def inproc_act(store_dir: Path, obs: np.ndarray, n: int, block: int = 1000) -> dict[str, dict[str, float]]:
    """In-process ``Runtime.act``: merged (the default), unmerged, and merged after idle gaps.

    The two hot rows run interleaved in blocks of ``block`` calls, so they see the same
    machine. The idle-gap row runs on its own afterwards: interleaved, its sleeps (the vCPU
    idles) slow the hot block after each of its blocks (docs/performance-notes.md, "Order of
    in-process rows").
    """
    from adapters_store import Store
    from policylib.serve.runtime import find_base

    store = Store(store_dir)
    rows = {"merged": True, "unmerged": False, "gaps": True}
    rts = {}
    for name, merge in rows.items():
        rt = Runtime(store, find_base(store), merge=merge)
        rt.select("reach-v3")
        rt.settle()  # with merge: the merged policy is swapped in by then
        for o in obs[:WARMUP]:
            rt.act(o)
        rts[name] = rt
    samples: dict[str, list[float]] = {name: [] for name in rows}
    block = max(1, min(block, n))
    for b in range(max(1, n // block)):
        for name in ("merged", "unmerged") if b % 2 == 0 else ("unmerged", "merged"):
            samples[name] += _timed_block(rts[name].act, obs, block)
    for _ in range(max(1, n // block)):
        samples["gaps"] += _timed_block(rts["gaps"].act, obs, block, GAP_S)
    for rt in rts.values():
        rt.close()
    return {name: percentiles(v, 1e6) for name, v in samples.items()}


def check_cost(store_dir: Path, obs: np.ndarray, n: int, block: int = 1000) -> dict[str, Any]:
    """The cost of the finite-action check: :meth:`Runtime.act` as shipped vs :class:`UncheckedRuntime`.

    Both robots share one fleet and act with the same folded actor (the server's default), so they
    differ in the check alone; their acts run interleaved in blocks of ``block`` (smaller when ``n``
    makes fewer than :data:`MIN_CHECK_BLOCKS` pairs), in alternating order.

    :raises ServingError: the two runtimes do not act with the same actor, or their actions differ.
    :return: ``checked`` and ``unchecked`` (percentiles, µs); ``diff_us`` (checked minus unchecked
        p50) and ``fraction`` (of the checked p50); per block pair the p50 difference
        (``block_diff_us``); ``noise_us``: the spread (max - min) of the shipped act's p50 over its
        blocks, the run's noise to compare the difference with.
    """
    from adapters_store import Store
    from policylib.serve.runtime import find_base

    store = Store(store_dir)
    shipped = Runtime(store, find_base(store))
    rts = {"checked": shipped, "unchecked": UncheckedRuntime(fleet=shipped.fleet)}
    try:
        for rt in rts.values():
            rt.select("reach-v3")
        shipped.settle()
        actors = {rt.active.actor for rt in rts.values() if rt.active is not None}
        if len(actors) != 1 or not next(iter(actors)).merged:
            raise ServingError("the checked and unchecked runtimes do not act with the same folded actor")
        first = [rt.act(obs[0]).action for rt in rts.values()]
        if not np.array_equal(*first):
            raise ServingError("the act without the finite-action check computed another action")
        for rt in rts.values():
            for o in obs[:WARMUP]:
                rt.act(o)
        samples: dict[str, list[float]] = {name: [] for name in rts}
        block_p50: dict[str, list[float]] = {name: [] for name in rts}
        block = max(1, min(block, n // MIN_CHECK_BLOCKS))
        for b in range(max(1, n // block)):
            for name in ("checked", "unchecked") if b % 2 == 0 else ("unchecked", "checked"):
                out = _timed_block(rts[name].act, obs, block)
                samples[name] += out
                block_p50[name].append(percentiles(out, 1e6)["p50"])
    finally:
        rts["unchecked"].close()
        shipped.close()
    res: dict[str, Any] = {name: percentiles(v, 1e6) for name, v in samples.items()}
    diff = res["checked"]["p50"] - res["unchecked"]["p50"]
    res.update(
        {
            "diff_us": diff,
            "fraction": diff / res["checked"]["p50"],
            "block_diff_us": [c - u for c, u in zip(block_p50["checked"], block_p50["unchecked"], strict=True)],
            "noise_us": max(block_p50["checked"]) - min(block_p50["checked"]),
        }
    )
    return res


def cold_selects(store_dir: Path, n: int) -> dict[str, float]:
    """Server-side time (ms) of ``n`` selects that each read, hash, validate and prepare an adapter.

    :raises ServingError: a select was served from the cache.
    """
    from adapters_store import Store
    from policylib.serve.runtime import find_base

    store = Store(store_dir)
    rt = Runtime(store, find_base(store), cache_bytes=0)  # nothing but the active adapter stays cached
    swaps = []
    for i in range(n):
        r = rt.select("push-v3" if i % 2 else "reach-v3")
        if i > 0:
            if r.cached:
                raise ServingError("a select with an empty cache budget was served from the cache")
            swaps.append(r.select_ms / 1e3)
    return percentiles(swaps, 1e3)
