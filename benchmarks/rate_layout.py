"""The actor weights' layout, warm and with cold caches: the layout lever of ``bench serve --only rate``.

At a robot's rate the act finds its caches cold: the folded actor's weights (about 1.35 MB of
float32, more than this machine's L2 per core) were evicted during the think time. This measures
the actor's forward alone (:meth:`~policylib.serve.actor.Actor.act_into`), in process, for each
layout of the same folded weights:

- ``transposed`` (what the runtime serves): ``[W + sB A | b]`` stored transposed, C-contiguous,
  ``(in + 1, out)``, the product ``[x; 1] @ M``;
- ``untransposed``: the same values as ``(out, in + 1)``, C-contiguous, the product ``M @ [x; 1]``;
- ``unmerged``: the shared base weights and the adapter's low-rank terms beside them.

Each layout is timed ``warm`` (acts back to back) and ``cold`` (a sweep over a buffer larger than
the last-level cache before every act, outside the timing). Every layout's actions are checked
against the served layout's first.

:func:`think_figures` times :meth:`~policylib.serve.runtime.Runtime.act` in process after a think
time, with and without a warm-up of the actor shortly before it (the warm-ahead lever without the wire).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from policylib.stats import percentiles

#: The sweep that evicts the caches between cold acts, bytes (more than a 32 MiB L3).
FLUSH_BYTES = 64 * 2**20
#: Labels of the layouts, in table order.
LAYOUT_LABELS = {
    "transposed": "folded, `(in + 1, out)` C-contiguous, `[x; 1] @ M` (served)",
    "untransposed": "folded, `(out, in + 1)` C-contiguous, `M @ [x; 1]`",
    "unmerged": "shared base + low-rank terms at act time",
}


class _Untransposed:
    """The folded actor's forward with each augmented matrix stored ``(out, in + 1)``."""

    def __init__(self, actor: Any) -> None:
        self.a = actor
        self.plan = tuple((np.ascontiguousarray(w.T), xin, h) for w, xin, h in actor._plan)
        self.head = np.ascontiguousarray(actor.head.T)
        self.nbytes = sum(m.nbytes for m, _x, _h in self.plan) + self.head.nbytes

    def act_into(self, obs: np.ndarray) -> np.ndarray:
        a = self.a
        x = a._x0
        np.subtract(obs, a.shift, out=x, casting="unsafe")
        np.multiply(x, a.inv_std, out=x)
        np.minimum(x, a.clip, out=x)
        np.maximum(x, a.nclip, out=x)
        for m, xin, h in self.plan:
            np.dot(m, xin, out=h)
            a._act(h, out=h)
        out = a._out
        np.dot(self.head, a._hin, out=out)
        np.minimum(out, a.high, out=out)
        np.maximum(out, a.low, out=out)
        return out


def _time(act: Any, obs: np.ndarray, n: int, flush: np.ndarray | None) -> dict[str, float]:
    clock, lat = time.perf_counter, []
    for i in range(n):
        if flush is not None:
            np.add(flush, 1.0, out=flush)
        o = obs[i % len(obs)]
        t0 = clock()
        act.act_into(o)
        lat.append(clock() - t0)
    return percentiles(lat, 1e6)


def layout_figures(store_dir: Path, task: str, obs: np.ndarray, n: int = 300) -> dict[str, Any]:
    """p50/p99 (µs) of the actor's forward per layout, warm and cold, and each layout's bytes.

    :raises AssertionError: a layout computes other actions than the served one.
    """
    from adapters_store import Store
    from policylib.serve.runtime import Runtime

    rt = Runtime(Store(store_dir))
    try:
        rt.select(task, must_persist=False)
        rt.settle(60)
        folded = rt.active.actor
        acts = {"transposed": folded, "untransposed": _Untransposed(folded), "unmerged": rt.prepare(task, False).actor}
        want = folded(obs[0])
        for name, act in acts.items():
            got = act.act_into(obs[0]).copy()
            assert np.allclose(got, want, rtol=1e-5, atol=1e-6), f"layout {name} computes other actions"
        flush = np.zeros(FLUSH_BYTES // 8)
        out: dict[str, Any] = {}
        for name, act in acts.items():
            if name == "untransposed":
                nbytes = act.nbytes
            elif name == "unmerged":
                nbytes = rt.fleet.base_nbytes + act.nbytes_private
            else:
                nbytes = act.nbytes_private
            _time(act, obs, 50, None)  # warm-up
            out[name] = {"warm": _time(act, obs, n, None), "cold": _time(act, obs, n, flush), "bytes": int(nbytes)}
        return out
    finally:
        rt.close()


#: The think time of :func:`think_figures`, s.
THINK_S = 0.02
#: The think-time rows: (label, warm-up this long before the act in s or ``None``, busy-wait after it).
THINK_ROWS = {
    "back_to_back": ("`Runtime.act` back to back", None, False),
    "think": (f"`Runtime.act` after {THINK_S * 1e3:g} ms asleep", None, False),
    "think_warm": ("the same, the actor run on the last observation 1 ms before, then asleep", 0.001, False),
    "think_warm_near": ("the same, the actor run 0.2 ms before, then asleep", 0.0002, False),
    "think_warm_spin": ("the same, the actor run 1 ms before, then a busy wait", 0.001, True),
}


def _think_row(rt: Any, obs: np.ndarray, n: int, row: str) -> dict[str, float]:
    clock, sleep = time.perf_counter, time.sleep
    _label, ahead, spin = THINK_ROWS[row]
    lat = []
    for i in range(n + 20):
        if row != "back_to_back":
            sleep(THINK_S - (ahead or 0.0))
        if ahead is not None:
            p, end = rt.active, clock() + ahead
            with p.lock:
                p.actor.act_into(obs[(i - 1) % len(obs)])
            if not spin:
                sleep(max(0.0, end - clock()))
            while clock() < end:
                pass
        t0 = clock()
        rt.act(obs[i % len(obs)])
        lat.append(clock() - t0)
    return percentiles(lat[20:], 1e6)


def think_figures(store_dir: Path, task: str, obs: np.ndarray, n: int = 200) -> dict[str, Any]:
    """p50/p99 (µs) of ``Runtime.act`` back to back, after a think time, and after a think time with a
    warm-up (:data:`THINK_ROWS`)."""
    from adapters_store import Store
    from policylib.serve.runtime import Runtime

    rt = Runtime(Store(store_dir))
    try:
        rt.select(task, must_persist=False)
        rt.settle(60)
        return {row: _think_row(rt, obs, n, row) for row in THINK_ROWS}
    finally:
        rt.close()


def think_markdown(figures: dict[str, Any]) -> list[str]:
    """The think-time table of the rate section (none without figures)."""
    from benchmarks.common import md_table

    if not figures:
        return []
    rows = [
        [v[0], f"{figures[k]['p50']:,.1f} / {figures[k]['p99']:,.1f}"] for k, v in THINK_ROWS.items() if k in figures
    ]
    return [
        "The act in process after a think time, with and without a warm-up before it (the warm-ahead without the wire):",
        "",
        *md_table(["in process", "p50 / p99 (µs)"], rows, align="lr"),
        "",
    ]


def layout_markdown(figures: dict[str, Any]) -> list[str]:
    """The layout table of the rate section (none without figures)."""
    from benchmarks.common import md_table

    if not figures:
        return []
    rows = [
        [
            LAYOUT_LABELS[k],
            f"{f['bytes'] / 2**20:.2f}",
            f"{f['warm']['p50']:,.1f} / {f['warm']['p99']:,.1f}",
            f"{f['cold']['p50']:,.1f} / {f['cold']['p99']:,.1f}",
        ]
        for k, f in sorted(figures.items(), key=lambda kv: list(LAYOUT_LABELS).index(kv[0]))
    ]
    header = ["actor weights' layout", "MiB", "warm, p50 / p99 (µs)", "caches flushed before each act, p50 / p99 (µs)"]
    return [
        "The actor's forward alone, in process, per layout of the same weights (the layout lever):",
        "",
        *md_table(header, rows, align="lrrr"),
        "",
    ]
