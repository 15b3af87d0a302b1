"""A fleet across hosts: the router, the registry and three robots each in a network namespace of its own.

The lab (:mod:`netlab`) puts every host on one bridge; the PKI is ``policylib secure init --robot r1
--robot r2 --robot r3 --router <router address>`` (mutual TLS, the per-robot ACL at the router). The
registry and robot ``r3`` reach the router through fault proxies inside the router's namespace, so
their links can be slowed, stalled or partitioned; the test process (trainer, supervisor, an
independent controller) reaches the router through a proxy from its own namespace.

The fetch bound: a select that fetches finishes within ``--fetch-deadline`` (here
:data:`fleet_helpers.FETCH_DEADLINE`) or fails with ``registry_unreachable``; over a link of round
trip ``T`` a fetch of an adapter of ``n`` chunks costs about ``(n + 2) * T`` plus the link's
stalls (docs/protocol.md, "Registry").
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest
from fleet_helpers import FETCH_DEADLINE, HostileRegistry, robot_store, wait_for_registry
from netlab import FaultProxy, Lab, LinkFaults, require_lab
from service_helpers import EXTRA_TASK, REPO, TASKS, _variant, build_library, subprocess_env

from adapters_store import Store
from policylib.errors import RemoteCorruptAdapter, RemoteRegistryUnreachable, ServiceTimeout
from policylib.serve import protocol, zconfig
from policylib.serve.client import PolicyClient
from policylib.serve.registry import publish_adapter
from policylib.serve.secure_fleet import init_fleet
from supervisor.rollout import FleetSupervisor

ROBOTS = ("r1", "r2", "r3")
PORT = 7447
REGISTRY_PORT, R3_PORT = 7448, 7449  # the proxies in the router's namespace
OBS = [0.1] * 39


class FleetLab:
    """The lab, its PKI, its processes and the proxies of its faulty links."""

    def __init__(self, root: Path, lib) -> None:
        self.root, self.lib = root, lib
        self.lab = Lab().__enter__()  # tag: $POLICYLIB_NETLAB_TAG
        try:
            self._start()
        except BaseException:
            self.close()
            raise

    def _start(self) -> None:
        self.hosts = {n: self.lab.add_host(n) for n in ("router", "registry", *ROBOTS)}
        router = self.hosts["router"]
        self.pki = self.root / "pki"
        init_fleet(self.pki, ROBOTS, (router.addr, "127.0.0.1"), port=PORT)
        self.proxies = {
            name: FaultProxy((router.addr, PORT), ("0.0.0.0", port), listen_ns=router.ns, target_ns=router.ns).start()
            for name, port in (("registry", REGISTRY_PORT), ("r3", R3_PORT))
        }
        self.outside = FaultProxy((router.addr, PORT), target_ns=router.ns).start()  # the test process's way in
        self.procs = {}
        self.popen("router", "router", "secure", "router", str(self.pki))
        self.wait_log("router", "router serving")
        self.registry_store = robot_store(self.lib, self.root / "registry-store")
        self.start_registry()
        for r in ROBOTS:
            store = robot_store(self.lib, self.root / f"{r}-store")
            port = R3_PORT if r == "r3" else PORT
            self.popen(r, r, "serve", "--store", str(store), "--robot", r, "--registry", "--task", TASKS[0],
                       "--fetch-deadline", str(FETCH_DEADLINE), *self.via(f"{r}-server", port))  # fmt: skip
        for r in ROBOTS:
            with self.client(r, "operator", timeout=30) as c:
                c.wait_ready(timeout=60)
                wait_for_registry(c, TASKS[0])

    def via(self, name: str, port: int) -> list[str]:
        """``--zenoh-config`` of ``name``, connecting to ``port`` of the router's address."""
        return [
            "--zenoh-config",
            str(self.pki / f"{name}.json5"),
            "--connect",
            f"tls/{self.hosts['router'].addr}:{port}",
        ]

    def popen(self, name: str, host: str, *args: str) -> None:
        log = open(self.root / f"{name}.log", "ab")
        argv = [sys.executable, "-m", "policylib", *args]
        self.procs[name] = self.hosts[host].popen(argv, cwd=REPO, env=subprocess_env(), stdout=log, stderr=log)

    def start_registry(self) -> None:
        self.popen("registry", "registry", "registry", "serve", "--store", str(self.registry_store),
                   *self.via("registry", REGISTRY_PORT))  # fmt: skip
        self.wait_log("registry", "registry serving store")

    def wait_log(self, name: str, text: str) -> None:
        log = self.root / f"{name}.log"
        deadline = time.monotonic() + 60
        while text not in log.read_text(errors="replace"):
            assert time.monotonic() < deadline and self.procs[name].poll() is None, log.read_text(errors="replace")
            time.sleep(0.1)

    def stop(self, name: str) -> None:
        proc = self.procs.pop(name)
        proc.terminate()
        proc.wait(timeout=20)

    def conf(self, name: str):
        """The config of certificate ``name`` for a session of the test process (through its proxy)."""
        ep = f"tls/127.0.0.1:{self.outside.address[1]}"
        return zconfig.build_config(None, connect=[ep], config_file=self.pki / f"{name}.json5")

    def client(self, robot: str, cert: str, timeout: float = 15.0) -> PolicyClient:
        return PolicyClient(robot, self.conf(cert), timeout=timeout)

    def close(self) -> None:
        for p in [*getattr(self, "proxies", {}).values(), getattr(self, "outside", None)]:
            if p is not None:
                p.close()
        self.lab.close()


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    require_lab()
    root = tmp_path_factory.mktemp("fleetlab")
    f = FleetLab(root, build_library(root / "lib"))
    yield f
    f.close()


def test_publish_once_then_three_robots_in_namespaces_fetch_it(lab):
    reply = publish_adapter(lab.lib.extra_bundle, EXTRA_TASK, lab.conf("trainer"))
    with FleetSupervisor(lab.conf("supervisor")) as sup:
        first = sup.select(EXTRA_TASK, ROBOTS)
        second = sup.select(EXTRA_TASK, ROBOTS)
    assert [(a.ok, a.adapter, a.source) for a in first] == [(True, reply.adapter, "fetched")] * 3, first
    assert [(a.adapter, a.source) for a in second] == [(reply.adapter, "cached")] * 3, second
    for r in ROBOTS:  # an independent client, with each robot's own controller certificate
        with lab.client(r, f"{r}-controller") as c:
            assert c.act(OBS, task=EXTRA_TASK).adapter == reply.adapter
        assert Store(lab.root / f"{r}-store").ref(EXTRA_TASK) == reply.adapter


def test_r2s_controller_gets_nothing_from_r1(lab):
    with lab.client("r1", "r2-controller", timeout=2.0) as c:
        with pytest.raises(ServiceTimeout, match="no reply on policylib/r1/act"):
            c.act(OBS)
        with pytest.raises(ServiceTimeout, match="no reply on policylib/r1/status"):
            c.status()
    with lab.client("r2", "r2-controller") as c:
        assert c.act(OBS).task


def test_a_hostile_registry_is_refused_across_hosts(lab):
    lab.stop("registry")
    try:
        for mode, error in (("corrupt", RemoteCorruptAdapter), ("truncate", RemoteCorruptAdapter),
                            ("oversize", RemoteCorruptAdapter), ("stall", RemoteRegistryUnreachable)):  # fmt: skip
            hostile = HostileRegistry(None, lab.lib.extra_bundle, mode, config=lab.conf("registry"))
            try:
                with lab.client("r1", "operator", timeout=30) as c:
                    c.select(TASKS[1])
                    with pytest.raises(error):
                        c.select("door-lock-v3")
                    assert c.act(OBS, task=TASKS[1]).adapter == lab.lib.adapters[TASKS[1]]
            finally:
                hostile.close()
        assert Store(lab.root / "r1-store").ref("door-lock-v3") is None
    finally:
        lab.start_registry()


def test_a_registry_partitioned_mid_fetch_leaves_the_previous_task(lab):
    bundle = _variant(lab.lib.bundles[TASKS[2]], "hammer-v3", 2.9)
    digest = publish_adapter(bundle, "hammer-v3", lab.conf("trainer")).adapter
    proxy, host = lab.proxies["registry"], lab.hosts["registry"]
    with lab.client("r2", "operator", timeout=30) as c:
        c.select(TASKS[2])
        proxy.set(delay_s=0.4)  # each query to the registry takes 0.8 s or more: the cut lands mid-fetch
        proxy.schedule([(1.0, lambda: lab.lab.partition(host))])
        try:
            with pytest.raises(RemoteRegistryUnreachable, match="registry"):
                c.select("hammer-v3")
            assert c.act(OBS, task=TASKS[2]).adapter == lab.lib.adapters[TASKS[2]]
        finally:
            lab.lab.heal(host)
            proxy.set(delay_s=0.0)
        assert Store(lab.root / "r2-store").ref("hammer-v3") is None
        ack = _select_when_back(c, "hammer-v3")
    assert (ack.adapter, ack.fetched) == (digest, True)


def _select_when_back(c: PolicyClient, task: str, tries: int = 20) -> protocol.SelectReply:
    for _ in range(tries):
        try:
            return c.select(task)
        except RemoteRegistryUnreachable:
            time.sleep(1.0)
    return c.select(task)


def test_a_slow_stalling_link_still_fetches_within_the_deadline(lab, record_property):
    bundle = _variant(lab.lib.bundles[TASKS[0]], "sweep-v3", 3.3)
    digest = publish_adapter(bundle, "sweep-v3", lab.conf("trainer")).adapter
    lab.proxies["r3"].set(**LinkFaults(delay_s=0.05, stall_rate_hz=1.0, stall_s=0.2).__dict__)
    try:
        with lab.client("r3", "operator", timeout=60) as c:
            t0 = time.monotonic()
            ack = c.select("sweep-v3")
            record_property("fetch_select_s_50ms_stalls", round(time.monotonic() - t0, 3))
            assert c.act(OBS, task="sweep-v3").adapter == digest
    finally:
        lab.proxies["r3"].set(**LinkFaults().__dict__)
    assert (ack.adapter, ack.fetched) == (digest, True)


def test_a_failing_canary_leaves_the_others_untouched(lab):
    bundle = _variant(lab.lib.bundles[TASKS[1]], "plate-slide-v3", 1.6)
    publish_adapter(bundle, "plate-slide-v3", lab.conf("trainer"))
    with FleetSupervisor(lab.conf("supervisor")) as sup:
        assert all(a.ok for a in sup.select(TASKS[0], ROBOTS))
        before = [(a.task, a.adapter) for a in sup.select(TASKS[0], ROBOTS)]
        report = sup.rollout("plate-slide-v3", list(ROBOTS), canaries=1, until_success=1, window_s=2.0)
        after = [(a.task, a.adapter) for a in sup.select(TASKS[0], ROBOTS)]  # a select of the active task: no change
    assert not report.ok and [a.robot for a in report.acks] == ["r1"]
    if report.acks[0].ok:  # the canary served it: its health check failed, and it was put back
        assert "did not come from {'r1': 0}" in report.failure and [a.robot for a in report.restored] == ["r1"]
    else:  # its fetch failed (a loaded lab can time a chunk out): nothing changed on it to put back
        assert "registry_unreachable" in report.failure and report.restored == []
    assert after == before
    for r in ("r2", "r3"):
        assert Store(lab.root / f"{r}-store").ref("plate-slide-v3") is None  # never touched: never fetched


def test_the_supervisor_prefetches_across_hosts_then_every_select_is_cached(lab):
    bundle = _variant(lab.lib.bundles[TASKS[0]], "soccer-v3", 3.7)
    digest = publish_adapter(bundle, "soccer-v3", lab.conf("trainer")).adapter
    lab.proxies["r3"].set(**LinkFaults(delay_s=0.05).__dict__)  # r3 prefetches over a slow link
    try:
        with FleetSupervisor(lab.conf("supervisor"), timeout=60) as sup:
            assert all(a.ok for a in sup.select(TASKS[0], ROBOTS))
            answers = sup.prefetch(["soccer-v3"], ROBOTS)
            acks = sup.select("soccer-v3", ROBOTS)
    finally:
        lab.proxies["r3"].set(**LinkFaults().__dict__)
    for a in answers:  # fetched, verified and stored on every robot; none of them switched
        assert a.ok and [(r.adapter, r.source) for r in a.results] == [(digest, "fetched")], a.to_json()
        assert (a.active_task, a.adapter) == (TASKS[0], lab.lib.adapters[TASKS[0]])
    assert [(a.ok, a.adapter, a.source) for a in acks] == [(True, digest, "cached")] * 3, acks
