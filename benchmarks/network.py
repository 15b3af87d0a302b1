"""``policylib bench network``: the fail-safe controller over real links with real faults.

The lab (``tests/netlab``, from a source checkout: it needs root and iproute2) makes three
network namespaces on one bridge: a zenoh router, the robot's policy server (a client of the
router) and the robot's controller (another client, reaching the router through a TCP fault
proxy on its own link). Each :class:`Condition` runs the controller at ``hz`` on a real
Meta-World environment (:mod:`benchmarks.network_driver`) and applies one fault:

- link conditions made by the proxy for the whole run: ``clean``, ``lan`` (5 ± 2 ms round
  trip), ``wifi`` (30 ± 15 ms round trip with stalls), ``loss`` (random 200 ms stalls, what
  TCP makes of loss);
- events after a clean warm-up: ``partition`` (the robot's link down, then up), ``router``
  (the router killed with SIGKILL, restarted), ``freeze`` (the server SIGSTOPped, then
  SIGCONT).

For each it reports the acts, the misses, the holds (fallbacks executed), the SAFE_STOP
entries, the time from the fault to SAFE_STOP (0 when the loop was stopped already), from
the heal (the link up, the router listening again, the server continued) to the first good
reply (the link's recovery) and to the first policy action executed (the recovery plus M good
replies in a row), and the act
round trip p50/p99; and it audits what was executed: no action late past its deadline or
non-finite, and exactly one policy action per good reply while running.

With ``--tls`` every process runs over the deployment's transport instead of plain TCP: the
certificates and configs of ``policylib secure init`` (:mod:`benchmarks.network_pki`), mutual
TLS on every link, the fleet's ACL at the router.
"""

from __future__ import annotations

import json
import logging
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from benchmarks.common import repo_env
from policylib.stats import percentiles

logger = logging.getLogger(__name__)

ROBOT = "r0"
TASK = "drawer-open-v3"
ROUTER_PORT = 7447
PROXY_PORT = 7448
#: The zenoh config of every process in the lab: zenoh carries payloads over 3 KB between
#: processes of one machine in shared memory (``transport/shared_memory``), which namespaces do
#: not separate, so a push would skip the link under test. Across machines it never applies.
LAB_ZENOH_CONFIG = "{transport: {shared_memory: {enabled: false}}}\n"
#: seconds of clean link before an event condition's fault
WARMUP_S = 2.0
#: seconds waited at most for the controller to resume after a heal (a bound, not a target)
RESUME_CAP_S = 60.0

_ROUTER = """
import sys, time
from policylib.serve import zconfig
s = zconfig.open_session(zconfig.build_config("router", listen=[sys.argv[1]], config_file=sys.argv[2]))
print("ready", flush=True)
while True:
    time.sleep(3600)
"""


@dataclass(frozen=True)
class Condition:
    """One row of the matrix.

    :ivar name: its name in the tables.
    :ivar what: what it does, for the tables.
    :ivar faults: the proxy's :class:`LinkFaults` fields for the whole run.
    :ivar event: ``partition``, ``router``, ``freeze`` or ``None``.
    :ivar fault_s: how long the event lasts (link down, router gone, server stopped).
    :ivar seconds: how long a condition without an event runs (after the controller is ready).
    :ivar after_s: how long the run goes on after the controller resumed.
    :ivar direct: connect to the router directly, without the proxy (the baseline).
    """

    name: str
    what: str
    faults: dict[str, Any] = field(default_factory=dict)
    event: str | None = None
    fault_s: float = 0.0
    seconds: float = 4.0
    after_s: float = 1.0
    direct: bool = False


def conditions(short: bool = True) -> list[Condition]:
    """The matrix: a few seconds a condition (``short``), or the long one (10 s partition, 20 s runs)."""
    run, part = (4.0, 2.0) if short else (20.0, 10.0)
    return [
        Condition("direct", "no proxy: the lab's veth link only", seconds=run, direct=True),
        Condition("clean", "the proxy, no fault", seconds=run),
        Condition("lan", "5 ± 2 ms round trip", dict(delay_s=0.0025, jitter_s=0.001), seconds=run),
        Condition(
            "wifi",
            "30 ± 15 ms round trip, 200 ms stalls (0.5/s each way)",
            dict(delay_s=0.015, jitter_s=0.0075, stall_rate_hz=0.5, stall_s=0.2),
            seconds=run,
        ),
        Condition("loss", "random 200 ms stalls (1/s each way)", dict(stall_rate_hz=1.0, stall_s=0.2), seconds=run),
        Condition("partition", f"link down {part:g} s, then up", event="partition", fault_s=part),
        Condition("router", "router SIGKILLed, restarted after 1 s", event="router", fault_s=1.0),
        Condition("freeze", "server SIGSTOPped 2 s", event="freeze", fault_s=2.0),
    ]


def _netlab():
    """The lab helpers of the test suite (``tests/netlab``), from a source checkout."""
    tests = Path(__file__).resolve().parents[1] / "tests"
    if not (tests / "netlab").is_dir():
        raise RuntimeError("policylib bench network needs a source checkout: tests/netlab is not there")
    if str(tests) not in sys.path:
        sys.path.insert(0, str(tests))
    import netlab

    return netlab


class NetworkRig:
    """The lab with a router, a server, a robot and an operator's host, the store seeded from the shipped library.

    Use as a context manager; :meth:`run` runs one :class:`Condition`.

    :param workdir: scratch directory (store, logs, the driver's output).
    :param hz: the controller's rate.
    :param tls: the deployment's transport: every process uses its certificate and config from
        ``policylib secure init`` (:mod:`benchmarks.network_pki`), every link is mutual TLS and the
        router enforces the fleet's ACL; otherwise plain TCP without access control.
    :ivar scheme: ``tls`` or ``tcp``, the scheme of every endpoint.
    """

    def __init__(self, workdir: Path, hz: float = 50.0, tls: bool = False) -> None:
        self.netlab = _netlab()
        self.workdir, self.hz, self.tls = Path(workdir), hz, tls
        self.scheme = "tls" if tls else "tcp"
        self.configs: dict[str, Path] = {}
        self.lab = self.netlab.Lab()
        self.router_proc: subprocess.Popen | None = None
        self.server_proc: subprocess.Popen | None = None

    def __enter__(self) -> NetworkRig:
        from adapters_store import Store
        from policylib.library import LIBRARY_DIR
        from policylib.library.seed import seed_store

        self.store_dir = self.workdir / "store"
        self.zenoh_config = self.workdir / "lab-zenoh.json5"
        self.zenoh_config.write_text(LAB_ZENOH_CONFIG)
        seed_store(Store(self.store_dir), LIBRARY_DIR)
        self.lab.__enter__()
        try:
            hosts = (self.lab.add_host(n) for n in ("router", "server", "robot", "ops"))
            self.router, self.server, self.robot, self.ops = hosts
            self.router_ep = f"{self.scheme}/{self.router.addr}:{ROUTER_PORT}"
            if self.tls:
                from benchmarks.network_pki import lab_pki

                self.configs = lab_pki(self.workdir / "pki", self.router.addr, [ROBOT], ROUTER_PORT)
            self.start_router()
            self.start_server()
        except BaseException:
            self.lab.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.lab.close()

    def config(self, role: str) -> Path:
        """The zenoh config file of ``role`` (``router``, ``r0-server``, ``r0-controller``, ``supervisor``,
        ``operator``): its lab copy from the PKI over TLS, the lab's one config over TCP."""
        return self.configs[role] if self.tls else self.zenoh_config

    def start_router(self) -> None:
        """Start (or restart) the router; return once it listens."""
        self.router_proc = self.router.popen(
            [sys.executable, "-c", _ROUTER, self.router_ep, str(self.config("router"))],
            stdout=subprocess.PIPE,
            text=True,
            env=repo_env(),
        )
        line = self.router_proc.stdout.readline().strip()
        if line != "ready":
            raise RuntimeError(f"the lab's router did not start: {line!r}")

    def start_server(self) -> None:
        """Start the policy server on the server host, a client of the router."""
        log = open(self.workdir / "server.log", "ab")  # noqa: SIM115 (the child keeps it)
        cmd = [sys.executable, "-m", "policylib", "serve", "--store", str(self.store_dir), "--robot", ROBOT]
        cmd += ["--mode", "client", "--connect", self.router_ep, "--task", TASK]
        cmd += ["--zenoh-config", str(self.config(f"{ROBOT}-server"))] + ([] if self.tls else ["--insecure"])
        self.server_proc = self.server.popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=repo_env())

    def kill_router(self) -> None:
        assert self.router_proc is not None
        self.router_proc.send_signal(signal.SIGKILL)
        self.router_proc.wait(30)

    def run(self, cond: Condition) -> dict[str, Any]:
        """Run one condition on a controller of its own; return its figures and audit (:func:`summarize`)."""
        return self.run_sequence([cond])[0]

    def run_sequence(self, conds: Sequence[Condition]) -> list[dict[str, Any]]:
        """Run ``conds`` one after another on one controller process (one start-up for them all).

        The proxy takes each condition's faults when it begins. Each row's figures come from
        that condition's time window of the run (:func:`window`); its ``audit`` is the whole
        run's (a window's edge can fall between a reply and its action) and ``run`` names the
        run's conditions.

        :raises ValueError: no condition, or conditions that differ in ``direct`` (:func:`one_link`).
        """
        one_link(conds)
        nl, name = self.netlab, "+".join(c.name for c in conds)
        proxy = nl.FaultProxy(
            (self.router.addr, ROUTER_PORT),
            ("127.0.0.1", PROXY_PORT),
            listen_ns=self.robot.ns,
            target_ns=self.robot.ns,
            faults=nl.LinkFaults(**conds[0].faults),
        )
        out = self.workdir / f"{name}.json"
        connect = self.router_ep if conds[0].direct else f"{self.scheme}/127.0.0.1:{PROXY_PORT}"
        cmd = [sys.executable, "-m", "benchmarks.network_driver", "--connect", connect]
        cmd += ["--robot", ROBOT, "--task", TASK, "--hz", str(self.hz), "--out", str(out)]
        cmd += ["--zenoh-config", str(self.config(f"{ROBOT}-controller"))]
        windows: list[tuple[Condition, float, float, dict[str, float], int]] = []
        with proxy:
            log = open(self.workdir / f"{name}.log", "w")  # noqa: SIM115 (the child keeps it)
            driver = self.robot.popen(cmd, stdout=subprocess.PIPE, stderr=log, text=True, env=repo_env())
            lines = _Lines(driver)
            try:
                if lines.wait_for("ready", 300) is None:
                    raise RuntimeError(f"the controller did not start ({name})")
                for cond in conds:
                    proxy.set(**vars(nl.LinkFaults(**cond.faults)))
                    marks: dict[str, float] = {}
                    t0, stalls = time.monotonic(), proxy.stats.stalls
                    self._apply(cond, lines, marks)
                    windows.append((cond, t0, time.monotonic(), marks, proxy.stats.stalls - stalls))
            finally:
                if driver.poll() is None:
                    driver.send_signal(signal.SIGTERM)
                driver.wait(60)
        doc = json.loads(out.read_text())
        if len(conds) == 1:
            cond, _, _, marks, _ = windows[0]
            return [{**summarize(cond, doc, marks, proxy.stats), "run": name}]
        audit = summarize(conds[0], doc, {})["audit"]
        return [
            {**summarize(c, window(doc, t0, t1), marks, ProxyStatsDelta(n)), "audit": audit, "run": name}
            for c, t0, t1, marks, n in windows
        ]

    def _apply(self, cond: Condition, lines: _Lines, marks: dict[str, float]) -> None:
        if cond.event is None:
            marks["start"] = time.monotonic()
            time.sleep(cond.seconds)
            return
        time.sleep(WARMUP_S)
        marks["fault"] = time.monotonic()
        if cond.event == "partition":
            with self.lab.partitioned(self.robot):
                time.sleep(cond.fault_s)
        elif cond.event == "router":
            self.kill_router()
            time.sleep(cond.fault_s)
            self.start_router()
        elif cond.event == "freeze":
            assert self.server_proc is not None
            self.netlab.pause(self.server_proc)
            time.sleep(cond.fault_s)
            self.netlab.resume(self.server_proc)
        marks["heal"] = time.monotonic()
        time.sleep(0.5)  # misses right after the heal may still enter SAFE_STOP
        lines.wait_running(RESUME_CAP_S)
        time.sleep(cond.after_s)


class _Lines:
    """The driver's stdout lines (``ready``, ``safe_stop T``, ``resumed T``), read in a thread."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.lines: list[tuple[float, str]] = []
        self._cond = threading.Condition()
        threading.Thread(target=self._read, args=(proc,), daemon=True).start()

    def _read(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            with self._cond:
                self.lines.append((time.monotonic(), line.strip()))
                self._cond.notify_all()
        with self._cond:
            self.lines.append((time.monotonic(), "eof"))
            self._cond.notify_all()

    def wait_for(self, word: str, timeout: float) -> float | None:
        """Wait for a line starting with ``word``; its time, or ``None`` (timeout, end of output)."""
        end = time.monotonic() + timeout
        with self._cond:
            while True:
                for t, w in self.lines:
                    if w.startswith(word):
                        return t
                    if w == "eof":
                        return None
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(min(left, 0.1))

    def wait_running(self, timeout: float) -> float | None:
        """Wait until the last ``safe_stop`` line has a ``resumed`` line after it; its time (``None``: timeout, eof)."""
        end = time.monotonic() + timeout
        with self._cond:
            while True:
                states = [(t, w.split()[0]) for t, w in self.lines if w.startswith(("safe_stop", "resumed", "eof"))]
                if not states or states[-1][1] == "resumed":
                    return states[-1][0] if states else time.monotonic()
                left = end - time.monotonic()
                if states[-1][1] == "eof" or left <= 0:
                    return None
                self._cond.wait(min(left, 0.1))


def one_link(conds: Sequence[Condition]) -> None:
    """Check that ``conds`` can run on one controller: at least one, all through the proxy or none.

    :raises ValueError: no condition, or some ``direct`` and some not (one controller has one link).
    """
    if len({c.direct for c in conds}) != 1:
        names = ", ".join(f"{c.name} (direct: {c.direct})" for c in conds) or "none"
        raise ValueError(f"the conditions of one run all go through the proxy, or none does; got {names}")


@dataclass(frozen=True)
class ProxyStatsDelta:
    """The proxy's stalls during one window of a run."""

    stalls: int


def window(doc: dict[str, Any], t0: float, t1: float) -> dict[str, Any]:
    """The driver's document restricted to the monotonic times ``[t0, t1)``.

    Executed actions carry no time of their own: they pair with the environment's steps in
    order (the audit checks the counts agree); if they do not, they are all kept.
    """
    inside = lambda t: t0 <= t < t1  # noqa: E731
    steps, executed = doc["steps"], doc["executed"]
    if len(steps) == len(executed):
        pairs = [(e, s) for e, s in zip(executed, steps, strict=True) if inside(s[0])]
        executed, steps = [e for e, _ in pairs], [s for _, s in pairs]
    else:
        steps = [s for s in steps if inside(s[0])]
    return {
        **doc,
        "ticks": [k for k in doc["ticks"] if inside(k[0])],
        "events": [e for e in doc["events"] if inside(e[0])],
        "executed": executed,
        "steps": steps,
    }


def summarize(cond: Condition, doc: dict[str, Any], marks: dict[str, float], proxy_stats: Any = None) -> dict[str, Any]:
    """The figures and the audit of one run (times in ms; ``None`` where it does not apply)."""
    ticks, deadline = doc["ticks"], doc["deadline_ms"]
    executed, steps = doc["executed"], doc["steps"]
    rtts = [r for _, _, r, _ in ticks if r is not None]
    p = percentiles(rtts)
    fault, heal = marks.get("fault"), marks.get("heal")
    stops = [t for t, e in doc["events"] if e == "safe_stop"]
    to_stop = next((t - fault for t in stops if fault is not None and t >= fault), None)
    before = [s for t, _, _, s in ticks if fault is not None and t < fault]
    if before and before[-1] == "safe_stop":
        to_stop = 0.0  # already stopped when the fault began (misses on a loaded machine)
    resume = first_reply = None
    if heal is not None:
        resume = next((t - heal for t, v, _, s in ticks if t >= heal and v == "ok" and s == "running"), None)
        first_reply = next((t - heal for t, v, _, _ in ticks if t >= heal and v == "ok"), None)
    verdicts: dict[str, int] = {}
    for _, v, _, _ in ticks:
        verdicts[v] = verdicts.get(v, 0) + 1
    policy = [age for _, src, age in executed if src == "policy"]
    ok_running = sum(1 for _, v, _, s in ticks if v == "ok" and s == "running")
    return {
        "condition": cond.name,
        "what": cond.what,
        "acts": len(ticks),
        "ok": verdicts.get("ok", 0),
        "misses": len(ticks) - verdicts.get("ok", 0),
        "verdicts": verdicts,
        "holds": sum(1 for _, src, _ in executed if src == "fallback"),
        "policy_actions": len(policy),
        "safe_stops": len(stops),
        "to_safe_stop_ms": None if to_stop is None else round(to_stop * 1e3, 1),
        "to_resume_ms": None if resume is None else round(resume * 1e3, 1),
        "to_first_reply_ms": None if first_reply is None else round(first_reply * 1e3, 1),
        "fault_s": cond.fault_s if cond.event else None,
        "act_p50_ms": p["p50"],
        "act_p99_ms": p["p99"],
        "proxy_stalls": getattr(proxy_stats, "stalls", None),
        "audit": {
            "deadline_ms": deadline,
            "late_executed": sum(1 for a in policy if a > deadline),
            "nonfinite_executed": sum(1 for _, finite in steps if not finite),
            "executed_matches_steps": len(executed) == len(steps),
            "one_policy_action_per_good_reply": ok_running == len(policy),
        },
    }


def run_network(
    out: Path | None = None,
    *,
    short: bool = False,
    hz: float = 50.0,
    only: list[str] | None = None,
    tls: bool = False,
) -> list[dict[str, Any]]:
    """Run the matrix (or the conditions named in ``only``); write docs when ``out`` is given.

    :param out: docs/benchmarks.md to update (``network`` section, ``network-tls`` with ``tls``);
        docs/controller.md beside it gets the measured bounds.
    :param tls: over the deployment's transport (mutual TLS, the router's ACL; :class:`NetworkRig`).
    :return: one summary per condition (:func:`summarize`).
    """
    from benchmarks.network_report import write_docs

    rows = []
    with (
        tempfile.TemporaryDirectory(prefix="policylib-bench-network-") as tmp,
        NetworkRig(Path(tmp), hz, tls=tls) as rig,
    ):
        for cond in conditions(short):
            if only and cond.name not in only:
                continue
            logger.info("network: %s (%s)", cond.name, cond.what)
            rows.append(rig.run(cond))
    if out is not None:
        write_docs(rows, Path(out), hz=hz, short=short, tls=tls)
    return rows
