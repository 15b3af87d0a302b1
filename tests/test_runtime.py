"""The in-process runtime: select (fast unmerged swap, then the background merge), act, failures."""

from __future__ import annotations

import threading

import numpy as np
import pytest
from service_helpers import TASKS, build_library

from adapters_store import Store
from adapters_store.errors import StoreError
from policylib.errors import AdapterError, BadObservation, NoActiveTask, TaskMismatch
from policylib.serve import protocol
from policylib.serve.runtime import Runtime


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    return build_library(tmp_path_factory.mktemp("runtime-lib"))


def _obs(n=16, seed=0):
    return np.random.default_rng(seed).normal(0.0, 1.0, (n, 39)).astype(np.float32)


def test_select_swaps_unmerged_then_merges_in_the_background(lib):
    rt = Runtime(Store(lib.store_dir))
    try:
        r = rt.select(TASKS[0])
        first = rt.active
        assert r.digest == lib.adapters[TASKS[0]] and not first.actor.merged
        assert rt.settle(timeout=30)
        merged = rt.active
        assert (
            merged is not first and merged.actor.merged and (merged.task, merged.digest) == (first.task, first.digest)
        )
        for o in _obs():
            np.testing.assert_allclose(merged.actor(o), first.actor(o), rtol=1e-5, atol=2e-6)
            assert rt.act(o).digest == lib.adapters[TASKS[0]]
    finally:
        rt.close()


def test_no_merge_keeps_the_unmerged_policy(lib):
    rt = Runtime(Store(lib.store_dir), merge=False)
    rt.select(TASKS[1])
    p = rt.active
    assert rt.settle(timeout=5) and rt.active is p and not p.actor.merged


def test_a_superseded_merge_never_replaces_the_newer_task(lib):
    rt = Runtime(Store(lib.store_dir))
    try:
        for i in range(50):
            rt.select(TASKS[i % 2])
        assert rt.settle(timeout=30)
        assert rt.active.task == TASKS[1] and rt.active.actor.merged
    finally:
        rt.close()


def test_acts_during_selects_come_from_one_adapter_each(lib):
    rt = Runtime(Store(lib.store_dir))
    obs = _obs(64, seed=3)
    want = {t: np.stack([rt.prepare(t, merge=False).actor(o) for o in obs]) for t in TASKS[:2]}
    rt.select(TASKS[0])
    stop, bad, n = threading.Event(), [], [0]

    def actor_loop():
        i = 0
        while not stop.is_set():
            r = rt.act(obs[i % len(obs)])
            if not np.allclose(r.action, want[lib.task_of(r.digest)][i % len(obs)], rtol=1e-5, atol=2e-6):
                bad.append((r.task, i))
            i += 1
        n[0] = i

    t = threading.Thread(target=actor_loop)
    t.start()
    try:
        for i in range(100):
            rt.select(TASKS[i % 2])
    finally:
        stop.set()
        t.join()
        rt.close()
    assert n[0] > 0 and not bad


def test_act_errors_and_failed_select_keep_the_active_task(lib):
    rt = Runtime(Store(lib.store_dir), merge=False)
    with pytest.raises(NoActiveTask, match="no task selected"):
        rt.act(_obs(1)[0])
    rt.select(TASKS[0])
    with pytest.raises(TaskMismatch, match=f"active task is '{TASKS[0]}'"):
        rt.act(_obs(1)[0], TASKS[1])
    with pytest.raises(BadObservation, match="must have 39 values"):
        rt.act(np.zeros(38, np.float32))
    for bad in (np.nan, np.inf, -np.inf):
        o = _obs(1)[0]
        o[7] = bad
        with pytest.raises(BadObservation, match="NaN or Inf"):
            rt.act(o)
    with pytest.raises(StoreError, match="no-such-task"):
        rt.select("no-such-task")
    with pytest.raises(AdapterError, match="expected an adapter, got 'base'") as e:
        rt.select(lib.base)  # a stored object that is not an adapter: corrupt_adapter on the wire
    assert protocol.code_of(e.value) == "corrupt_adapter"
    assert rt.active.task == TASKS[0]


def test_close_stops_merging(lib):
    rt = Runtime(Store(lib.store_dir))
    rt.close()
    rt.select(TASKS[0])
    assert rt.settle(timeout=5) and not rt.active.actor.merged


def test_cache_is_lru_within_its_byte_budget_and_pins_the_active_adapter(lib):
    store = Store(lib.store_dir)
    one = Runtime(store, merge=False).fleet.preload(TASKS[0]).nbytes
    rt = Runtime(store, cache_bytes=2 * one, merge=False)
    for t in TASKS:
        assert not rt.select(t).cached
    assert rt.fleet.cached() == [TASKS[1], TASKS[2]] and rt.fleet.cache_nbytes() <= 2 * one
    assert rt.select(TASKS[1]).cached  # a hit moves it to the most recent end
    rt.fleet.preload(TASKS[0])
    assert rt.fleet.cached() == [TASKS[1], TASKS[0]]  # TASKS[2] was least recent; TASKS[1] is active
    zero = Runtime(store, cache_bytes=0, merge=False)
    for i in range(6):
        r = zero.select(TASKS[i % 2])
        assert not r.cached and zero.fleet.cached() == [TASKS[i % 2]]  # only the active one stays
