"""``policylib bench serve``: the serving path against its floor and against the SB3 way.

In one run, side by side:

- **act latency** (p50/p99 over ``n`` requests each, interleaved in blocks so they see the
  same machine load): a raw zenoh-python query/reply echo with the same payload sizes
  and the same server threading (the floor), ``act`` over Zenoh (client -> server
  subprocess -> client), the same act over mutual TLS with access control, the in-process
  :meth:`Runtime.act` (with and without its finite-action check), and SB3's
  ``policy.predict`` (:mod:`benchmarks.serve_wire` runs the Zenoh rows,
  :mod:`benchmarks.serve_inproc` the in-process ones);
- **switch latency**: ``select`` of a cached adapter (server-side swap time and round
  trip), a cold ``select`` from the store (server-side: read + sha256 + validation +
  prepare), and the SB3 way (``PPO.load`` of a full policy + ``VecNormalize.load``);
- **resident memory** (psutil RSS, one fresh subprocess per configuration,
  :mod:`benchmarks.serve_roles`) with 0, 10, 100 and 1,000 cached adapters vs the
  same number of full SB3 policies (1,000 SB3 policies extrapolated linearly from 100);
- **the act path under load** (:mod:`benchmarks.serve_load`): the shipped act beside a
  websocket and a gRPC peer, the same act in a zenoh callback, the raw echo and the levers,
  idle and beside one busy loop per CPU that the benchmark runs itself.

Results go between ``<!-- bench:serve:start -->`` and ``<!-- bench:serve:end -->`` in
``docs/benchmarks.md``, the act path under load between ``<!-- bench:serve-load:start -->`` and
``<!-- bench:serve-load:end -->`` (other sections are kept; :mod:`benchmarks.serve_report`
renders them). Run ``python -m benchmarks.serve`` (``--only load`` for the load section
alone, ``--quick`` for a small run).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import machine_info, machine_note, repo_env, sb3_switch
from benchmarks.render import publish
from benchmarks.serve_inproc import GAP_S, check_cost, cold_selects, inproc_act, sb3_predict_row
from benchmarks.serve_load import measure_load
from benchmarks.serve_report import TARGETS, print_load_summary, print_summary
from benchmarks.serve_wire import MTLS_ROW, set_nice, wire
from policylib.cli.outputs import DOCS_DIR, SCRATCH_DOCS_DIR
from policylib.errors import ConfigError, PolicylibError
from policylib.spec import OBS_DIM
from policylib.stats import percentiles

logger = logging.getLogger(__name__)

MEM_COUNTS = (0, 10, 100, 1000)
SB3_MEM_COUNTS = (0, 10, 100)
#: Requests of the wire variants with a CPU latency request and pinned CPUs (at most).
VARIANT_N_SELECT = 2000
#: Requests per interleaved block of the load section.
LOAD_BLOCK = 500
#: The settings of ``--quick``: every row and section, few requests (for tests).
QUICK: dict[str, Any] = {
    "n": 200,
    "n_select": 20,
    "n_cold": 20,
    "sb3_loads": 2,
    "mem_counts": (0, 10),
    "sb3_mem_counts": (0, 2),
}


def library_with_mem_tasks(root: Path, n_mem: int) -> tuple[Path, dict[str, Any]]:
    """A placeholder library (2 tasks) plus ``n_mem`` distinct rank-8 adapters ``mem-0000``...

    :return: the store directory and the library listing.
    """
    from safetensors.numpy import load, save

    from adapters_store import Store, formats
    from policylib.library.placeholder import build_placeholder_library

    lib = build_placeholder_library(root, ("reach-v3", "push-v3"))
    store = Store(root / "store")
    proto = (root / "files" / "reach-v3.safetensors").read_bytes()
    tensors, meta = load(proto), formats.parse_object(proto).meta
    rng = np.random.default_rng(1)
    for i in range(n_mem):
        t = {
            k: (rng.normal(0.0, 0.05, v.shape).astype(np.float32) if k.endswith(".lora_B") else v)
            for k, v in tensors.items()
        }
        store.add_adapter(
            save(t, metadata=formats.make_metadata("adapter", dict(meta, task=f"mem-{i:04d}"))), f"mem-{i:04d}"
        )
    return root / "store", lib


def _stalls(seconds: float = 2.0, threshold_s: float = 200e-6) -> dict[str, dict[str, float]]:
    """How often the machine takes a CPU away: a busy loop on each CPU in turn, counting gaps.

    A gap of more than ``threshold_s`` between two clock reads of a tight loop is time the
    loop did not run (the host preempting the vCPU, or the guest kernel). Such stalls set a
    floor under every p99 of the run. Per CPU: stalls per second, share of time lost, longest.
    """
    allowed = os.sched_getaffinity(0)
    out: dict[str, dict[str, float]] = {}
    clock = time.perf_counter
    try:
        for cpu in sorted(allowed):
            os.sched_setaffinity(0, {cpu})
            gaps: list[float] = []
            last = start = clock()
            end = start + seconds
            while last < end:
                now = clock()
                if now - last > threshold_s:
                    gaps.append(now - last)
                last = now
            span = last - start
            out[str(cpu)] = {
                "per_s": len(gaps) / span,
                "lost": sum(gaps) / span,
                "max_ms": max(gaps, default=0.0) * 1e3,
            }
    finally:
        os.sched_setaffinity(0, allowed)
    return out


def _memory_probe(store_dir: Path, what: str, count: int) -> dict[str, Any]:
    """One memory probe in a fresh subprocess (:func:`benchmarks.serve_roles.main`).

    :raises PolicylibError: the probe failed.
    """
    cmd = ["-m", "benchmarks.serve_roles", "mem", "--store", str(store_dir), "--what", what]
    out = subprocess.run(
        [sys.executable, *cmd, "--count", str(count)], env=repo_env(), capture_output=True, text=True, timeout=1800
    )
    if out.returncode != 0:
        raise PolicylibError(f"memory probe {what} x{count} failed: {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _memory(
    store_dir: Path, counts: tuple[int, ...] = MEM_COUNTS, sb3_counts: tuple[int, ...] = SB3_MEM_COUNTS
) -> dict[str, Any]:
    """RSS with ``counts`` cached adapters and ``sb3_counts`` full SB3 policies (the largest count extrapolated)."""
    adapters = [_memory_probe(store_dir, "adapters", c) for c in counts]
    sb3 = [_memory_probe(store_dir, "sb3", c) for c in sb3_counts]
    top, last = max(counts), sb3[-1]
    if top > last["count"] > 0:  # full SB3 policies beyond the last measured count: linear extrapolation
        k = top / last["count"]
        sb3.append(
            {
                "count": top,
                "extrapolated": True,
                "rss_before": last["rss_before"],
                "rss_after": int(last["rss_before"] + (last["rss_after"] - last["rss_before"]) * k),
                "tensor_bytes": int(last["tensor_bytes"] * k),
            }
        )
    return {"adapters": adapters, "sb3": sb3}


@contextlib.contextmanager
def _quiet(*names: str) -> Iterator[None]:
    """Raise the named loggers to WARNING for the block (thousands of selects: no per-select lines)."""
    loggers = [logging.getLogger(n) for n in names]
    levels = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.WARNING)
    try:
        yield
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)


def _wire_variant(store_dir: Path, obs: np.ndarray, n: int, n_select: int, nice: int | None, **kw: Any) -> dict:
    """:func:`~benchmarks.serve_wire.wire`, then this process's niceness back to 0."""
    try:
        return wire(store_dir, obs, n, n_select, nice=nice, **kw)
    finally:
        if nice is not None:
            set_nice(0)


def _wire_variants(store_dir: Path, obs: np.ndarray, n: int, n_select: int, nice: int | None) -> dict[str, Any]:
    """The wire rows as shipped, with a CPU latency request of 0 µs, and with pinned CPUs."""
    from policylib.serve.hostqos import cpu_latency_request

    res: dict[str, Any] = {"wire": _wire_variant(store_dir, obs, n, n_select, nice)}
    logger.info("wire: act p50 %.1f µs, echo p50 %.1f µs", res["wire"]["act"]["p50"], res["wire"]["echo"]["p50"])
    try:  # the same rows while this process holds a CPU latency request of 0 µs (system-wide)
        with cpu_latency_request(0):
            res["wire_qos"] = _wire_variant(store_dir, obs, n, min(n, VARIANT_N_SELECT), nice)
    except ConfigError as e:
        res["wire_qos"] = {"unavailable": str(e)}
    logger.info("wire with the CPU latency request: %s", "done" if "act" in res["wire_qos"] else "unavailable")
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) >= 2:  # the servers on one CPU, the client on another (`policylib serve --cpus`)
        pin = (cpus[-1], cpus[0])
        res["wire_pinned"] = _wire_variant(store_dir, obs, n, min(n, VARIANT_N_SELECT), nice, pin=pin)
    else:
        res["wire_pinned"] = {"unavailable": "needs 2 CPUs"}
    logger.info("wire pinned: %s", "done" if "act" in res["wire_pinned"] else "unavailable")
    return res


def _targets(res: dict[str, Any], top_count: int) -> dict[str, Any]:
    """The verdicts on :data:`~benchmarks.serve_report.TARGETS` and the ratios behind them."""
    w = res["wire"]
    top = next(m for m in res["memory"]["adapters"] if m["count"] == top_count)
    mem_ratio = (top["rss_after"] - top["rss_before"]) / top["tensor_bytes"]
    sb3_p50 = res["sb3_switch"]["p50"]
    cc = res["check_cost"]
    t: dict[str, Any] = {
        "inproc_ok": res["inproc"]["merged"]["p50"] <= TARGETS["act_inproc_p50_us"],
        "check_cost_us": cc["diff_us"],
        "check_cost_fraction": cc["fraction"],
        "check_cost_within_noise_ok": cc["diff_us"] <= cc["noise_us"],
        "cached_ok": w["select_cached"]["p99"] <= TARGETS["select_cached_p99_ms"],
        "cached_speedup": sb3_p50 / w["select_cached"]["p50"],
        "cached_speedup_ok": sb3_p50 / w["select_cached"]["p50"] >= TARGETS["speedup_vs_sb3"],
        "cold_ok": res["select_cold"]["p99"] <= TARGETS["select_cold_p99_ms"],
        "cold_speedup": sb3_p50 / res["select_cold"]["p50"],
        "cold_speedup_ok": sb3_p50 / res["select_cold"]["p50"] >= TARGETS["speedup_vs_sb3"],
        "mem_ratio": mem_ratio,
        "mem_ok": mem_ratio <= TARGETS["mem_ratio"],
    }
    for prefix, key in (("", "wire"), ("pinned", "wire_pinned"), ("qos", "wire_qos")):  # per wire variant
        q, p = res.get(key) or {}, f"{prefix}_" if prefix else ""
        if "act" not in q:
            continue
        act, echo = q["act"], q["echo"]
        t[f"{p}act_vs_echo"] = act["p50"] / echo["p50"]
        t[f"{p}act_vs_echo_ok"] = act["p50"] <= TARGETS["act_zenoh_vs_echo_p50"] * echo["p50"]
        t[f"{p}act_p99_ok"] = act["p99"] <= TARGETS["act_zenoh_p99_ms"] * 1e3
        t[f"{p}act_vs_echo_poll"] = act["p50"] / q["echo_poll"]["p50"]
        t[f"{p}block_vs_echo"] = q["act_block"]["p50"] / echo["p50"]
        t[f"{p}cpoll_vs_echo"] = q["act_cpoll"]["p50"] / echo["p50"]
        t[f"{p}cpoll_vs_echo_cpoll"] = q["act_cpoll"]["p50"] / q["echo_cpoll"]["p50"]
        t[f"{p}mtls_vs_act"] = q[MTLS_ROW]["p50"] / act["p50"]
        t[f"{p}mtls_vs_act_ok"] = q[MTLS_ROW]["p50"] <= TARGETS["act_mtls_vs_act_p50"] * act["p50"]
    return t


def _header(n: int, nice: int | None, note: str | None) -> dict[str, Any]:
    info = machine_info()
    remark = (
        note.rstrip(".") + ". "
        if note
        else "Other processes may have shared the CPU during this run (see the load above), so absolute "
        "figures can be pessimistic and noisy. "
    )
    return {
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "n": n,
        "machine": machine_note(info),
        "machine_info": info,
        "gap_us": GAP_S * 1e6,
        "note": remark + "Rows of one table ran back to back. Wire rows ran at niceness "
        f"{0 if nice is None else nice} (echo server, policy server and client alike).",
    }


def run_serve_bench(
    out_md: Path = Path("docs/benchmarks.md"),
    n: int = 10000,
    *,
    n_select: int | None = None,
    n_cold: int = 2000,
    sb3_loads: int = 30,
    mem_counts: tuple[int, ...] = MEM_COUNTS,
    sb3_mem_counts: tuple[int, ...] = SB3_MEM_COUNTS,
    nice: int | None = None,
    note: str | None = None,
    show: bool = True,
    n_load: int | None = None,
    load_block: int = LOAD_BLOCK,
) -> dict:
    """Run the serving benchmark; write its sections of ``out_md``; return the figures.

    :param out_md: the document whose ``serve`` section is replaced.
    :param n: requests per act row (>= 10,000 for the documented figures).
    :param n_select: cached selects over the wire (default ``n``).
    :param n_cold: cold selects (in-process runtime with an empty cache budget).
    :param sb3_loads: ``PPO.load`` + ``VecNormalize.load`` repetitions.
    :param mem_counts: numbers of cached adapters measured (0, 10, 100, 1000).
    :param sb3_mem_counts: numbers of full SB3 policies measured (the largest of ``mem_counts`` is
        extrapolated linearly from the last one).
    :param nice: run the wire rows (echo server, policy server, client) at this niceness
        (negative needs root), as a robot would prioritise its control stack over training.
    :param note: what else ran on the machine (replaces the default remark in the output).
    :param show: print the tables on the console.
    :param n_load: requests per path and condition of the load section (default ``n``).
    :param load_block: requests per interleaved block of the load section.
    :return: the figures: ``wire``, ``wire_qos``, ``wire_pinned``, ``stalls``, ``inproc``,
        ``check_cost`` (:func:`~benchmarks.serve_inproc.check_cost`), ``sb3_predict``, ``select_cold``, ``sb3_switch``, ``memory``, ``load``
        (:func:`~benchmarks.serve_load.measure_load`), ``targets`` and the run's header.
    """
    res = _header(n, nice, note)
    obs = np.random.default_rng(0).normal(0.0, 1.0, (1000, OBS_DIM)).astype(np.float32)
    with (
        _quiet("policylib.serve.runtime", "adapters_store"),
        tempfile.TemporaryDirectory(prefix="policylib-bench-serve-") as tmp,
    ):
        t0 = time.time()
        store_dir, _lib = library_with_mem_tasks(Path(tmp) / "lib", max(mem_counts))
        logger.info("library with %d adapters built in %.0f s", max(mem_counts) + 2, time.time() - t0)
        res.update(_wire_variants(store_dir, obs, n, n if n_select is None else n_select, nice))
        res["stalls"] = _stalls()
        res["inproc"] = inproc_act(store_dir, obs, n)
        res["check_cost"] = check_cost(store_dir, obs, n)
        res["sb3_predict"] = sb3_predict_row(store_dir, obs, n)
        res["select_cold"] = cold_selects(store_dir, n_cold)
        res["sb3_switch"] = percentiles(sb3_switch(Path(tmp), sb3_loads).samples_s, 1e3)
        logger.info("in-process and switch rows done")
        res["memory"] = _memory(store_dir, mem_counts, sb3_mem_counts)
        res["load"] = measure_load(store_dir, obs, n if n_load is None else n_load, load_block)
    res["targets"] = _targets(res, max(mem_counts))
    publish(out_md, "serve", res)
    publish(out_md, "serve-load", res)
    if show:
        print_summary(res)
        print_load_summary(res)
    return res


def run_load_bench(
    out_md: Path = Path("docs/benchmarks.md"),
    n: int = 3500,
    *,
    block: int = LOAD_BLOCK,
    note: str | None = None,
    show: bool = True,
) -> dict:
    """Run the load section alone (:func:`~benchmarks.serve_load.measure_load`); write its section.

    :param out_md: the document whose ``serve-load`` section is replaced.
    :param n: requests per path and condition.
    :param block: requests per interleaved block.
    :param note: what else ran on the machine.
    :param show: print the tables on the console.
    :return: the figures: ``load`` and the run's header.
    """
    res = _header(n, None, note)
    obs = np.random.default_rng(0).normal(0.0, 1.0, (1000, OBS_DIM)).astype(np.float32)
    with (
        _quiet("policylib.serve.runtime", "adapters_store"),
        tempfile.TemporaryDirectory(prefix="policylib-bench-load-") as tmp,
    ):
        store_dir, _lib = library_with_mem_tasks(Path(tmp) / "lib", 0)
        res["load"] = measure_load(store_dir, obs, n, block)
    publish(out_md, "serve-load", res)
    if show:
        print_load_summary(res)
    return res


def main(argv: list[str] | None = None) -> None:
    """``python -m benchmarks.serve [run] [--n N] [--only load] [--quick] [--block B] [--out FILE | --docs] [--json]``."""
    p = argparse.ArgumentParser(prog="python -m benchmarks.serve", description="policylib serving benchmark")
    p.add_argument("cmd", nargs="?", choices=["run"], default="run", help="run the benchmark (the default)")
    p.add_argument("--n", type=int, default=None, help="requests per act row and path (10000; 3500 with --only load)")
    p.add_argument("--only", choices=["all", "load"], default="all", help="every section, or the load section alone")
    p.add_argument("--quick", action="store_true", help="every row with few requests (for tests)")
    p.add_argument("--block", type=int, default=LOAD_BLOCK, help="requests per interleaved block (load section)")
    p.add_argument("--note", default=None, help="what else ran on the machine")
    p.add_argument("--out", type=Path, default=None, help=f"markdown file (default: {SCRATCH_DOCS_DIR}/benchmarks.md)")
    p.add_argument("--docs", action="store_true", help=f"write into the tracked {DOCS_DIR}/benchmarks.md")
    p.add_argument("--json", action="store_true", help="print the figures as JSON instead of tables")
    args = p.parse_args(argv)
    if args.out is not None and args.docs:
        p.error("--out and --docs name two places to write: give one")
    args.out = args.out or (DOCS_DIR if args.docs else SCRATCH_DOCS_DIR) / "benchmarks.md"
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    kw: dict[str, Any] = dict(QUICK) if args.quick else {}
    if args.n is not None:
        kw["n"] = args.n
    if args.only == "load":
        res = run_load_bench(args.out, kw.get("n", 3500), block=args.block, note=args.note, show=not args.json)
    else:
        res = run_serve_bench(args.out, note=args.note, show=not args.json, load_block=args.block, **kw)
    if args.json:
        print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
