"""``policylib bench prefetch``: select times inside a plan (the next task prefetched) against cold selects.

One robot (``policylib serve``, its own process) and the supervisor (this process, the
:class:`supervisor.api.Supervisor` that ``policylib-supervisor run`` uses) are clients of a zenoh
router on loopback. Every select is of an adapter the robot never loaded: a fresh variant of a
shipped adapter (its ``lora_B`` scaled), under a task name of its own. Two sources:

- ``local``: the variants are in the robot's store; a cold select reads, verifies and validates
  the adapter, then swaps;
- ``registry``: the variants are only in the store of a ``policylib registry serve`` process; the
  robot runs ``serve --registry`` and a cold select fetches, verifies, stores, then swaps.

Each round runs one plan of ``steps`` duration steps with ``prefetch: false`` (every select
cold) and one of ``steps + 1`` steps with prefetch on (each step prefetches the next step's task
while it runs; the first select of that plan is cold and not counted). Rounds alternate the two
plans. Figures: the select's round trip as the supervisor sees it (``round_trip_ms``) and the robot's
own time in the select after any fetch (``select_ms``), p50 and p99, and how many of the selects the robot said were cache hits.
No controller acts meanwhile.
"""

from __future__ import annotations

import logging
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from benchmarks.common import BENCH_MD, machine_info, machine_note, md_table, print_table, repo_env, stop_processes
from policylib.stats import percentiles

logger = logging.getLogger(__name__)

__all__ = ["SOURCES", "markdown", "run_prefetch_bench"]

ROBOT = "bench-prefetch"
#: source -> what its cold select does (for the table)
SOURCES: dict[str, str] = {
    "local": "read from the robot's store, verified, swapped",
    "registry": "fetched from the registry, verified, stored, swapped",
}
HEADER = (
    "source",
    "selects",
    "cold round trip ms p50",
    "cold p99",
    "in a plan p50",
    "in a plan p99",
    "cold robot select ms p99",
    "in a plan robot select p99",
    "cached (cold / plan)",
)


class _Robot:
    """A router (this process), the robot's server and, for ``registry``, a registry process."""

    def __init__(self, root: Path, source: str, store: Path, first_task: str) -> None:
        from policylib.serve import zconfig

        self.root, self.source, self.procs = root, source, []
        self.endpoint = zconfig.tcp_endpoint(zconfig.free_port())
        self.router = zconfig.open_session(zconfig.build_config("router", listen=[self.endpoint]))
        self.conf = zconfig.client_config([self.endpoint], mode="client")
        via = ["--mode", "client", "--connect", self.endpoint]
        robot_store = root / "robot-store"
        _copy_store(store, robot_store)
        if source == "registry":
            self.registry_store = root / "registry-store"
            _copy_store(store, self.registry_store)
            self._start("registry", "registry", "serve", "--store", str(self.registry_store), *via)
        self.store = self.registry_store if source == "registry" else robot_store
        extra = ["--registry"] if source == "registry" else []
        self._start("robot", "serve", "--store", str(robot_store), "--robot", ROBOT, "--task", first_task, *via, *extra)
        self._wait(first_task)

    def _start(self, name: str, *args: str) -> None:
        log = open(self.root / f"{name}.log", "ab")
        argv = [sys.executable, "-m", "policylib", *args]
        self.procs.append(subprocess.Popen(argv, env=repo_env(OPENBLAS_NUM_THREADS="1"), stdout=log, stderr=log))

    def _wait(self, task: str, timeout: float = 120.0) -> None:
        from policylib.serve.client import PolicyClient

        with PolicyClient(ROBOT, self.conf, timeout=10) as c:
            c.wait_ready(timeout=timeout)
            deadline = time.monotonic() + timeout
            while self.source == "registry" and c.select(task).registry != "current":  # the registry's route is up
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the robot reaches no registry (logs in {self.root})")
                time.sleep(0.5)

    def close(self) -> None:
        stop_processes(self.procs)
        self.router.close()


def _copy_store(src: Path, dest: Path) -> None:
    import shutil

    shutil.copytree(src, dest)
    shutil.rmtree(dest / "runtime", ignore_errors=True)


def _seed(root: Path) -> tuple[Path, str, bytes]:
    """A store seeded from the shipped library; its directory, its first task and that task's adapter."""
    from adapters_store import Store
    from policylib.library import LIBRARY_DIR
    from policylib.library.seed import seed_store

    store = Store(root / "seed")
    seed_store(store, LIBRARY_DIR)
    task, digest = sorted(store.refs().items())[0]
    return root / "seed", task, store.get(str(digest))


def _plan_steps(robot: _Robot, bundle: bytes, names: list[str], duration_s: float) -> list[Any]:
    """Fresh adapters for ``names`` in the source's store; the plan steps that select them."""
    from adapters_store import Store
    from benchmarks.rollout import _variant
    from supervisor.api import PlanStep

    store = Store(robot.store)
    for i, name in enumerate(names):
        store.add_adapter(_variant(bundle, name, 1.0 + 1e-3 * (i + 1)), name)  # a digest of its own
    return [PlanStep(task=name, duration=duration_s) for name in names]


def _run_source(source: str, root: Path, steps: int, rounds: int, duration_s: float) -> dict[str, Any]:
    from supervisor.api import Plan, Supervisor

    seed, first, bundle = _seed(root)
    robot = _Robot(root, source, seed, first)
    out: dict[str, Any] = {"source": source, "cold": [], "plan": []}
    try:
        with Supervisor(ROBOT, robot.conf, timeout=60) as sup:
            for r in range(rounds):
                cold = _plan_steps(robot, bundle, [f"cold{r}-{i}-v3" for i in range(steps)], duration_s)
                warm = _plan_steps(robot, bundle, [f"plan{r}-{i}-v3" for i in range(steps + 1)], duration_s)
                out["cold"] += [_row(s) for s in sup.run(Plan(steps=cold, prefetch=False))]
                out["plan"] += [_row(s) for s in sup.run(Plan(steps=warm, prefetch=True))[1:]]
    finally:
        robot.close()
    return out


def _row(step: Any) -> dict[str, Any]:
    return {
        "task": step.task,
        "round_trip_ms": step.round_trip_ms,
        "select_ms": step.select_ms,
        "cached": step.cached,
        "elapsed_s": step.elapsed_s,
        "prefetch": (step.prefetch or {}).get("source"),
    }


def run_prefetch_bench(
    out_md: Path | None = BENCH_MD,
    *,
    sources: tuple[str, ...] = tuple(SOURCES),
    steps: int = 20,
    rounds: int = 2,
    duration_s: float = 0.2,
    note: str | None = None,
    on_source: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run the benchmark; write its record and section of ``out_md`` (unless ``None``) and return the record.

    :param sources: ``local`` and/or ``registry`` (see the module docstring).
    :param steps: cold selects per round (the prefetched plan has one step more).
    :param rounds: rounds per source (a cold plan, then a prefetched one).
    :param duration_s: each step's duration.
    :raises ValueError: an unknown source.
    """
    unknown = sorted(set(sources) - set(SOURCES))
    if unknown:
        raise ValueError(f"unknown source(s) {unknown}; expected {', '.join(SOURCES)}")
    info = machine_info()
    results = []
    with tempfile.TemporaryDirectory(prefix="policylib-bench-prefetch-") as tmp:
        for source in sources:
            if on_source is not None:
                on_source(source)
            results.append(_run_source(source, Path(tmp) / source, steps, rounds, duration_s))
    r = {
        "date": time.strftime("%Y-%m-%d"),
        "machine": machine_note(info),
        "note": note,
        "steps": steps,
        "rounds": rounds,
        "duration_s": duration_s,
        "results": results,
    }
    print_table("policylib bench prefetch", HEADER, rows(results), align="l" + "r" * (len(HEADER) - 1))
    if out_md is not None:
        from benchmarks.render import publish

        publish(Path(out_md), "prefetch", r)
    return r


def rows(results: list[dict[str, Any]]) -> list[list[Any]]:
    """The table's rows: one per source."""
    out = []
    for res in results:
        cold, plan = res["cold"], res["plan"]
        c_sel, p_sel = (percentiles([s["round_trip_ms"] for s in v]) for v in (cold, plan))
        c_swap, p_swap = (percentiles([s["select_ms"] for s in v]) for v in (cold, plan))
        cached = f"{sum(s['cached'] for s in cold)}/{len(cold)} / {sum(s['cached'] for s in plan)}/{len(plan)}"
        out.append([res["source"], f"{len(cold)} + {len(plan)}", f"{c_sel['p50']:.2f}", f"{c_sel['p99']:.2f}",
                    f"{p_sel['p50']:.2f}", f"{p_sel['p99']:.2f}", f"{c_swap['p99']:.2f}", f"{p_swap['p99']:.2f}",
                    cached])  # fmt: skip
    return out


def markdown(r: dict[str, Any]) -> str:
    """The section of docs/benchmarks.md."""
    sources = "; ".join(f"*{res['source']}*: a cold select is {SOURCES[res['source']]}" for res in r["results"])
    lines = [
        f"Generated by `policylib bench prefetch` on {r['date']}: {r['machine']}."
        f"{(' ' + r['note']) if r.get('note') else ''}",
        "",
        "One robot (`policylib serve`) and the supervisor's `Supervisor.run` (what `policylib-supervisor run` "
        "does) over a zenoh router on loopback; every select is of an adapter the robot never loaded. "
        f"Each of {r['rounds']} rounds runs a plan of {r['steps']} steps of {r['duration_s']:g} s with "
        "`prefetch: false` (*cold*), then one with prefetch on (*in a plan*: each step prefetches the next "
        f"step's task while it runs; its first select, cold, is not counted). {sources}. "
        "*round trip ms*: what the supervisor sees; *robot select ms*: the robot's own time in the select after "
        "any fetch (the adapter's load on a miss, building the policy, writing the state file); *cached*: "
        "selects whose ack said `cached`. No controller acts meanwhile.",
        "",
        *md_table(HEADER, rows(r["results"]), align="l" + "r" * (len(HEADER) - 1)),
    ]
    return "\n".join(lines)
