"""``policylib bench fleet``: many robots in one server process against one server process per robot.

For each robot count (1, 4, 16, 64 by default) two layouts run side by side, on loopback:

- **one process**: ``policylib serve --robot fl-N-0 --robot fl-N-1 ...`` (the base in memory once,
  one adapter cache, one session);
- **one process per robot**: N ``policylib serve --robot sp-N-i`` processes (capped at
  ``max_processes``: beyond it the layout is not run, and the report says so).

Both serve the shipped library (its tasks given round-robin to the robots); both stay up while
the other is measured. Each robot's controller runs in its own client process, as a real
robot's does (:mod:`benchmarks.fleet_client`, one session per process), up to
``client_processes`` per layout (default: one per CPU, :data:`CLIENT_PROCESSES`); beyond it the robots are spread round-robin over that many
processes, each running its robots' controllers as threads on its one session. The client
processes start once per layout and robot count and, like the servers, stay up (idle) while the
other layout is measured. Each controller acts at ``hz`` in a closed loop with think time: it
sends an act, waits for the reply, then sleeps until its next tick (a late reply moves the next
tick, it never bursts). The layouts alternate in blocks of ``seconds``. The report gives the act
round trip p50/p99 over all robots' acts and of the median and the worst robot
(:func:`policylib.stats.percentiles`), and the resident memory of the layout's server processes
(sum of RSS and of PSS). Targets: at 16 robots the one-process server uses <= 1.5x the RSS of a
one-robot server, and its act p99 is <= 1.5x the p99 of one robot served alone at the same rate.
"""

from __future__ import annotations

import contextlib
import logging
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.batching import LAYOUT_NOTE, cpu_per_act_us, cpu_seconds, fleet_targets
from benchmarks.common import (
    BENCH_MD,
    machine_info,
    machine_note,
    md_table,
    met,
    print_table,
    repo_env,
    stop_processes,
)
from benchmarks.fleet_client import READY_TIMEOUT, ClientProcess, stop_clients
from policylib.stats import percentiles

logger = logging.getLogger(__name__)

#: Robot counts of a full run.
COUNTS = (1, 4, 16, 64, 128)
#: The settings of ``--quick``: every layout and section, few acts (for tests).
QUICK: dict[str, Any] = {"counts": (1, 2), "seconds": 2.0, "blocks": 1}
#: Memory and p99 targets at this robot count (one process against a one-robot server).
TARGET_ROBOTS = 16
TARGET_RATIO = 1.5
#: The most client processes per layout (more robots: spread round-robin over this many): one per CPU.
#: Measured on 2 cores: 16 controllers as threads of one process queue on its one GIL, and 16
#: client processes (16 zenoh sessions) saturate the cores; either way the clients, not the
#: server, set the 16-robot p99 (docs/performance-notes.md, "Many robots per process").
CLIENT_PROCESSES = max(1, os.cpu_count() or 1)
LAYOUTS = {
    "one": "one process",
    "threads": "one process, an act thread per robot",
    "per-robot": "one process per robot",
}


@dataclass
class Layout:
    """The server and client processes of one layout at one robot count, and their robots."""

    name: str
    robots: list[str]
    endpoints: list[str] = field(default_factory=list)
    procs: list[subprocess.Popen] = field(default_factory=list)
    logs: list[Path] = field(default_factory=list)
    endpoint_of: dict[str, str] = field(default_factory=dict)
    clients: list[ClientProcess] = field(default_factory=list)
    samples: dict[str, list[float]] = field(default_factory=dict)
    failed: int = 0
    cpu_s: float = 0.0  # the server processes' CPU time over the measured blocks
    loads: list[float] = field(default_factory=list)  # the 1-minute load average at each block's start


def _store(workdir: Path) -> tuple[Path, list[str]]:
    """A store seeded from the shipped library; its directory and its tasks."""
    from adapters_store import Store
    from policylib.library import LIBRARY_DIR
    from policylib.library.seed import seed_store

    store = Store(workdir / "store")
    seed_store(store, LIBRARY_DIR)
    return workdir / "store", sorted(store.refs())


def _start(layout: Layout, store_dir: Path, workdir: Path, groups: list[list[str]]) -> None:
    """One ``policylib serve`` per group of robot ids (all robots of a group in that process)."""
    from policylib.serve.zconfig import free_port, tcp_endpoint

    env = repo_env(OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    for group in groups:
        endpoint = tcp_endpoint(free_port())
        log = workdir / f"server-{group[0]}.log"
        cmd = [sys.executable, "-m", "policylib", "serve", "--store", str(store_dir), "--listen", endpoint]
        cmd += [a for r in group for a in ("--robot", r)]
        cmd += ["--no-batch"] if layout.name == "threads" else []
        with log.open("w") as err:
            layout.procs.append(subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=err))
        layout.endpoints.append(endpoint)
        layout.logs.append(log)
        layout.endpoint_of.update(dict.fromkeys(group, endpoint))


def spread(robots: list[str], processes: int) -> list[list[str]]:
    """The robots of each client process: one each up to ``processes``, beyond it round-robin."""
    return [robots[i::processes] for i in range(min(processes, len(robots)))]


def _start_clients(layout: Layout, tasks: list[str], workdir: Path, processes: int) -> None:
    """The layout's client processes (not waited for); robot ``i`` gets task ``i`` round-robin."""
    task_of = {r: tasks[i % len(tasks)] for i, r in enumerate(layout.robots)}
    for group in spread(layout.robots, processes):
        endpoints = list(dict.fromkeys(layout.endpoint_of[r] for r in group))
        log = workdir / f"client-{group[0]}.log"
        layout.clients.append(ClientProcess(group, [task_of[r] for r in group], endpoints, log, READY_TIMEOUT))


def _servers_run(layout: Layout) -> None:
    """Raise if one of the layout's server processes exited."""
    from policylib.errors import NotReachable

    for p, log in zip(layout.procs, layout.logs, strict=True):
        if p.poll() is not None:
            raise NotReachable(f"a server of the {LAYOUTS[layout.name]} layout exited ({p.returncode}); see {log}")


def _stop(layouts: list[Layout]) -> None:
    """Stop the client processes, then the servers, and wait for all of them."""
    try:
        stop_clients([c for lay in layouts for c in lay.clients])
    finally:
        stop_processes([p for lay in layouts for p in lay.procs])


def _block(layout: Layout, hz: float, seconds: float) -> None:
    """One measured block: every robot's controller at once, phases spread over one period."""
    n = len(layout.robots)
    phase = {r: i / n for i, r in enumerate(layout.robots)}
    cpu0 = cpu_seconds(p.pid for p in layout.procs)
    layout.loads.append(os.getloadavg()[0])
    for c in layout.clients:
        c.send(seconds, hz, {r: phase[r] for r in c.robots})
    for c in layout.clients:
        out = c.result(seconds, check=lambda: _servers_run(layout))
        for r in c.robots:
            layout.samples.setdefault(r, []).extend(float(x) for x in out["rtt"][r])
            layout.failed += int(out["failed"][r])
    layout.cpu_s += cpu_seconds(p.pid for p in layout.procs) - cpu0


def _memory(layout: Layout) -> dict[str, Any]:
    """RSS and PSS of the layout's server processes (sums, and each process's RSS)."""
    import psutil

    rss, pss = [], []
    for p in layout.procs:
        with contextlib.suppress(psutil.Error):
            info = psutil.Process(p.pid).memory_full_info()
            rss.append(int(info.rss))
            pss.append(int(getattr(info, "pss", info.rss)))
    return {"rss": sum(rss), "pss": sum(pss), "rss_each": rss, "processes": len(layout.procs)}


def _summary(layout: Layout) -> dict[str, Any]:
    """Pooled and per-robot act percentiles (µs) of one layout."""
    per_robot = {r: percentiles(s, scale=1e6) for r, s in layout.samples.items() if s}
    pooled = percentiles([x for s in layout.samples.values() for x in s], scale=1e6)
    p50s = sorted(p["p50"] for p in per_robot.values())
    p99s = sorted(p["p99"] for p in per_robot.values())
    return {
        "robots": len(layout.robots),
        "pooled": pooled,
        "per_robot": {r: {"p50": p["p50"], "p99": p["p99"], "n": p["n"]} for r, p in per_robot.items()},
        "median_robot_p50": float(np.median(p50s)) if p50s else float("nan"),
        "median_robot_p99": float(np.median(p99s)) if p99s else float("nan"),
        "worst_robot_p99": p99s[-1] if p99s else float("nan"),
        "failed": layout.failed,
        "cpu_per_act_us": cpu_per_act_us(layout.cpu_s, sum(len(s) for s in layout.samples.values())),
        "load": [min(layout.loads), max(layout.loads)] if layout.loads else None,
        "client_processes": len(layout.clients),
        "client_pids": [c.pid for c in layout.clients],
    }


def _measure_count(
    n: int,
    store_dir: Path,
    tasks: list[str],
    workdir: Path,
    *,
    hz: float,
    seconds: float,
    blocks: int,
    max_processes: int,
    client_processes: int,
    threads: bool = False,
) -> dict[str, Any]:
    """Both layouts at ``n`` robots: start, select, alternate blocks, memory; the per-layout results."""
    layouts = [Layout("one", [f"fl-{n}-{i}" for i in range(n)])]
    if threads and n > 1:  # one robot is never batched: the row would repeat the first
        layouts.append(Layout("threads", [f"th-{n}-{i}" for i in range(n)]))
    skipped = None
    if n <= max_processes:
        layouts.append(Layout("per-robot", [f"sp-{n}-{i}" for i in range(n)]))
    else:
        skipped = f"{n} one-robot processes not run (capped at {max_processes}: --max-processes)"
    try:
        for lay in layouts:
            _start(lay, store_dir, workdir, [[r] for r in lay.robots] if lay.name == "per-robot" else [lay.robots])
        for lay in layouts:
            _start_clients(lay, tasks, workdir, client_processes)
        for lay in layouts:
            for c in lay.clients:
                c.wait_ready(check=lambda lay=lay: _servers_run(lay))
        for b in range(blocks):
            for lay in layouts if b % 2 == 0 else layouts[::-1]:
                logger.info("fleet bench: %d robots, %s, block %d", n, LAYOUTS[lay.name], b + 1)
                _block(lay, hz, seconds)
        res: dict[str, Any] = {lay.name: {**_summary(lay), "memory": _memory(lay)} for lay in layouts}
        if n == 1:  # both layouts serve one robot from one process: one configuration, pooled
            res["alone"] = percentiles([x for lay in layouts for s in lay.samples.values() for x in s], scale=1e6)
    finally:
        _stop(layouts)
    if skipped:
        res["skipped"] = skipped
    return res


def _targets(results: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """The memory and p99 targets at :data:`TARGET_ROBOTS` robots (``None`` where not measured)."""
    one = results.get(1, {})
    alone = one.get("per-robot") or one.get("one")
    at = results.get(TARGET_ROBOTS)
    if at is None or alone is None:
        return {"robots": TARGET_ROBOTS, "memory_ratio": None, "p99_ratio": None}
    one_robot_rss = float(np.median(at["per-robot"]["memory"]["rss_each"])) if "per-robot" in at else None
    one_robot_rss = one_robot_rss or float(alone["memory"]["rss"])
    mem_ratio = at["one"]["memory"]["rss"] / one_robot_rss
    # One robot alone: both one-robot rows pooled (the same configuration measured twice).
    alone_p99 = (one.get("alone") or alone["pooled"])["p99"]
    p99_ratio = at["one"]["pooled"]["p99"] / alone_p99
    return {
        "robots": TARGET_ROBOTS,
        "memory_ratio": mem_ratio,
        "memory_met": mem_ratio <= TARGET_RATIO,
        "one_robot_rss": one_robot_rss,
        "p99_ratio": p99_ratio,
        "alone_p99": alone_p99,
        "p99_met": p99_ratio <= TARGET_RATIO,
    }


def _rows(results: dict[Any, dict[str, Any]]) -> list[list[str]]:
    rows = []
    for n, res in sorted(results.items(), key=lambda kv: int(kv[0])):  # int keys, or str from a record
        for name, label in LAYOUTS.items():
            r = res.get(name)
            if r is None and name == "threads":
                continue
            if r is None:
                rows.append([str(n), label, "—", "—", "not run", "", "", "", "", "", "", "", ""])
                continue
            m, p = r["memory"], r["pooled"]
            rows.append(
                [
                    str(n),
                    label,
                    str(m["processes"]),
                    str(r["client_processes"]),
                    f"{p['n']:,}" + (f" ({r['failed']} failed)" if r["failed"] else ""),
                    f"{p['p50']:.0f}",
                    f"{p['p99']:.0f}",
                    f"{r['median_robot_p99']:.0f}",
                    f"{r['worst_robot_p99']:.0f}",
                    f"{r['cpu_per_act_us']:.0f}",
                    "{:.1f}-{:.1f}".format(*r["load"]) if r.get("load") else "",
                    f"{m['rss'] / 1e6:.0f}",
                    f"{m['pss'] / 1e6:.0f}",
                ]
            )
    return rows


HEADER = [
    "robots",
    "layout",
    "server processes",
    "client processes",
    "acts",
    "act p50 (µs)",
    "act p99 (µs)",
    "median robot p99 (µs)",
    "worst robot p99 (µs)",
    "server CPU per act (µs)",
    "load",
    "RSS (MB)",
    "PSS (MB)",
]


def controllers_text(counts: list[int], processes: int) -> str:
    """How the controllers ran: one client process per robot, or spread over ``processes`` of them."""
    most = max(counts)
    if most <= processes:
        return (
            f"Each robot's controller runs in its own client process, with its own session ({most} client "
            f"processes at {most} robots)."
        )
    return (
        f"Each robot's controller runs in its own client process up to {processes} robots; at more robots the "
        f"controllers are spread over {processes} client processes (threads on one session per process)."
    )


def markdown(r: dict[str, Any]) -> str:
    """The Fleet section of docs/benchmarks.md."""
    s, t = r["settings"], r["targets"]
    lines = [
        f"Generated by `policylib bench fleet` on {r['date']}: {r['machine']}. {r.get('note') or ''}".rstrip(),
        "",
        f"Each robot's controller acts at {s['hz']:g} Hz in a closed loop with think time, on loopback. "
        f"{controllers_text(s['counts'], s['client_processes'])} Both layouts' client and server processes stay "
        f"up while the other layout is measured; the two layouts alternate in {s['blocks']} block(s) of "
        f"{s['seconds']:g} s per robot count. The act round trip is the client's (`PolicyClient.act`); RSS and PSS "
        f"are sums over the layout's server processes. Robots get the shipped library's {s['tasks']} tasks "
        "round-robin.",
        "",
        *md_table(HEADER, _rows(r["results"]), align="ll" + "r" * (len(HEADER) - 2)),
        "",
    ]
    lines += [
        f"- {res['skipped']}."
        for _, res in sorted(r["results"].items(), key=lambda kv: int(kv[0]))
        if res.get("skipped")
    ]
    lines += [f"- {LAYOUT_NOTE}"] if any("threads" in res for res in r["results"].values()) else []
    lines += fleet_targets(r["results"])
    if t["memory_ratio"] is None:
        lines.append(f"- Targets at {TARGET_ROBOTS} robots: not measured in this run.")
    else:
        lines += [
            f"- Memory at {TARGET_ROBOTS} robots: the one-process server's RSS is {t['memory_ratio']:.2f}x a one-robot "
            f"server's ({t['one_robot_rss'] / 1e6:.0f} MB); target <= {TARGET_RATIO:g}x: {met(t['memory_met'])}.",
            f"- Act p99 at {TARGET_ROBOTS} robots: {t['p99_ratio']:.2f}x the p99 of one robot served alone at the "
            f"same rate ({t['alone_p99']:.0f} µs, both one-robot rows' acts pooled); target <= {TARGET_RATIO:g}x: {met(t['p99_met'])}.",
        ]
    return "\n".join(lines)


def run_fleet_bench(
    out_md: Path | None = BENCH_MD,
    *,
    counts: tuple[int, ...] = COUNTS,
    hz: float = 50.0,
    seconds: float = 10.0,
    blocks: int = 3,
    max_processes: int = 16,
    client_processes: int = CLIENT_PROCESSES,
    quick: bool = False,
    note: str | None = None,
    threads: bool = True,
) -> dict[str, Any]:
    """Run the fleet benchmark; write its section of ``out_md`` (unless ``None``) and print the table.

    :param counts: robot counts.
    :param hz: each controller's rate.
    :param seconds: length of one block.
    :param blocks: blocks per layout and count (the layouts alternate).
    :param max_processes: the most one-robot processes started at once (more: that layout is not run).
    :param client_processes: the most client processes per layout (one robot's controller each; more robots:
        spread round-robin over this many, as threads of each process).
    :param quick: :data:`QUICK` settings (for tests).
    :param note: what else ran on the machine.
    :param threads: also run the one-process layout with an act thread per robot (``serve --no-batch``)
        beside the batched one, from 2 robots on.
    :return: the results, settings and targets (each layout's ``client_pids``: its client processes, all ended).
    :raises ConfigError: ``client_processes`` below 1.
    """
    from benchmarks.render import publish
    from policylib.errors import ConfigError

    if client_processes < 1:
        raise ConfigError(f"client_processes must be at least 1, got {client_processes}")
    if quick:
        counts, seconds, blocks = QUICK["counts"], QUICK["seconds"], QUICK["blocks"]
    info = machine_info()
    results: dict[int, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="policylib-bench-fleet-") as tmp:
        workdir = Path(tmp)
        store_dir, tasks = _store(workdir)
        for n in counts:
            kw = {"hz": hz, "seconds": seconds, "blocks": blocks, "max_processes": max_processes}
            kw.update(client_processes=client_processes, threads=threads)
            results[n] = _measure_count(n, store_dir, tasks, workdir, **kw)
    settings = {"counts": list(counts), "hz": hz, "seconds": seconds, "blocks": blocks, "tasks": len(tasks)}
    settings.update(max_processes=max_processes, client_processes=client_processes)
    r = {
        "date": time.strftime("%Y-%m-%d"),
        "machine": machine_note(info),
        "note": note,
        "settings": settings,
        "results": results,
    }
    r["targets"] = _targets(results)
    print_table("policylib bench fleet", HEADER, _rows(results), align="ll" + "r" * (len(HEADER) - 2))
    if out_md is not None:
        publish(Path(out_md), "fleet", r)
    return r
