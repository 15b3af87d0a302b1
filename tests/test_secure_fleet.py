"""One CA for a fleet: a real router (``policylib secure router``) with mTLS and the per-robot ACL
of ``policylib secure init --robot r1 --robot r2 ...``, robot servers, the registry, the trainer
and the supervisor as real processes or sessions, each with its own certificate, on 127.0.0.1.

Publish once with the trainer's certificate, select with the supervisor's on robots that never
had the adapter (``fetched``, then ``cached``); r2's controller gets nothing from r1; each role
gets only what the ACL gives it; ``secure add-robot`` extends the fleet without re-issuing a
certificate.
"""

from __future__ import annotations

import json
import subprocess

import pytest
from fleet_helpers import FETCH_DEADLINE, policylib_proc, policylib_run, robot_store, wait_for_log, wait_for_registry
from service_helpers import EXTRA_TASK, TASKS, _variant, build_library, stop_server

from policylib.errors import ConfigError, RegistryUnreachable, RemoteCorruptAdapter, ServiceTimeout
from policylib.serve import zconfig
from policylib.serve.client import PolicyClient
from policylib.serve.fetch import RegistryClient
from policylib.serve.registry import publish_adapter
from policylib.serve.secure_fleet import add_robot, fleet_rules, init_fleet
from supervisor.rollout import FleetSupervisor

ROBOTS = ("r1", "r2", "r3")
OBS = [0.1] * 39
DENIED = 2.0  # seconds a query the ACL drops waits before it gives up


class World:
    def __init__(self, root, lib) -> None:
        self.root, self.lib = root, lib
        self.pki = root / "pki"
        self.port = zconfig.free_port()
        proc = policylib_run("secure", "init", str(self.pki), *[a for r in ROBOTS for a in ("--robot", r)],
                             "--router", "127.0.0.1", "--port", str(self.port))  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        assert "policylib secure router" in proc.stdout
        self.procs: dict[str, subprocess.Popen] = {}
        self.start("router", "secure", "router", str(self.pki), ready="router serving")
        self.registry_store = robot_store(lib, root / "registry-store")
        self.start("registry", "registry", "serve", "--store", str(self.registry_store),
                   "--zenoh-config", self.config("registry"), ready="registry serving store")  # fmt: skip
        for r in ROBOTS:
            self.start_robot(r)
        for r in ROBOTS:
            with PolicyClient(r, self.conf("operator"), timeout=15) as c:
                c.wait_ready(timeout=30)
                wait_for_registry(c, TASKS[0])

    def config(self, name: str) -> str:
        return str(self.pki / f"{name}.json5")

    def conf(self, name: str):
        return zconfig.client_config(config_file=self.config(name))

    def start(self, name: str, *args: str, ready: str) -> None:
        log = self.root / f"{name}.log"
        self.procs[name] = proc = policylib_proc(*args, log=log)
        wait_for_log(log, ready, proc)

    def start_robot(self, r: str) -> None:
        store = robot_store(self.lib, self.root / f"{r}-store")
        self.start(r, "serve", "--store", str(store), "--robot", r, "--zenoh-config", self.config(f"{r}-server"),
                   "--registry", "--task", TASKS[0], "--fetch-deadline", str(FETCH_DEADLINE),
                   ready=f"serving robot {r}")  # fmt: skip

    def stop(self, name: str) -> None:
        stop_server(self.procs.pop(name))

    def close(self) -> None:
        for name in [n for n in self.procs if n != "router"] + ["router"]:
            self.stop(name)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("fleetpki")
    w = World(root, build_library(root / "lib"))
    yield w
    w.close()


def client(world, robot: str, cert: str, timeout: float = 15.0) -> PolicyClient:
    return PolicyClient(robot, world.conf(cert), timeout=timeout)


def test_publish_once_with_the_trainer_then_the_supervisor_selects_everywhere(world):
    reply = publish_adapter(world.lib.extra_bundle, EXTRA_TASK, world.conf("trainer"))
    with FleetSupervisor(world.conf("supervisor")) as sup:
        assert sorted(sup.serving()) == list(ROBOTS)
        first = sup.select(EXTRA_TASK, ROBOTS)
        second = sup.select(EXTRA_TASK, ROBOTS)
    assert [(a.ok, a.adapter, a.source) for a in first] == [(True, reply.adapter, "fetched")] * 3, first
    assert [(a.adapter, a.source) for a in second] == [(reply.adapter, "cached")] * 3, second
    for r in ROBOTS:
        with client(world, r, f"{r}-controller") as c:
            assert c.act(OBS, task=EXTRA_TASK).adapter == reply.adapter


def test_r2s_controller_gets_nothing_from_r1(world):
    with client(world, "r1", "r2-controller", timeout=DENIED) as c:
        for call in (lambda: c.act(OBS), c.status, lambda: c.select(TASKS[1])):
            with pytest.raises(ServiceTimeout, match="no reply on policylib/r1/"):
                call()
    with client(world, "r2", "r2-controller") as c:
        assert c.act(OBS).task  # its own robot answers
        with pytest.raises(ServiceTimeout, match="no reply on policylib/r2/select"):
            c.select(TASKS[1], timeout=DENIED)


def test_the_supervisor_prefetches_and_a_controller_cannot(world):
    bundle = _variant(world.lib.extra_bundle, "peg-insert-side-v3", 4.1)
    reply = publish_adapter(bundle, "peg-insert-side-v3", world.conf("trainer"))
    with client(world, "r3", "operator") as c:
        before = c.status()
    with FleetSupervisor(world.conf("supervisor")) as sup:
        (answer,) = sup.prefetch(["peg-insert-side-v3"], ["r3"])
    assert answer.ok, answer.to_json()
    assert [(r.adapter, r.source) for r in answer.results] == [(reply.adapter, "fetched")]
    assert (answer.active_task, answer.adapter) == (before.active_task, before.adapter)
    with client(world, "r3", "r3-controller", timeout=DENIED) as c:
        with pytest.raises(ServiceTimeout, match="no reply on policylib/r3/prefetch"):
            c.prefetch(["peg-insert-side-v3"])
        assert c.act(OBS).adapter == before.adapter  # the prefetch changed nothing it acts with


def test_each_role_gets_only_what_the_acl_gives_it(world):
    bundle = world.lib.bundles[TASKS[2]]
    for cert in ("supervisor", "r1-server", "r3-controller", "registry"):
        with pytest.raises(RegistryUnreachable, match="no answer on policylib/registry/publish"):
            publish_adapter(bundle, TASKS[2], world.conf(cert), timeout=DENIED)
    with client(world, "r1", "trainer", timeout=DENIED) as c, pytest.raises(ServiceTimeout):
        c.select(TASKS[1])
    with RegistryClient(world.conf("trainer")) as reg, pytest.raises(RegistryUnreachable, match="no answer"):
        reg.ref(TASKS[0], timeout=DENIED)  # the trainer only publishes
    with RegistryClient(world.conf("r1-server")) as reg:
        assert reg.ref(TASKS[0]).digest == world.lib.adapters[TASKS[0]]  # robots read the registry
    with client(world, "r3", "operator") as c:
        assert c.status().robot == "r3"


def test_a_corrupt_publish_is_refused(world):
    truncated = world.lib.bundles[TASKS[1]][:-1000]
    with pytest.raises(RemoteCorruptAdapter):
        publish_adapter(truncated, "push-back-v3", world.conf("trainer"))


def test_add_robot_issues_only_the_new_robots_certificates(world, tmp_path):
    pki = tmp_path / "pki"
    init_fleet(pki, ["a1", "a2"], ("127.0.0.1",), port=zconfig.free_port())
    before = {p.name: p.read_bytes() for p in pki.iterdir() if p.suffix in (".pem", ".key")}
    layout = add_robot(pki, "a9")
    after = {p.name: p.read_bytes() for p in pki.iterdir() if p.suffix in (".pem", ".key")}
    assert {k: after[k] for k in before} == before
    assert set(after) - set(before) == {"a9-server.pem", "a9-server.key", "a9-controller.pem", "a9-controller.key"}
    assert layout.robots == ["a1", "a2", "a9"]
    subjects = [
        s["id"] for s in json.loads((pki / "router.json5").read_text().split("\n", 1)[1])["access_control"]["subjects"]
    ]
    assert {"a9-server", "a9-controller", "a1-controller"} <= set(subjects)
    with pytest.raises(ConfigError, match="already in the fleet"):
        add_robot(pki, "a9")
    with pytest.raises(ConfigError, match="refusing to overwrite"):
        init_fleet(pki, ["b1"], ("127.0.0.1",))
    with pytest.raises(ConfigError, match="not a fleet"):
        add_robot(tmp_path / "nothing", "a3")
    with pytest.raises(ConfigError, match="reserved"):
        init_fleet(tmp_path / "p2", ["registry"])
    with pytest.raises(ConfigError, match="unknown fleet certificate"):
        fleet_rules("r1-pilot")


def test_an_added_robot_serves_with_the_same_ca(world, tmp_path):
    pki = tmp_path / "fleet"
    init_fleet(pki, ["b1"], ("127.0.0.1",), port=zconfig.free_port())
    proc = policylib_run("secure", "add-robot", str(pki), "--robot", "b9")
    assert proc.returncode == 0 and "restart the router" in proc.stdout, proc.stderr
    logs = {n: tmp_path / f"{n}.log" for n in ("router", "b9")}
    router = policylib_proc("secure", "router", str(pki), log=logs["router"])
    robot = None
    try:
        wait_for_log(logs["router"], "router serving", router)
        store = robot_store(world.lib, tmp_path / "b9-store")
        args = ["--store", str(store), "--robot", "b9", "--zenoh-config", str(pki / "b9-server.json5")]
        robot = policylib_proc("serve", *args, "--task", TASKS[0], log=logs["b9"])
        wait_for_log(logs["b9"], "serving robot b9", robot)
        conf = zconfig.client_config(config_file=pki / "b9-controller.json5")
        with PolicyClient("b9", conf, timeout=30) as c:
            c.wait_ready(timeout=30)
            assert c.act(OBS).task == TASKS[0]
        other = zconfig.client_config(config_file=pki / "b1-controller.json5")
        with PolicyClient("b9", other, timeout=DENIED) as c, pytest.raises(ServiceTimeout):
            c.act(OBS)
    finally:
        for p in (robot, router):
            if p is not None:
                stop_server(p)
