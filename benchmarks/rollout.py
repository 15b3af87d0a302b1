"""``policylib bench rollout``: how long one publish takes to reach 3 and 10 robots, by link condition.

The fleet runs in a network lab (``tests/netlab`` of a checkout: one Linux network namespace per
host on a bridge; root only): a zenoh router, ``policylib registry serve`` and up to ten
``policylib serve --registry`` robots, each its own process in its own namespace, with the TLS
configs and per-robot ACL of ``policylib secure init --robot ...``. Each robot reaches the router
through a fault proxy of its own (in the router's namespace), whose link condition the benchmark
sets: clean, 50 ms one way, 50 ms one way with a 200 ms stall per second on average.

One trial publishes a new adapter with the trainer's certificate, then selects it on every robot
at once with the supervisor's (:class:`supervisor.rollout.FleetSupervisor`); it measures the
publish, each robot's select round trip as the supervisor sees it (``round_trip_ms``: a fetch
from the registry, the checks, the store write and the swap, and the way there and back), and the time from the publish to the last robot's ack.
"""

from __future__ import annotations

import logging
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.common import BENCH_MD, machine_info, machine_note, md_table, print_table, repo_env
from policylib.stats import percentiles

logger = logging.getLogger(__name__)

COUNTS = (3, 10)
#: link condition -> the fault proxy's settings on every robot's link
CONDITIONS: dict[str, dict[str, float]] = {
    "clean": {},
    "50 ms": {"delay_s": 0.05},
    "50 ms + stalls": {"delay_s": 0.05, "stall_rate_hz": 1.0, "stall_s": 0.2},
}
PORT = 7447
HEADER = (
    "robots",
    "link",
    "trials",
    "publish ms (median)",
    "select round trip ms p50",
    "select round trip ms max",
    "all acked ms (median)",
    "all acked ms max",
)


def _netlab(repo: Path) -> Any:
    """The network lab of the checkout's tests (``tests/netlab``)."""
    tests = repo / "tests"
    if not (tests / "netlab").is_dir():
        raise RuntimeError(f"bench rollout needs a checkout with tests/netlab (not found under {repo})")
    if str(tests) not in sys.path:
        sys.path.insert(0, str(tests))
    import netlab

    return netlab


class _LabFleet:
    """The router, the registry and ``n`` robots in the lab, each robot behind its own proxy."""

    def __init__(self, netlab: Any, root: Path, n: int) -> None:
        from policylib.library.placeholder import build_placeholder_library
        from policylib.serve.secure_fleet import init_fleet

        self.root, self.netlab = root, netlab
        self.robots = [f"r{i + 1}" for i in range(n)]
        lib = build_placeholder_library(root / "lib", ("reach-v3",))
        self.store, self.bundle = root / "lib" / "store", (root / "lib" / "files" / "reach-v3.safetensors").read_bytes()
        self.lab = netlab.Lab().__enter__()  # tag: $POLICYLIB_NETLAB_TAG
        self.procs: list[subprocess.Popen] = []
        self.lib = lib
        router = self.router = self.lab.add_host("router")
        self.pki = root / "pki"
        init_fleet(self.pki, self.robots, (router.addr, "127.0.0.1"), port=PORT)
        self.outside = netlab.FaultProxy((router.addr, PORT), target_ns=router.ns).start()
        self.proxies = []
        self._popen(router, "router", "secure", "router", str(self.pki))
        time.sleep(2.0)
        self._popen(self.lab.add_host("registry"), "registry", "registry", "serve", "--store", str(self._copy("registry")),
                    *self._via("registry", PORT))  # fmt: skip
        for i, r in enumerate(self.robots):
            proxy = netlab.FaultProxy((router.addr, PORT), ("0.0.0.0", PORT + 1 + i), listen_ns=router.ns,
                                      target_ns=router.ns).start()  # fmt: skip
            self.proxies.append(proxy)
            self._popen(self.lab.add_host(r), r, "serve", "--store", str(self._copy(r)), "--robot", r, "--registry",
                        "--task", "reach-v3", *self._via(f"{r}-server", PORT + 1 + i))  # fmt: skip

    def _copy(self, name: str) -> Path:
        import shutil

        dest = self.root / f"{name}-store"
        shutil.copytree(self.store, dest)
        shutil.rmtree(dest / "runtime", ignore_errors=True)
        return dest

    def _via(self, name: str, port: int) -> list[str]:
        return ["--zenoh-config", str(self.pki / f"{name}.json5"), "--connect", f"tls/{self.router.addr}:{port}"]

    def _popen(self, host: Any, name: str, *args: str) -> None:
        log = open(self.root / f"{name}.log", "ab")
        argv = [sys.executable, "-m", "policylib", *args]
        self.procs.append(host.popen(argv, env=repo_env(), stdout=log, stderr=log))

    def conf(self, name: str) -> Any:
        from policylib.serve import zconfig

        ep = f"tls/127.0.0.1:{self.outside.address[1]}"
        return zconfig.build_config(None, connect=[ep], config_file=self.pki / f"{name}.json5")

    def wait_ready(self, timeout: float = 120.0) -> None:
        from policylib.serve.client import PolicyClient

        for r in self.robots:
            with PolicyClient(r, self.conf("operator"), timeout=10) as c:
                c.wait_ready(timeout=timeout)

    def close(self) -> None:
        for p in [*self.proxies, self.outside]:
            p.close()
        self.lab.close()


def _variant(bundle: bytes, task: str, scale: float) -> bytes:
    """A new valid adapter for ``task``: ``lora_B`` scaled (a fresh digest for every trial)."""
    import numpy as np
    from safetensors.numpy import load, save

    from adapters_store import formats

    tensors, parsed = load(bundle), formats.parse_object(bundle)
    for k in tensors:
        if k.endswith(".lora_B"):
            tensors[k] = (tensors[k] * np.float32(scale)).astype(np.float32)
    return save(tensors, metadata=formats.make_metadata("adapter", dict(parsed.meta, task=task)))


def _trial(fleet: _LabFleet, robots: list[str], k: int) -> dict[str, Any]:
    from policylib.serve.registry import publish_adapter
    from supervisor.rollout import FleetSupervisor

    task = f"rollout{k}-v3"
    bundle = _variant(fleet.bundle, task, 1.0 + 0.01 * k)
    with FleetSupervisor(fleet.conf("supervisor"), timeout=120) as sup:
        t0 = time.perf_counter()
        publish_adapter(bundle, task, fleet.conf("trainer"))
        t1 = time.perf_counter()
        done: dict[str, float] = {}

        def one(r: str) -> Any:
            s = time.perf_counter()
            ack = sup.select_one(r, task)
            done[r] = (time.perf_counter() - s, time.perf_counter())
            return ack

        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=len(robots)) as pool:
            acks = list(pool.map(one, robots))
    failed = [a for a in acks if not (a.ok and a.fetched)]
    if failed:
        raise RuntimeError(f"trial {k}: {[(a.robot, a.error) for a in failed]}")
    return {
        "publish_ms": (t1 - t0) * 1e3,
        "round_trip_ms": [done[r][0] * 1e3 for r in robots],  # each select as the supervisor saw it
        "all_ms": (max(v[1] for v in done.values()) - t0) * 1e3,
    }


def run_rollout_bench(
    out_md: Path | None = BENCH_MD, *, counts: tuple[int, ...] = COUNTS, trials: int = 3, note: str | None = None
) -> dict[str, Any]:
    """Run the rollout benchmark (root: network namespaces); write its section of ``out_md`` and return the results."""
    repo = Path(__file__).resolve().parents[1]
    netlab = _netlab(repo)
    reason = netlab.unavailable_reason()
    if reason is not None:
        raise RuntimeError(f"bench rollout needs the network lab: {reason}")
    info = machine_info()
    results: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="policylib-bench-rollout-") as tmp:
        fleet = _LabFleet(netlab, Path(tmp), max(counts))
        try:
            fleet.wait_ready()
            k = 0
            for cond, faults in CONDITIONS.items():
                for p in fleet.proxies:
                    p.set(**{"delay_s": 0.0, "stall_rate_hz": 0.0, **faults})
                for n in counts:
                    rows = []
                    for _ in range(trials):
                        k += 1
                        rows.append(_trial(fleet, fleet.robots[:n], k))
                    results.append({"robots": n, "link": cond, "trials": rows})
        finally:
            fleet.close()
    r = {"date": time.strftime("%Y-%m-%d"), "machine": machine_note(info), "note": note, "results": results}
    print_table("policylib bench rollout", HEADER, _rows(results), align="rl" + "r" * (len(HEADER) - 2))
    if out_md is not None:
        from benchmarks.render import publish

        publish(Path(out_md), "rollout", r)
    return r


def _rows(results: list[dict[str, Any]]) -> list[list[Any]]:
    rows = []
    for res in results:
        t = res["trials"]
        sel = [x for tr in t for x in tr["round_trip_ms"]]
        alls = [tr["all_ms"] for tr in t]
        pub, p_sel, p_all = (percentiles(v)["p50"] for v in ([tr["publish_ms"] for tr in t], sel, alls))
        rows.append([res["robots"], res["link"], len(t), f"{pub:.0f}", f"{p_sel:.0f}", f"{max(sel):.0f}",
                     f"{p_all:.0f}", f"{max(alls):.0f}"])  # fmt: skip
    return rows


def markdown(r: dict[str, Any]) -> str:
    """The section of docs/benchmarks.md."""
    lines = [
        "Generated by `policylib bench rollout` (root: network namespaces) on "
        f"{r['date']}: {r['machine']}.{(' ' + r['note']) if r.get('note') else ''}",
        "",
        "A router, a registry and each robot in a network namespace of its own, with the TLS configs and the "
        "per-robot ACL of `secure init`; every robot reaches the router through a fault proxy set to the link "
        "condition. A trial publishes a new adapter (67 KB, one chunk) with the trainer's certificate, then "
        "selects it on every robot at once with the supervisor's: each select fetches, checks, stores and swaps. "
        "*publish*: `publish_adapter`, opening its TLS session included; *all acked*: from the publish to the last robot's ack.",
        "",
        *md_table(HEADER, _rows(r["results"]), align="rl" + "r" * (len(HEADER) - 2)),
    ]
    return "\n".join(lines)
