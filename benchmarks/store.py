"""Benchmark of the adapter store (``policylib bench store``).

Measures, in one run, on a throw-away store in a temp dir:

* ``put`` of a new rank-8 adapter at the paper dims (obs 39, pi/vf
  [400, 400, 400], act 4, LoRA on all 8 Linear layers): validation, sha256,
  temp write, fsync, rename, directory fsync;
* ``put`` of an already stored adapter (dedupe path: verify the stored copy);
* verified ``get``: open, read from the file system, check size and sha256
  -- every time, no in-process cache (the OS page cache is warm, as on a robot
  that switches between a few tasks);
* ``get`` + full format validation, which is what a runtime does before use;
* full-store ``verify`` throughput in MB/s;

and, as the baseline, the SB3 way to switch a task: ``PPO.load`` of a full
policy zip plus ``VecNormalize.load``.  Results are printed as a table and
written between ``<!-- bench:store:start -->`` and ``<!-- bench:store:end -->``
in ``docs/benchmarks.md`` (other sections are left alone).
"""

from __future__ import annotations

import logging
import struct
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from adapters_store import Store, digest_of, formats
from benchmarks.common import machine_info, machine_note, md_table, print_table, sb3_switch
from benchmarks.render import publish
from policylib.spec import ACT_DIM, ACTIVATION, NET_ARCH, OBS_DIM
from policylib.stats import percentiles

log = logging.getLogger(__name__)

__all__ = ["run_store_bench", "TARGET_GET_P99_MS"]

#: The target for a verified get of a rank-8 adapter.
TARGET_GET_P99_MS = 2.0
#: LoRA ``r`` of the benchmark's adapter.
LORA_R = 8
NET = list(NET_ARCH)


def _ms(samples_s: list[float]) -> dict[str, float]:
    """p50, p99 and mean in ms, and the sample count, of timings in seconds."""
    p = percentiles(samples_s, 1e3)
    return {"p50_ms": p["p50"], "p99_ms": p["p99"], "mean_ms": float(np.mean(samples_s)) * 1e3, "n": p["n"]}


def _paper_objects(seed: int = 0) -> tuple[bytes, bytes, int]:
    """A paper-dims base and a rank-8 adapter: ``(base, adapter, offset of log_std in the adapter)``."""
    from safetensors.numpy import save

    rng = np.random.default_rng(seed)
    bmeta = {
        "obs_dim": OBS_DIM,
        "act_dim": ACT_DIM,
        "net_arch": {"pi": NET, "vf": NET},
        "activation": ACTIVATION,
        "obs_norm": {"count": 1e6, "clip": 10.0, "epsilon": 1e-8},
        "task": "bench",
    }
    bt = {
        k: (rng.standard_normal(s) * 0.05).astype(np.float32) for k, s in formats.expected_base_tensors(bmeta).items()
    }
    bt["obs_rms.var"] = np.abs(bt["obs_rms.var"]) + 1.0
    base = save(bt, metadata=formats.make_metadata("base", bmeta))
    targets = list(formats.linear_layer_shapes(bmeta))
    ameta = formats.adapter_meta_v2(
        task="bench",
        r=LORA_R,
        lora_alpha=16.0,
        target_modules=targets,
        base_digest=str(digest_of(base)),
        actor_only=False,
        obs_norm={"count": 1e5, "clip": 10.0, "epsilon": 1e-8},
    )
    at = {
        k: (rng.standard_normal(s) * 0.01).astype(np.float32)
        for k, s in formats.expected_adapter_tensors(ameta, bmeta).items()
    }
    at["obs_rms.var"] = np.abs(at["obs_rms.var"]) + 1.0
    adapter = save(at, metadata=formats.make_metadata("adapter", ameta))
    tensors, _md, off = formats.read_header(adapter)
    return base, adapter, off + tensors["log_std"].offsets[0]


def _sb3_baseline(workdir: Path, iterations: int) -> dict[str, Any]:
    """Timings (ms) of ``PPO.load`` + ``VecNormalize.load`` of a paper-dims policy, and the files' sizes."""
    load = sb3_switch(workdir, iterations)
    return {
        **_ms(load.samples_s),
        "zip_bytes": load.zip_bytes,
        "vecnormalize_bytes": load.vecnormalize_bytes,
        "torch_threads": 1,
    }


#: The operations of the table: (result key, markdown label, console label).
OPERATIONS = (
    ("put_new", "put, new rank-8 adapter (validate + sha256 + write + fsync + rename)", "put (new)"),
    ("put_existing", "put, already stored (dedupe: verify stored copy)", "put (existing)"),
    ("get_verified", "**get, verified (read + size + sha256)**", "get (verified)"),
    ("get_validated", "get + full format validation", "get + validate"),
    ("sb3_load", "baseline: SB3 `PPO.load` + `VecNormalize.load`", "SB3 PPO.load + VecNormalize.load"),
)


def markdown(r: dict[str, Any]) -> str:
    """The markdown of the ``store`` section from the figures of :func:`run_store_bench`."""
    rows = [(label, f"{r[k]['p50_ms']:.3f}", f"{r[k]['p99_ms']:.3f}") for k, label, _ in OPERATIONS]
    v = r["verify"]
    lines = [
        f"Run {r['date']} on {r['machine']}. {r['n']} iterations "
        f"({r['sb3_load']['n']} for the SB3 baseline). Adapter: rank {LORA_R} on all 8 Linear layers of the paper "
        f"network (obs {OBS_DIM}, pi/vf {NET}, act {ACT_DIM}), {r['adapter_bytes'] / 1e3:.0f} kB; "
        f"base {r['base_bytes'] / 1e6:.2f} MB; SB3 zip {r['sb3_load']['zip_bytes'] / 1e6:.2f} MB.",
        "",
        *md_table(("operation", "p50 (ms)", "p99 (ms)"), rows),
        "",
        f"Full-store verify (sha256 + format validation of every object): {v['objects']} objects, "
        f"{v['mb']:.0f} MB in {v['seconds']:.2f} s = **{v['mb_per_s']:.0f} MB/s**.",
        "",
        f"Target: verified get of a rank-8 adapter p99 <= {TARGET_GET_P99_MS:g} ms -- "
        f"**{'met' if r['target_met'] else 'NOT met'}** (p99 {r['get_verified']['p99_ms']:.3f} ms). "
        f"A verified get is {r['speedup_get_vs_sb3_p50']:.0f}x faster than the SB3 load at p50.",
        "",
        "Gets read the object file through the OS page cache (warm, as when a robot switches among a few tasks) "
        "and hash it every time; nothing is cached in the process. Puts fsync the file and its directory, so "
        "they depend on the disk. Other processes on the CPUs (see the load above) make the figures noisy.",
    ]
    return "\n".join(lines)


def _time_puts(
    store: Store, adapter: bytes, log_std_off: int, n: int, rng: np.random.Generator
) -> tuple[list[str], list[float], list[float]]:
    """``n`` puts of distinct adapters, then re-puts of a quarter of them.

    :return: the digests, the seconds of each new put, the seconds of each re-put.
    """
    buf = bytearray(adapter)
    digests, put_new, put_existing = [], [], []
    for i in range(n):
        struct.pack_into("<f", buf, log_std_off, -0.5 + i * 1e-4)
        data = bytes(buf)
        t0 = time.perf_counter()
        digests.append(store.put(data, kind="adapter"))
        put_new.append(time.perf_counter() - t0)
    for i in rng.permutation(n)[: max(1, n // 4)]:
        struct.pack_into("<f", buf, log_std_off, -0.5 + int(i) * 1e-4)
        data = bytes(buf)
        t0 = time.perf_counter()
        store.put(data, kind="adapter")
        put_existing.append(time.perf_counter() - t0)
    return digests, put_new, put_existing


def _time_gets(store: Store, base: bytes, digests: list[str], rng: np.random.Generator) -> tuple[list, list]:
    """Seconds of verified gets, and of gets + full format validation, of every adapter in random order."""
    for _ in range(min(50, len(digests))):  # warm-up
        store.get(digests[0])
    get_s = []
    for i in rng.permutation(len(digests)):
        t0 = time.perf_counter()
        store.get(digests[i])
        get_s.append(time.perf_counter() - t0)
    bmeta = formats.validate_base(store.get(digest_of(base))).meta
    val_s = []
    for i in rng.permutation(len(digests)):
        t0 = time.perf_counter()
        formats.validate_adapter(store.get(digests[i]), bmeta)
        val_s.append(time.perf_counter() - t0)
    return get_s, val_s


def _verify(store: Store) -> dict[str, Any]:
    """Full-store verify: objects, MB, seconds and MB/s."""
    rep = store.verify_report()
    if not rep.ok:  # pragma: no cover - would be a bug
        raise RuntimeError(f"benchmark store failed verification: {rep.problems[:3]}")
    return {
        "objects": rep.objects,
        "mb": rep.bytes / 1e6,
        "seconds": rep.seconds,
        "mb_per_s": rep.bytes / 1e6 / rep.seconds if rep.seconds else float("inf"),
    }


def run_store_bench(out_md: Path = Path("docs/benchmarks.md"), n: int = 2000, *, show: bool = True) -> dict:
    """Run the store benchmark, print a table, and update the ``Store`` section of ``out_md``.

    :param out_md: Markdown file whose ``<!-- bench:store:start/end -->`` section is replaced
        (created, with a ``## Store`` heading, if missing).
    :param n: iterations of each store operation (the SB3 baseline runs ``min(50, n)``).
    :param show: print the table on the console.
    :raises ValueError: if ``n < 1``.
    :return: the figures (milliseconds; ``verify`` in MB/s) and whether the target was met.
    """
    if n < 1:
        raise ValueError("n must be >= 1")
    info = machine_info()
    base, adapter, log_std_off = _paper_objects()
    res: dict[str, Any] = {
        "n": n,
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "machine": machine_note(info),
        "machine_info": info,
        "adapter_bytes": len(adapter),
        "base_bytes": len(base),
        "target_get_p99_ms": TARGET_GET_P99_MS,
    }
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory(prefix="policylib-bench-store-") as tmp:
        store = Store(Path(tmp) / "store")
        store.put(base, kind="base")
        digests, put_new, put_existing = _time_puts(store, adapter, log_std_off, n, rng)
        get_s, val_s = _time_gets(store, base, digests, rng)
        res.update(put_new=_ms(put_new), put_existing=_ms(put_existing), get_verified=_ms(get_s))
        res["get_validated"] = _ms(val_s)
        res["verify"] = _verify(store)
        res["sb3_load"] = _sb3_baseline(Path(tmp), min(50, n))
    res["target_met"] = res["get_verified"]["p99_ms"] <= TARGET_GET_P99_MS
    res["speedup_get_vs_sb3_p50"] = res["sb3_load"]["p50_ms"] / res["get_verified"]["p50_ms"]
    if show:
        print_summary(res)
    publish(out_md, "store", res)
    log.info("wrote the store benchmark to %s", out_md)
    return res


def print_summary(res: dict[str, Any]) -> None:
    """Print the store table, the verify throughput and the target on the console."""
    v = res["verify"]
    rows = [(label, f"{res[k]['p50_ms']:.3f}", f"{res[k]['p99_ms']:.3f}") for k, _, label in OPERATIONS]
    rows += [
        ("verify (MB/s)", f"{v['mb_per_s']:.0f}", ""),
        (f"target: get p99 <= {TARGET_GET_P99_MS:g} ms", "", "met" if res["target_met"] else "NOT met"),
    ]
    title = f"adapter store, paper dims, rank {LORA_R} ({res['n']} iterations)"
    print_table(title, ("operation", "p50 ms", "p99 ms"), rows, caption=res["machine"])
