"""Batched acts: what ``policylib bench fleet`` adds for many robots on one process, and ``bench batching``.

- :func:`cpu_seconds`: the user + system CPU time of server processes, read before and after
  each measured block of ``bench fleet``, so its table gives the **server CPU time per act**
  (the servers' utime + stime over the acts answered), measured from outside the server.
- :func:`fleet_targets`: the targets of the one-process layout: p99 at 64 and at 128 robots,
  CPU per act at 64 robots, and one robot's p50/p99 against the run's one-robot row.
- :func:`run_batching_bench` (``python -m benchmarks.batching``): in process, the two ways of
  computing one batch of acts of robots on several adapters, side by side: the base once for
  the batch with each adapter's low-rank part added to its rows, against one folded copy per
  adapter with one product per copy; and a loop of single acts beside them. It prints the
  table and returns the figures; docs/performance-notes.md records them.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import print_table

#: What the one-process layouts of ``bench fleet`` are.
LAYOUT_NOTE = (
    "One process: `policylib serve` with every robot, its acts answered by one act thread that computes "
    "the acts waiting together in one batched pass; one process, an act thread per robot: the same server "
    "with `--no-batch`. The server CPU per act is the server processes' utime + stime over the measured "
    "blocks, divided by the acts answered; the load is the 1-minute load average at the blocks' starts."
)
#: Robot counts and p99 targets (µs) of the one-process layout at 50 Hz.
P99_TARGETS_US = {64: 5_000.0, 128: 10_000.0}
#: The robot count of the CPU-per-act target, and the target (µs of server CPU per act answered).
CPU_TARGET_ROBOTS, CPU_TARGET_US = 64, 150.0


def cpu_seconds(pids: Iterable[int]) -> float:
    """The user + system CPU seconds of the processes ``pids`` so far (ended ones count 0)."""
    import psutil

    total = 0.0
    for pid in pids:
        with contextlib.suppress(psutil.Error):
            t = psutil.Process(pid).cpu_times()
            total += t.user + t.system
    return total


def cpu_per_act_us(cpu_s: float, acts: int) -> float:
    """Server CPU µs per act answered (NaN without acts)."""
    return cpu_s / acts * 1e6 if acts else float("nan")


def fleet_targets(results: dict[int, dict[str, Any]]) -> list[str]:
    """The one-process layout's targets, as report lines (a target not measured in the run says so)."""
    from benchmarks.common import met

    lines = []
    results = {int(k): v for k, v in results.items()}  # int keys, or str ones from a JSON record
    for n, target in P99_TARGETS_US.items():
        one = results.get(n, {}).get("one")
        if one is None:
            lines.append(
                f"- Act p99 at {n} robots in one process: not measured in this run (target <= {target:,.0f} µs)."
            )
        else:
            p99 = one["pooled"]["p99"]
            lines.append(
                f"- Act p99 at {n} robots in one process: {p99:,.0f} µs; target <= {target:,.0f} µs: {met(p99 <= target)}."
            )
    one = results.get(CPU_TARGET_ROBOTS, {}).get("one")
    if one is None or one.get("cpu_per_act_us") is None:
        lines.append(f"- Server CPU per act at {CPU_TARGET_ROBOTS} robots: not measured in this run.")
    else:
        c = one["cpu_per_act_us"]
        lines.append(
            f"- Server CPU per act at {CPU_TARGET_ROBOTS} robots in one process (utime + stime over the acts "
            f"answered): {c:.0f} µs; target <= {CPU_TARGET_US:.0f} µs: {met(c <= CPU_TARGET_US)}."
        )
    return lines


# --------------------------------------------------------------------------- in process


def _fleet(workdir: Path) -> tuple[Any, list[str]]:
    """A fleet on a store seeded from the shipped library, and its tasks."""
    from adapters_store import Store
    from policylib.library import LIBRARY_DIR
    from policylib.library.seed import seed_store
    from policylib.serve.fleet import Fleet

    store = Store(workdir / "store")
    seed_store(store, LIBRARY_DIR)
    return Fleet(store), sorted(store.refs())


def _best_us(fn, repeats: int, inner: int) -> float:
    """The best of ``repeats`` mean times of ``inner`` calls of ``fn``, in µs."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        best = min(best, (time.perf_counter() - t0) / inner)
    return best * 1e6


def run_batching_bench(
    rows: tuple[int, ...] = (2, 8, 64, 128), adapters: int = 6, repeats: int = 7, inner: int = 20
) -> dict[str, Any]:
    """Per-row cost of one batch of ``rows`` acts over ``adapters`` distinct adapters, three ways.

    :param rows: batch sizes.
    :param adapters: distinct adapters, given to the rows round-robin (at most the library's tasks).
    :param repeats: timed repeats (the best is kept: the machine is shared).
    :param inner: batches per repeat.
    :return: ``{"rows": {n: {"base_once", "folded", "single"}}, "max_abs_diff", "load"}``, µs per row.
    """
    from policylib.serve.batch import act_batch

    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="policylib-bench-batching-") as tmp:
        fleet, tasks = _fleet(Path(tmp))
        tasks = tasks[: max(1, adapters)]
        digests = {t: str(fleet.store.resolve(t)) for t in tasks}
        unmerged = {t: fleet.build(t, digests[t], merge=False).actor for t in tasks}
        folded = {t: fleet.build(t, digests[t], merge=True).actor for t in tasks}
        out: dict[int, dict[str, float]] = {}
        diff = 0.0
        rng = np.random.default_rng(0)
        for n in rows:
            obs = rng.normal(0.0, 1.0, (n, fleet.obs_dim)).astype(np.float32)
            ts = [tasks[i % len(tasks)] for i in range(n)]
            keys = [digests[t] for t in ts]
            un, fo = [unmerged[t] for t in ts], [folded[t] for t in ts]
            ref = np.stack([a(o) for a, o in zip(un, obs, strict=True)])
            for actors in (un, fo):
                diff = max(diff, float(np.abs(act_batch(keys, actors, obs) - ref).max()))
            out[n] = {
                "base_once": _best_us(lambda k=keys, a=un, o=obs: act_batch(k, a, o), repeats, inner) / n,
                "folded": _best_us(lambda k=keys, a=fo, o=obs: act_batch(k, a, o), repeats, inner) / n,
                "single": _best_us(
                    lambda a=un, o=obs: [x.act_into(y) for x, y in zip(a, o, strict=True)], repeats, inner
                )
                / n,
            }
        fleet.close()
    res = {"rows": out, "adapters": len(tasks), "max_abs_diff": diff, "load": [load0, os.getloadavg()[0]]}
    header = [
        "rows",
        "base once + low-rank per row (µs/row)",
        "folded copy per adapter (µs/row)",
        "single acts (µs/row)",
    ]
    table = [[str(n), f"{r['base_once']:.1f}", f"{r['folded']:.1f}", f"{r['single']:.1f}"] for n, r in out.items()]
    print_table(
        f"policylib bench batching ({len(tasks)} adapters, load {load0:.2f}-{res['load'][1]:.2f}, "
        f"max |diff| {diff:.1e})",
        header,
        table,
        align="rrrr",
    )
    return res


def main(argv: list[str] | None = None) -> None:
    """``python -m benchmarks.batching [--rows 2,8,64,128] [--adapters 6] [--json]``."""
    import argparse
    import json

    p = argparse.ArgumentParser(prog="python -m benchmarks.batching", description=run_batching_bench.__doc__)
    p.add_argument("--rows", default="2,8,64,128", help="batch sizes, comma-separated")
    p.add_argument("--adapters", type=int, default=6, help="distinct adapters, round-robin over the rows")
    p.add_argument("--json", action="store_true", help="also print the figures as JSON")
    args = p.parse_args(argv)
    res = run_batching_bench(tuple(int(x) for x in args.rows.split(",")), args.adapters)
    if args.json:
        print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
