"""Fleet rollout through ``policylib-supervisor select --robots/--all [--canary K]`` and its API.

Real robot processes behind a real zenoh router, fetching from a real registry. A canary that
fails is put back on the adapter it served before and the other robots are never touched.
"""

from __future__ import annotations

import json
import threading

import pytest
from fleet_helpers import Fleet, supervisor_run
from service_helpers import TASKS, _variant, build_library

from policylib.errors import ConfigError
from policylib.serve import protocol, zconfig
from policylib.serve.client import PolicyClient
from supervisor.rollout import FleetSupervisor, parse_robots

ROBOTS = ("c1", "c2", "c3")


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    root = tmp_path_factory.mktemp("rollout")
    f = Fleet(root, build_library(root / "lib"), ROBOTS)
    yield f
    f.close()


def conf(fleet):
    return zconfig.client_config([fleet.endpoint], mode="client")


def publish(fleet, task: str, scale: float) -> str:
    """Publish a new adapter for ``task`` straight into the registry's store (the registry serves it)."""
    from adapters_store import Store

    bundle = _variant(fleet.lib.bundles[TASKS[0]], task, scale)
    return str(Store(fleet.registry_store).add_adapter(bundle, task).digest)


def active(fleet, robot: str) -> tuple[str | None, str | None]:
    with PolicyClient(robot, conf(fleet), timeout=15) as c:
        st = c.wait_ready(timeout=30)
    return st.active_task, st.adapter


def sup_args(fleet) -> list[str]:
    return ["--connect", fleet.endpoint, "--mode", "client", "--json"]


def test_select_on_every_robot_reports_fetched_then_cached(fleet):
    digest = publish(fleet, "button-press-v3", 1.3)
    for r in ROBOTS:
        active(fleet, r)  # every robot serves before --all looks for them
    first = supervisor_run("select", "button-press-v3", "--all", *sup_args(fleet))
    assert first.returncode == 0, first.stdout + first.stderr
    acks = json.loads(first.stdout)["acks"]
    assert sorted(a["robot"] for a in acks) == sorted(ROBOTS)
    assert {(a["adapter"], a["source"]) for a in acks} == {(digest, "fetched")}
    assert all(a["select_ms"] > 0 for a in acks)
    again = supervisor_run("select", "button-press-v3", "--robots", ",".join(ROBOTS), *sup_args(fleet))
    assert again.returncode == 0, again.stderr
    assert {(a["adapter"], a["source"]) for a in json.loads(again.stdout)["acks"]} == {(digest, "cached")}
    status = supervisor_run("status", "--all", *sup_args(fleet))
    assert status.returncode == 0, status.stderr
    rows = [json.loads(line) for line in status.stdout.splitlines()]
    assert sorted(r["robot"] for r in rows) == sorted(ROBOTS)
    assert {(r["active_task"], r["adapter"]) for r in rows} == {("button-press-v3", digest)}, rows


def test_a_failing_canary_is_restored_and_the_others_are_untouched(fleet):
    with FleetSupervisor(conf(fleet)) as sup:
        for a in sup.select(TASKS[1], ROBOTS):
            assert a.ok, a.error
    before = {r: active(fleet, r) for r in ROBOTS}
    publish(fleet, "coffee-push-v3", 1.9)
    proc = supervisor_run(
        "select", "coffee-push-v3", "--robots", ",".join(ROBOTS), "--canary", "1", "--until-success", "1",
        "--window", "2", *sup_args(fleet),
    )  # fmt: skip
    assert proc.returncode == 1, proc.stdout + proc.stderr
    report = json.loads(proc.stdout)
    assert "successful episode(s) did not come from {'c1': 0}" in report["failure"]
    assert [a["robot"] for a in report["acks"]] == ["c1"] and report["acks"][0]["source"] == "fetched"
    assert [(a["robot"], a["adapter"]) for a in report["restored"]] == [("c1", before["c1"][1])]
    assert {r: active(fleet, r) for r in ROBOTS} == before  # the canary back, the others never touched


def _report_successes(fleet, robot: str, task: str, stop: threading.Event, run: str | None = None) -> None:
    """A controller's successful episode reports: all ``episode`` 1 (of no ``run``), or each a new
    episode of ``run``... unless ``run`` is ``"again"``: the same report delivered over and over."""
    with PolicyClient(robot, conf(fleet), timeout=5) as c:
        n = 0
        while not stop.wait(0.2):
            n += 1
            ids = {} if run is None else {"run": run, "episode": 1 if run == "again" else n}
            c.publish_event("episode", task=task, success=True, steps=10, **{"episode": 1, **ids})


def _with_controller(fleet, robot: str, task: str, run: str | None, action):
    stop = threading.Event()
    controller = threading.Thread(target=_report_successes, args=(fleet, robot, task, stop, run), daemon=True)
    controller.start()
    try:
        return action()
    finally:
        stop.set()
        controller.join()


def test_until_success_on_the_cli_goes_on_once_the_canary_succeeded(fleet):
    digest = publish(fleet, "hand-insert-v3", 2.9)
    args = ["select", "hand-insert-v3", "--robots", "c3,c1,c2", "--canary", "1", "--until-success", "3"]
    proc = _with_controller(
        fleet, "c3", "hand-insert-v3", "run-a", lambda: supervisor_run(*args, "--window", "60", *sup_args(fleet))
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads(proc.stdout)
    assert (report["ok"], report["failure"], report["canaries"]) == (True, None, ["c3"])
    assert [(a["robot"], a["adapter"]) for a in report["acks"]] == [("c3", digest), ("c1", digest), ("c2", digest)]
    assert all(active(fleet, r) == ("hand-insert-v3", digest) for r in ROBOTS)


def test_a_report_delivered_again_counts_once_and_the_canary_fails(fleet):
    with FleetSupervisor(conf(fleet)) as sup:
        for a in sup.select(TASKS[2], ROBOTS):
            assert a.ok, a.error
    before = {r: active(fleet, r) for r in ROBOTS}
    publish(fleet, "door-close-v3", 3.1)

    def rollout():
        with FleetSupervisor(conf(fleet)) as sup:
            return sup.rollout("door-close-v3", list(ROBOTS), canaries=["c2"], until_success=2, window_s=2)

    report = _with_controller(fleet, "c2", "door-close-v3", "again", rollout)
    assert not report.ok and "successful episode(s) did not come from {'c2': 1}" in report.failure
    assert [(a.robot, a.adapter) for a in report.restored] == [("c2", before["c2"][1])]
    assert {r: active(fleet, r) for r in ROBOTS} == before  # the canary back, the others never touched


def test_a_passing_canary_goes_on_to_the_rest(fleet):
    digest = publish(fleet, "dial-turn-v3", 2.3)

    def rollout():
        with FleetSupervisor(conf(fleet)) as sup:
            return sup.rollout("dial-turn-v3", list(ROBOTS), canaries=["c2"], until_success=2, window_s=30)

    report = _with_controller(fleet, "c2", "dial-turn-v3", None, rollout)
    assert report.ok, report.to_json()
    assert [a.robot for a in report.acks] == ["c2", "c1", "c3"]
    assert {a.adapter for a in report.acks} == {digest}
    assert all(active(fleet, r) == ("dial-turn-v3", digest) for r in ROBOTS)


def test_an_erroring_canary_stops_the_rollout(fleet):
    with FleetSupervisor(conf(fleet)) as sup:
        report = sup.rollout("no-such-task-v3", list(ROBOTS), canaries=2)
    assert not report.ok and "unknown_task" in report.failure
    assert [a.robot for a in report.acks] == ["c1", "c2"] and report.restored == []


def test_robot_lists_and_canaries_are_checked():
    assert parse_robots(" r1, r2 ,r3") == ["r1", "r2", "r3"]
    with pytest.raises(ConfigError, match="named twice"):
        parse_robots("r1,r1")
    with pytest.raises(ConfigError, match="invalid robot id"):
        parse_robots("r1,a/b")
    with pytest.raises(ConfigError, match="names no robot"):
        parse_robots(" , ")
    with FleetSupervisor(
        zconfig.client_config([zconfig.tcp_endpoint(zconfig.free_port())], mode="peer"), timeout=2
    ) as sup:
        with pytest.raises(ConfigError, match="non-empty subset"):
            sup.rollout("reach-v3", ["r1"], canaries=["r9"])
        assert sup.select("reach-v3", []) == []
        (ack,) = sup.select("reach-v3", ["nobody"])
    assert not ack.ok and ack.error.startswith("timeout") and protocol.ServiceTimeout.code == "timeout"


def test_the_fleet_rollout_example(fleet, tmp_path):
    import subprocess
    import sys

    from service_helpers import REPO, subprocess_env

    f = tmp_path / "faucet-open.safetensors"
    f.write_bytes(_variant(fleet.lib.bundles[TASKS[0]], "faucet-open-v3", 2.7))
    argv = [
        sys.executable,
        "examples/fleet_rollout.py",
        str(f),
        "--task",
        "faucet-open-v3",
        "--connect",
        fleet.endpoint,
    ]
    proc = subprocess.run(
        [*argv, "--robots", ",".join(ROBOTS), "--canary", "c3"],
        cwd=REPO, env=subprocess_env(), capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    digest = lines[0]["published"]
    assert [(a["robot"], a["adapter"], a["source"]) for a in lines[1:-1]] == [
        ("c3", digest, "fetched"), ("c1", digest, "fetched"), ("c2", digest, "fetched"),
    ]  # fmt: skip
    assert lines[-1] == {"ok": True, "failure": None, "restored": []}
