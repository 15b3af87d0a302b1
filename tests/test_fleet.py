"""Many robots in one server process: real sessions on 127.0.0.1, servers in subprocesses.

One server (robots ``f1``, ``f2``, ``f3``) serves the module; the restart test starts its own
(robots from a ``--robots`` file). The fold rule and the shared cache are checked in process.
"""

from __future__ import annotations

import json
import signal
import threading

import numpy as np
import pytest
from service_helpers import TASKS, build_library, client_for, offline_actions, start_server, stop_server

from adapters_store import Store
from policylib.errors import ConfigError
from policylib.serve import protocol as P
from policylib.serve import zconfig
from policylib.serve.fleet import Fleet
from policylib.serve.process import read_robots_file
from policylib.serve.runtime import Runtime
from policylib.serve.server import PolicyServer

ROBOTS = ("f1", "f2", "f3")


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    return build_library(tmp_path_factory.mktemp("fleet-lib"))


@pytest.fixture(scope="module")
def fleet_server(lib, tmp_path_factory):
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    log = tmp_path_factory.mktemp("logs") / "fleet.log"
    extra = [a for r in ROBOTS[1:] for a in ("--robot", r)]
    proc = start_server(lib.store_dir, endpoint, ROBOTS[0], *extra, "--task", TASKS[0], log=log)
    clients = {r: client_for(endpoint, r) for r in ROBOTS}
    try:
        for c in clients.values():
            c.wait_ready(timeout=60)
        yield {"endpoint": endpoint, "proc": proc, "log": log, "clients": clients}
    finally:
        for c in clients.values():
            c.close()
        stop_server(proc)


def _obs(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).normal(0.0, 1.0, (n, 39)).astype(np.float32)


def _act_many(client, obs: np.ndarray, out: list) -> None:
    for i, o in enumerate(obs):
        out.append((o, client.act(o, seq=i)))


def _check_replies(lib, replies: list, task: str | None = None) -> None:
    """Every reply's action equals the offline action of the adapter it names (and names ``task``)."""
    by_adapter: dict[str, list] = {}
    for o, r in replies:
        by_adapter.setdefault(r.adapter, []).append((o, r))
    for adapter, rows in by_adapter.items():
        named = lib.task_of(adapter)
        assert all(r.task == named for _, r in rows)
        if task is not None:
            assert named == task
        want = offline_actions(lib.store_dir, named, np.stack([o for o, _ in rows]))
        np.testing.assert_allclose(np.stack([r.action for _, r in rows]), want, rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------- over the wire


def test_three_robots_on_three_tasks_act_concurrently(lib, fleet_server):
    clients = fleet_server["clients"]
    for r, task in zip(ROBOTS, TASKS, strict=True):
        assert clients[r].select(task).adapter == lib.adapters[task]
    replies = {r: [] for r in ROBOTS}
    threads = [
        threading.Thread(target=_act_many, args=(clients[r], _obs(150, seed=i), replies[r]))
        for i, r in enumerate(ROBOTS)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for r, task in zip(ROBOTS, TASKS, strict=True):
        assert len(replies[r]) == 150
        _check_replies(lib, replies[r], task)
    st = clients[ROBOTS[1]].status()
    assert st.robot == ROBOTS[1] and st.active_task == TASKS[1] and st.robots == list(ROBOTS)
    assert st.acts >= 150 and st.memory["robots"] == 3 and st.memory["base"] > 0 and st.memory["rss"] > 0
    assert st.memory["folded"] == 0  # three adapters: every robot acts unmerged over the one base
    assert set(TASKS) <= set(st.cached_tasks)  # one cache for the three robots


def test_a_select_storm_on_one_robot_leaves_the_others_correct(lib, fleet_server):
    clients = fleet_server["clients"]
    for r, task in zip(ROBOTS, TASKS, strict=True):
        clients[r].select(task)
    before = {r: clients[r].status() for r in ROBOTS[1:]}
    replies = {r: [] for r in ROBOTS}
    actors = [
        threading.Thread(target=_act_many, args=(clients[r], _obs(200, seed=10 + i), replies[r]))
        for i, r in enumerate(ROBOTS)
    ]
    for t in actors:
        t.start()
    storm = clients[ROBOTS[0]]
    failed = 0
    for k in range(60):
        storm.select(TASKS[k % 3])
        if k % 10 == 0:  # failed selects and bad requests, on the same robot
            with pytest.raises(P.RemoteUnknownTask, match="no-such-task"):
                storm.select("no-such-task-v3")
            with pytest.raises(P.RemoteBadRequest, match="^bad_request: "):
                storm.request(P.SELECT, b"\xc1")
            failed += 2
    for t in actors:
        t.join()
    _check_replies(lib, replies[ROBOTS[0]])  # each of its replies comes from one adapter
    for r, task in zip(ROBOTS[1:], TASKS[1:], strict=True):
        assert len(replies[r]) == 200
        _check_replies(lib, replies[r], task)
        st = clients[r].status()
        assert st.active_task == task and st.errors == before[r].errors  # nothing reached them
    assert clients[ROBOTS[0]].status().errors_by_code.get("unknown_task", 0) >= failed // 2


def test_restart_after_kill_9_restores_every_robots_task(lib, tmp_path):
    robots = ("k1", "k2", "k3")
    robots_file = tmp_path / "robots.yaml"
    robots_file.write_text("".join(f"- {r}\n" for r in robots[1:]))  # and --robot k1
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    log = tmp_path / "k.log"
    args = ("--robots", str(robots_file))
    proc = start_server(lib.store_dir, endpoint, robots[0], *args, log=log)
    clients = {r: client_for(endpoint, r) for r in robots}
    try:
        for c in clients.values():
            assert c.wait_ready(timeout=60).active_task is None
        chosen = dict(zip(robots, (TASKS[2], TASKS[1], TASKS[2]), strict=True))
        for r, task in chosen.items():
            clients[r].select(task)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        proc = start_server(lib.store_dir, endpoint, robots[0], *args, "--task", TASKS[0], log=log)
        for r, task in chosen.items():
            st = clients[r].wait_ready(timeout=60)
            assert (st.active_task, st.adapter) == (task, lib.adapters[task])  # restored, not --task
            assert clients[r].act(_obs(1, seed=3)[0], task=task).adapter == lib.adapters[task]
    finally:
        for c in clients.values():
            c.close()
        rc = stop_server(proc)
    assert rc == 0
    text = log.read_text()
    for r in robots:
        assert f"of robot {r}" in text and f"stopped serving robot {r}" in text


# --------------------------------------------------------------------------- in process


def test_the_fold_rule_and_the_shared_cache(lib):
    fleet = Fleet(Store(lib.store_dir))
    a, b = (Runtime(fleet=fleet) for _ in range(2))
    try:
        assert not a.select(TASKS[0]).cached and b.select(TASKS[0]).cached  # b reuses a's entry
        assert fleet.settle(timeout=30)
        assert a.active.actor.merged and a.active.actor is b.active.actor  # one folded copy, shared
        assert fleet.memory()["folded"] == a.active.actor.nbytes_private
        assert a.own_nbytes() == b.own_nbytes() == a.active.actor.nbytes_private // 2
        b.select(TASKS[1])
        assert fleet.settle(timeout=30)
        assert not a.active.actor.merged and not b.active.actor.merged  # two adapters: no fold
        assert fleet.memory()["folded"] == 0 and a.own_nbytes() == 0
        obs = _obs(8, seed=4)
        for rt, task in ((a, TASKS[0]), (b, TASKS[1])):
            want = offline_actions(lib.store_dir, task, obs)
            got = np.stack([rt.act(o).action for o in obs])
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
        b.select(TASKS[0])
        assert fleet.settle(timeout=30) and a.active.actor.merged and a.active.actor is b.active.actor
    finally:
        fleet.close()


def test_the_cache_never_evicts_an_active_adapter_of_any_robot(lib):
    store = Store(lib.store_dir)
    one = Runtime(store, merge=False).fleet.preload(TASKS[0]).nbytes
    fleet = Fleet(store, cache_bytes=one)
    robots = [Runtime(fleet=fleet, merge=False) for _ in TASKS]
    for rt, task in zip(robots, TASKS, strict=True):
        rt.select(task)
    assert sorted(fleet.cached()) == sorted(TASKS)  # over budget: every adapter is some robot's active one
    robots[0].select(TASKS[1])
    assert sorted(fleet.cached()) == sorted(TASKS[1:])  # TASKS[0] is nobody's now


def test_server_robot_list_errors(lib, tmp_path):
    with pytest.raises(ConfigError, match="more than once: r1"):
        PolicyServer(lib.store_dir, robots=["r1", "r2", "r1"])
    with pytest.raises(ConfigError, match="invalid robot id"):
        PolicyServer(lib.store_dir, robots=["r1", "a/b"])
    with pytest.raises(ConfigError, match="at least one robot"):
        PolicyServer(lib.store_dir, robots=[])
    with pytest.raises(ConfigError, match="one per robot"):
        PolicyServer(lib.store_dir, robots=["r1", "r2"], state_file=tmp_path / "s.json")


@pytest.mark.parametrize(
    ("text", "want"),
    [("- r1\n- r2\n", ["r1", "r2"]), ("[a, b, c]", ["a", "b", "c"]), ("# cell 1\nr1\n\nr2  # left\n", ["r1", "r2"])],
)
def test_robots_file(tmp_path, text, want):
    f = tmp_path / "robots"
    f.write_text(text)
    assert read_robots_file(f) == want


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("- r1\n- r1\n", "more than once"),
        ("- {a: 1}\n", "must list robot ids"),
        ("r*\n", "invalid robot id"),
        ("", "at least one"),
    ],
)
def test_robots_file_errors(tmp_path, text, match):
    f = tmp_path / "robots"
    f.write_text(text)
    with pytest.raises(ConfigError, match=match):
        read_robots_file(f)
    with pytest.raises(ConfigError, match="does not exist"):
        read_robots_file(tmp_path / "missing")


# --------------------------------------------------------------------------- the benchmark


@pytest.mark.slow  # the benchmark's smoke run (~20 s): its figures come from `policylib bench fleet`
def test_bench_fleet_quick(tmp_path):
    import psutil

    from benchmarks.fleet import QUICK, run_fleet_bench

    out = tmp_path / "benchmarks.md"
    res = run_fleet_bench(out, quick=True, client_processes=2)
    assert sorted(res["results"]) == list(QUICK["counts"])
    pids = []
    for n, r in res["results"].items():
        for layout, processes in (("one", 1), ("per-robot", n)):
            assert r[layout]["memory"]["processes"] == processes and r[layout]["memory"]["rss"] > 0
            assert len(r[layout]["per_robot"]) == n and r[layout]["pooled"]["n"] > 0
            assert r[layout]["client_processes"] == n and len(set(r[layout]["client_pids"])) == n
            pids += r[layout]["client_pids"]
    text = out.read_text()
    assert "<!-- bench:fleet:start -->" in text
    assert "| 2 | one process | 1 | 2 |" in text and "| 2 | one process per robot | 2 | 2 |" in text
    assert "| 2 | one process, an act thread per robot | 1 | 2 |" in text  # serve --no-batch beside it
    assert "threads" not in res["results"][1]  # one robot is never batched
    assert all(r[lay]["cpu_per_act_us"] > 0 for r in res["results"].values() for lay in ("one", "per-robot"))
    assert res["targets"]["memory_ratio"] is None
    record = json.loads((tmp_path / "benchmarks" / "fleet.json").read_text())  # the record the section comes from
    assert sorted(record["results"], key=int) == [str(n) for n in QUICK["counts"]]
    assert pids and not [pid for pid in pids if psutil.pid_exists(pid)]  # every client process ended


def test_bench_fleet_spreads_robots_over_the_client_processes():
    from benchmarks.fleet import controllers_text, run_fleet_bench, spread

    robots = [f"r{i}" for i in range(5)]
    assert spread(robots, 16) == [[r] for r in robots]
    assert spread(robots, 2) == [["r0", "r2", "r4"], ["r1", "r3"]]
    assert controllers_text([1, 5], 2) != controllers_text([1, 5], 16)
    with pytest.raises(ConfigError, match="client_processes must be at least 1"):
        run_fleet_bench(None, counts=(1,), client_processes=0)


def test_bench_fleet_client_process_reports_its_error(tmp_path):
    import psutil

    from benchmarks.fleet_client import ClientProcess, stop_clients
    from policylib.errors import PolicylibError

    endpoint = zconfig.tcp_endpoint(zconfig.free_port())  # nothing serves there
    c = ClientProcess(["nobody"], [TASKS[0]], [endpoint], tmp_path / "client.log", timeout=1.0)
    try:
        with pytest.raises(PolicylibError, match=r"fleet client process \d+ \(robots nobody\) failed: "):
            c.wait_ready()
    finally:
        stop_clients([c])
    assert c.proc.returncode == 1 and not psutil.pid_exists(c.pid)


def test_bench_fleet_target_pools_both_one_robot_rows():
    """The one-robot baseline is both one-robot rows' acts pooled, not either row alone."""
    from benchmarks.fleet import _targets, markdown

    def row(p99, rss, each=None):
        mem = {"rss": rss, "processes": 1, **({"rss_each": each} if each else {})}
        return {"pooled": {"p99": p99}, "memory": mem}

    results = {
        1: {"one": row(900.0, 90e6), "per-robot": row(1700.0, 90e6), "alone": {"p99": 1200.0}},
        16: {"one": row(1500.0, 95e6), "per-robot": row(1800.0, 1440e6, each=[90e6] * 16)},
    }
    t = _targets(results)
    assert t["alone_p99"] == 1200.0 and t["p99_ratio"] == pytest.approx(1.25) and t["p99_met"]
    assert t["memory_ratio"] == pytest.approx(95 / 90) and t["memory_met"]
    del results[1]["alone"]  # a record without the pooled row falls back to the per-robot row
    assert _targets(results)["p99_ratio"] == pytest.approx(1500 / 1700)
    text = markdown(
        {
            "date": "2026-01-01",
            "machine": "m",
            "settings": {"hz": 50, "counts": [1, 16], "client_processes": 2, "blocks": 1, "seconds": 1, "tasks": 6},
            "results": {},
            "targets": _targets({**results, 1: {**results[1], "alone": {"p99": 1200.0}}}),
        }
    )
    assert "1.25x" in text and "(1200 µs" in text  # the ratio and the pooled baseline it is against
