"""``policylib bench soak``: the whole service under load for minutes, and what the robot executed.

Everything at once, on loopback:

- ``policylib serve`` in its own process, on a scratch copy of a library's store, with a
  small adapter cache (so a growing cache cannot pass for a leak);
- a fail-safe :class:`~policylib.serve.controller.Controller` at ``hz`` on a real
  Meta-World environment, following the active task;
- a supervisor switching the task every ``switch_every_s`` seconds;
- a trainer pushing a new adapter (a slightly rescaled copy of one in rotation) every
  ``push_every_s`` seconds;
- a low-rate stream of malformed requests on every endpoint (``malformed_every_s``);
- before the clock starts (the server up, the clients ready), for ``floor_s`` seconds, the
  floor: a raw zenoh-python query/reply echo in its own process, with the act's payload sizes,
  at the controller's rate and with its client's reply polling (:mod:`benchmarks.soak_floor`),
  so the act p99 can be read against what the machine itself costs at that rate.

Per bucket (a minute by default) it reports acts, misses, act p50/p99 (the controller's
round trip), the server's error replies by code (from its ``error`` events) and the
server's RSS; at the end, the RSS growth after the warm-up, and whether any action was
executed late, stale or non-finite (audited on the executed actions, independently of the
loop's own checks). The result goes to the ``soak`` section of ``docs/benchmarks.md``.
"""

from __future__ import annotations

import logging
import math
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import BENCH_MD, machine_info, machine_note, repo_env, stop_processes
from benchmarks.render import publish
from benchmarks.soak_floor import measure_floor
from benchmarks.soak_report import summarize
from policylib.spec import EPISODE_STEPS
from policylib.stats import percentiles

logger = logging.getLogger(__name__)

ROBOT = "soak"
#: RSS growth is measured from this long after the start (or a fifth of a shorter run).
WARMUP_S = 300.0
#: the server's adapter cache during a soak, MiB
CACHE_MB = 1.0


# --------------------------------------------------------------------------- tallies


@dataclass
class Bucket:
    """What happened in one bucket of the run."""

    start_s: float
    acts: int = 0
    verdicts: Counter = field(default_factory=Counter)
    rtt_s: list[float] = field(default_factory=list)
    errors: Counter = field(default_factory=Counter)  # server error replies by code
    safe_stops: int = 0
    rss_mb: float = math.nan

    def row(self, index: int) -> dict[str, Any]:
        p = percentiles(self.rtt_s, 1e3)
        return {
            "bucket": index,
            "start_s": round(self.start_s, 1),
            "acts": self.acts,
            "misses": self.acts - self.verdicts.get("ok", 0),
            "verdicts": dict(self.verdicts),
            "act_p50_ms": p["p50"],
            "act_p99_ms": p["p99"],
            "errors": dict(self.errors),
            "safe_stops": self.safe_stops,
            "server_rss_mb": self.rss_mb,
        }


class Meter:
    """Per-bucket tallies, fed by the control loop, the events subscriber and the RSS sampler."""

    def __init__(self, bucket_s: float) -> None:
        self.bucket_s = float(bucket_s)
        self.t0 = time.monotonic()
        self.buckets: list[Bucket] = []
        self.rss: list[tuple[float, float]] = []  # (seconds since start, MiB)
        self._lock = threading.Lock()

    def _current(self) -> Bucket:
        i = int((time.monotonic() - self.t0) // self.bucket_s)
        while len(self.buckets) <= i:
            self.buckets.append(Bucket(len(self.buckets) * self.bucket_s))
        return self.buckets[i]

    def tick(self, verdict: Any, rtt_s: float | None, _state: Any) -> None:
        with self._lock:
            b = self._current()
            b.acts += 1
            b.verdicts[verdict.value] += 1
            if rtt_s is not None:
                b.rtt_s.append(rtt_s)

    def event(self, ev: Any) -> None:
        with self._lock:
            if ev.event == "error":
                self._current().errors[str(ev.model_extra.get("code"))] += 1
            elif ev.event == "safe_stop":
                self._current().safe_stops += 1

    def sample_rss(self, mb: float) -> None:
        with self._lock:
            self._current().rss_mb = mb
            self.rss.append((time.monotonic() - self.t0, mb))


class AuditEnv:
    """Passes every executed action to the real env; counts the non-finite ones (there must be none)."""

    def __init__(self, env: Any) -> None:
        self.env = env
        self.nonfinite = 0
        self.steps = 0

    def reset(self):
        return self.env.reset()

    def step(self, action):
        self.steps += 1
        if not np.isfinite(np.asarray(action, np.float64)).all():
            self.nonfinite += 1
        return self.env.step(action)

    def close(self) -> None:
        self.env.close()


def rss_mb(pid: int) -> float:
    """The resident set size of process ``pid`` in MiB (``/proc/<pid>/status``), NaN if unreadable."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return math.nan


# --------------------------------------------------------------------------- the disturbers


def rescaled_adapter(bundle: bytes, scale: float) -> bytes:
    """A new, valid adapter: ``bundle`` with every ``lora_B`` multiplied by ``scale`` (same task and base)."""
    from safetensors.numpy import load, save

    from adapters_store import formats

    tensors = load(bundle)
    meta = formats.parse_object(bundle).meta
    for k in tensors:
        if k.endswith(".lora_B"):
            tensors[k] = (tensors[k] * np.float32(scale)).astype(np.float32)
    return save(tensors, metadata=formats.make_metadata("adapter", meta))


def malformed_requests() -> list[tuple[str, bytes]]:
    """One of each kind of bad request, per endpoint (the server must answer each with an error)."""
    from policylib.serve import protocol as P

    nan_obs = np.zeros(P.OBS_DIM, np.float32)
    nan_obs[3] = np.nan
    return [
        (P.ACT, b"\xc1 not msgpack"),
        (P.ACT, P.pack({"obs": np.zeros(P.OBS_DIM - 1, "<f4").tobytes()})),
        (P.ACT, P.pack({"obs": nan_obs.astype("<f4").tobytes()})),
        (P.ACT, P.pack({"obs": "thirty-nine floats"})),
        (P.ACT, P.pack({"obs": np.zeros(P.OBS_DIM, "<f4").tobytes(), "task": "not-the-active-task"})),
        (P.ACT, b"\0" * (P.MAX_PAYLOAD[P.ACT] + 1)),
        (P.SELECT, P.pack({"task": "no-such-task-v3"})),
        (P.SELECT, P.pack({"task": 7})),
        (P.STATUS, b"\x93\x01\x02\x03"),
        (P.ADD, P.pack({"task": "soak-bad-v3", "adapter": b"not a safetensors file"})),
    ]


class Disturbers:
    """The supervisor, the trainer, the malformed stream and the RSS sampler, each in a thread."""

    def __init__(self, clients: dict[str, Any], store: Any, tasks: list[str], meter: Meter, pid: int) -> None:
        self.clients, self.store, self.tasks, self.meter, self.pid = clients, store, tasks, meter, pid
        self.stop = threading.Event()
        self.tally: Counter = Counter()
        self.malformed_codes: Counter = Counter()
        self._threads: list[threading.Thread] = []

    def start(self, switch_every_s: float, push_every_s: float, malformed_every_s: float) -> None:
        for target, every in (
            (self._switch, switch_every_s),
            (self._push, push_every_s),
            (self._malformed, malformed_every_s),
            (self._sample, 1.0),
        ):
            t = threading.Thread(target=target, args=(every,), name=f"soak{target.__name__}", daemon=True)
            t.start()
            self._threads.append(t)

    def join(self) -> None:
        self.stop.set()
        for t in self._threads:
            t.join(timeout=60)

    def _switch(self, every: float) -> None:
        client, i = self.clients["supervisor"], 1
        while not self.stop.wait(every):
            try:
                client.select(self.tasks[i % len(self.tasks)])
                self.tally["selects"] += 1
            except Exception as e:
                self.tally[f"select_error:{getattr(e, 'code', type(e).__name__)}"] += 1
            i += 1

    def _push(self, every: float) -> None:
        client, i = self.clients["trainer"], 1
        while not self.stop.wait(every):
            task = self.tasks[i % len(self.tasks)]
            try:
                bundle = self.store.get(self.store.resolve(task))
                client.add_adapter(task, rescaled_adapter(bundle, 1.0 + 1e-3 * i))
                self.tally["pushes"] += 1
            except Exception as e:
                self.tally[f"push_error:{getattr(e, 'code', type(e).__name__)}"] += 1
            i += 1

    def _malformed(self, every: float) -> None:
        from policylib.errors import ServiceError

        client, bad, i = self.clients["malformed"], malformed_requests(), 0
        while not self.stop.wait(every):
            endpoint, payload = bad[i % len(bad)]
            try:
                client.request(endpoint, payload, timeout=5.0)
                self.malformed_codes["ok (accepted!)"] += 1
            except ServiceError as e:
                self.malformed_codes[e.code] += 1
            self.tally["malformed"] += 1
            i += 1

    def _sample(self, every: float) -> None:
        self.meter.sample_rss(rss_mb(self.pid))
        while not self.stop.wait(every):
            self.meter.sample_rss(rss_mb(self.pid))


# --------------------------------------------------------------------------- the run


def _start_server(store_dir: Path, endpoint: str, task: str, log: Path):
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "policylib", "serve", "--store", str(store_dir), "--robot", ROBOT]
    cmd += ["--listen", endpoint, "--task", task, "--cache-mb", f"{CACHE_MB:g}"]
    with open(log, "ab") as out:
        return subprocess.Popen(cmd, env=repo_env(), stdout=out, stderr=subprocess.STDOUT)


def _audit(ep: Any, deadline: float, executed: Counter) -> None:
    """Count what an episode executed: policy actions older than the deadline, seqs executed twice or out of order."""
    policy = [(seq, age) for seq, src, age in ep.executed if src == "policy"]
    executed["policy"] += len(policy)
    executed["fallback"] += sum(1 for _, src, _ in ep.executed if src == "fallback")
    executed["late"] += sum(1 for _, age in policy if age > deadline)
    executed["stale"] += sum(1 for (a, _), (b, _) in zip(policy, policy[1:], strict=False) if b <= a)
    executed["episodes"] += 1
    executed["interrupted"] += int(ep.interrupted)


def _control(ctl: Any, stop: threading.Event, executed: Counter) -> None:
    """Run episodes until ``stop``; a failed ``status`` (a switch in flight, say) is counted and retried."""
    from policylib.errors import ServiceError

    while not stop.is_set():
        try:
            ep = ctl.episode(stop)
        except ServiceError as e:
            executed[f"status_error:{e.code}"] += 1
            time.sleep(0.05)
            continue
        if ep is not None:
            _audit(ep, ctl.loop.deadline, executed)


def _soak(endpoint: str, store: Any, tasks: list[str], pid: int, cfg: dict[str, Any]) -> dict[str, Any]:
    """Run the controller and the disturbers against the server at ``endpoint`` for ``cfg["duration_s"]``."""
    from policylib.serve import zconfig
    from policylib.serve.client import PolicyClient
    from policylib.serve.controller import Controller, FailSafe
    from policylib.serve.hostqos import CONTROLLER_SPIN_US
    from policylib.train.envs import make_env

    conf = zconfig.client_config([endpoint])
    meter, stop, executed = Meter(cfg["bucket_s"]), threading.Event(), Counter()
    audits: dict[str, AuditEnv] = {}
    with (
        PolicyClient(ROBOT, conf, spin_us=CONTROLLER_SPIN_US) as robot,
        PolicyClient(ROBOT, conf) as supervisor,
        PolicyClient(ROBOT, conf, timeout=60.0) as trainer,
        PolicyClient(ROBOT, conf) as malformed,
    ):
        for c in (robot, supervisor, trainer, malformed):  # each session knows the server before the clock starts
            c.wait_ready(timeout=60)
        supervisor.subscribe_events(meter.event)
        clients = {"supervisor": supervisor, "trainer": trainer, "malformed": malformed}
        dist = Disturbers(clients, store, tasks, meter, pid)
        failsafe = FailSafe(hz=cfg["hz"])
        with Controller(
            robot, audits.__getitem__, failsafe=failsafe, on_tick=meter.tick, max_steps=EPISODE_STEPS
        ) as ctl:
            for t in tasks:  # built before the clock starts (a Meta-World env takes a second or two)
                ctl.envs[t] = audits[t] = AuditEnv(make_env(t, cfg["seed"], evaluation=True))
            floor = measure_floor(cfg["hz"], cfg["floor_s"], tasks[0]) if cfg["floor_s"] > 0 else None
            meter.t0 = time.monotonic()
            dist.start(cfg["switch_every_s"], cfg["push_every_s"], cfg["malformed_every_s"])
            timer = threading.Timer(cfg["duration_s"], stop.set)
            timer.start()
            try:
                _control(ctl, stop, executed)
            finally:
                timer.cancel()
                dist.join()
            executed["nonfinite"] = sum(a.nonfinite for a in audits.values())
            deadline_ms = ctl.loop.deadline * 1e3
    return {
        "meter": meter,
        "executed": executed,
        "tally": dist.tally,
        "malformed_codes": dist.malformed_codes,
        "deadline_ms": deadline_ms,
        "floor": floor,
        "failsafe": {"miss_limit": failsafe.miss_limit, "resume_after": failsafe.resume_after},
    }


def run_soak(
    minutes: float,
    hz: float,
    out_md: Path | None = BENCH_MD,
    *,
    library: Path | None = None,
    bucket_s: float = 60.0,
    switch_every_s: float = 5.0,
    push_every_s: float = 60.0,
    malformed_every_s: float = 0.5,
    warmup_s: float | None = None,
    seed: int = 1000,
    floor_s: float = 20.0,
) -> dict[str, Any]:
    """Run the soak (see the module docstring) and write its section of ``out_md``.

    :param minutes: how long the load runs.
    :param hz: the controller's rate.
    :param out_md: the markdown document to update (``None``: do not write).
    :param library: the library served (default: the shipped one), copied to a scratch store.
    :param bucket_s: seconds per reported bucket.
    :param switch_every_s, push_every_s, malformed_every_s: the disturbers' periods.
    :param warmup_s: RSS growth is measured from then (default: 5 minutes, or a fifth of a shorter run).
    :param seed: seed of the Meta-World envs.
    :param floor_s: seconds of the floor measured before the soak (:mod:`benchmarks.soak_floor`); 0 skips it.
    :raises AdapterError: no library, or one with fewer than two Meta-World tasks.
    :raises ConfigError: a negative ``floor_s``.
    :return: the report (``buckets``, ``executed``, ``rss``, ``totals``, ``targets``, ``floor``, ...).
    """
    from policylib.errors import AdapterError, ConfigError
    from policylib.library import LIBRARY_DIR, open_library, read_listing
    from policylib.serve import zconfig
    from policylib.serve.client import PolicyClient
    from policylib.spec import METAWORLD_V3_TASKS

    if not floor_s >= 0:
        raise ConfigError(f"floor_s must be >= 0 seconds (0 skips the floor), got {floor_s!r}")
    library = Path(library or LIBRARY_DIR)
    tasks = [t for t in sorted(read_listing(library).get("tasks") or {}) if t in METAWORLD_V3_TASKS]
    if len(tasks) < 2:
        raise AdapterError(f"the library at {library} needs at least two Meta-World tasks to switch between")
    cfg = {
        "minutes": minutes,
        "hz": hz,
        "duration_s": minutes * 60.0,
        "bucket_s": bucket_s,
        "switch_every_s": switch_every_s,
        "push_every_s": push_every_s,
        "malformed_every_s": malformed_every_s,
        "seed": seed,
        "cache_mb": CACHE_MB,
        "floor_s": floor_s,
    }
    cfg["warmup_s"] = warmup_s if warmup_s is not None else min(WARMUP_S, cfg["duration_s"] / 5)
    info = machine_info()
    with tempfile.TemporaryDirectory(prefix="policylib-soak-") as tmp:
        store = open_library(Path(tmp) / "store", library)
        endpoint = zconfig.tcp_endpoint(zconfig.free_port())
        proc = _start_server(store.root, endpoint, tasks[0], Path(tmp) / "server.log")
        try:
            with PolicyClient(ROBOT, zconfig.client_config([endpoint])) as c:
                c.wait_ready(timeout=120)
            raw = _soak(endpoint, store, tasks, proc.pid, cfg)
        finally:
            stop_processes([proc])
    res = summarize(raw, cfg, tasks)
    res["machine"], res["machine_info"] = machine_note(info), info
    if out_md is not None:
        publish(out_md, "soak", res)
    return res
