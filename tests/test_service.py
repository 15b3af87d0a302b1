"""The policy service over real Zenoh sessions: servers, controller and workers in subprocesses,
on 127.0.0.1 with random free ports and multicast scouting off.

One server (robot ``r1``) serves the whole module; the restart and client-mode tests start
their own (robots ``r2``/``r3``, same store).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh
from service_helpers import (
    EXTRA_TASK,
    REPO,
    TASKS,
    build_library,
    client_for,
    offline_actions,
    start_server,
    stop_server,
    subprocess_env,
)

from adapters_store.names import digest_of
from policylib.errors import ConfigError
from policylib.serve import protocol as P
from policylib.serve import zconfig


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    return build_library(tmp_path_factory.mktemp("service-lib"))


@pytest.fixture(scope="module")
def server(lib, tmp_path_factory):
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    log = tmp_path_factory.mktemp("logs") / "r1.log"
    proc = start_server(lib.store_dir, endpoint, "r1", "--task", TASKS[0], log=log)
    yield {"endpoint": endpoint, "proc": proc, "log": log}
    stop_server(proc)


@pytest.fixture(scope="module")
def client(server):
    with client_for(server["endpoint"], "r1") as c:
        c.wait_ready(timeout=60)
        yield c


def obs_batch(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(0.0, 1.0, (n, 39)).astype(np.float32)


def assert_alive(client) -> None:
    assert client.status().robot == client.robot


# --------------------------------------------------------------------------- end to end


def test_status_act_select_round_trip(lib, client):
    st = client.status()
    assert st.active_task == TASKS[0] and st.adapter == lib.adapters[TASKS[0]] and st.base == lib.base
    assert set(TASKS) <= set(st.tasks) and st.protocol == P.PROTOCOL_VERSION
    obs = obs_batch(5)
    for task in (TASKS[1], TASKS[0]):
        ack = client.select(task)
        assert ack.task == task and ack.adapter == lib.adapters[task] and ack.select_ms >= 0
        want = offline_actions(lib.store_dir, task, obs)
        for i, o in enumerate(obs):
            r = client.act(o, task=task, seq=100 + i)
            assert (r.task, r.adapter, r.seq) == (task, lib.adapters[task], 100 + i)
            np.testing.assert_allclose(r.action, want[i], rtol=1e-5, atol=1e-6)
    assert client.status().cached_tasks and TASKS[1] in client.status().cached_tasks
    t = client.status().act_us  # server-side act times of the acts above (and any before)
    assert t["n"] >= 10 and 0 < t["p50"] <= t["p99"]


def test_obs_may_be_a_list_of_numbers(client):
    r1 = client.act(obs_batch(1)[0])
    raw = client.request(P.ACT, msgpack.packb({"obs": [float(x) for x in obs_batch(1)[0]], "seq": 7}))
    r2 = P.decode_act_reply(raw)
    assert np.array_equal(r1.action, r2.action) and r2.seq == 7


def test_tasks_give_different_actions(lib):
    obs = obs_batch(3)
    a, b = (offline_actions(lib.store_dir, t, obs) for t in TASKS[:2])
    assert not np.allclose(a, b, atol=1e-3)


def test_add_adapter_then_select_it(lib, client):
    reply = client.add_adapter(EXTRA_TASK, lib.extra_bundle)
    assert reply.task == EXTRA_TASK and reply.adapter == digest_of(lib.extra_bundle) and not reply.existed
    assert EXTRA_TASK in client.status().tasks and EXTRA_TASK in client.status().cached_tasks
    ack = client.select(EXTRA_TASK)
    assert ack.adapter == reply.adapter and ack.cached
    obs = obs_batch(2, seed=5)
    want = offline_actions(lib.store_dir, EXTRA_TASK, obs)
    for o, w in zip(obs, want, strict=False):
        np.testing.assert_allclose(client.act(o, task=EXTRA_TASK).action, w, rtol=1e-5, atol=1e-6)
    again = client.add_adapter(EXTRA_TASK, lib.extra_bundle)
    assert again.existed and again.adapter == reply.adapter
    client.select(TASKS[0])


def test_push_cli_and_push_adapter(lib, server, tmp_path):
    from policylib.serve.client import push_adapter

    f = tmp_path / "adapter.safetensors"
    f.write_bytes(lib.bundles[TASKS[2]])
    assert (
        push_adapter(f, "pick-place-copy", "r1", zconfig.client_config([server["endpoint"]])) == lib.adapters[TASKS[2]]
    )
    proc = subprocess.run(
        [
            sys.executable,
            "examples/trainer_push.py",
            str(f),
            "--task",
            "pick-place-copy2",
            "--robot",
            "r1",
            "--connect",
            server["endpoint"],
        ],
        cwd=REPO,
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == lib.adapters[TASKS[2]]
    push = [sys.executable, "-c", "import typer; from policylib.cli.serve import push_cmd; typer.run(push_cmd)"]
    proc = subprocess.run(
        [*push, str(f), "--task", "pick-place-copy3", "--force", "--robot", "r1", "--connect", server["endpoint"]],
        cwd=REPO,
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0 and proc.stdout.strip() == lib.adapters[TASKS[2]], proc.stderr[-2000:]
    bad = tmp_path / "foreign.safetensors"
    bad.write_bytes(lib.foreign_bundle)
    proc = subprocess.run(
        [*push, str(bad), "--task", "foreign-v3", "--force", "--robot", "r1", "--connect", server["endpoint"]],
        cwd=REPO,
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    last = proc.stderr.strip().splitlines()[-1]  # after the --force warnings
    assert proc.returncode == 1 and last.startswith("error: incompatible_adapter: adapter was trained on base")


# --------------------------------------------------------------------------- bad input on every key


def _raw_error(client, endpoint: str, payload: bytes | None, code: str, match: str = "") -> P.ServiceError:
    """Send raw bytes; expect an error reply ``code: ...match...``; check the server still answers."""
    with pytest.raises(P.ServiceError, match=f"^{code}: .*{match}") as info:
        client.request(endpoint, payload, timeout=30)
    assert info.value.code == code
    assert_alive(client)
    return info.value


@pytest.mark.parametrize("endpoint", [P.ACT, P.SELECT, P.STATUS, P.ADD])
@pytest.mark.parametrize(
    ("payload", "code"),
    [
        (b"\xc1\xff garbage", "bad_request"),
        (msgpack.packb({"task": "x", "obs": b"1234"})[:-3], "bad_request"),  # truncated msgpack
        (msgpack.packb([1, 2]), "bad_request"),
        (msgpack.packb({"task": msgpack.ExtType(1, b"z")}), "bad_request"),
    ],
)
def test_malformed_payloads(client, endpoint, payload, code):
    _raw_error(client, endpoint, payload, code, "msgpack|must be a msgpack map")


@pytest.mark.parametrize("endpoint", [P.ACT, P.SELECT, P.STATUS, P.ADD])
def test_oversize_payloads(client, endpoint):
    _raw_error(client, endpoint, b"\x00" * (P.MAX_PAYLOAD[endpoint] + 1), "too_large", "exceeds the .* byte limit")


@pytest.mark.parametrize(
    ("obs", "match"),
    [
        (np.zeros(38, np.float32).tobytes(), "must have 39 values"),
        (np.zeros(40, np.float32).tobytes(), "must have 39 values"),
        (np.zeros(39, np.float64).tobytes(), "must have 39 values"),  # wrong dtype: 78 float32 values
        (np.zeros(39, np.float16).tobytes() + b"\x00\x00", "must have 39 values"),
        (b"\x00" * 157, "not a multiple of 4"),
        ("thirty-nine floats", "obs must be float32 bin"),
        ([1.0] * 38, "must have 39 values"),
        ([None] * 39, "values must be numbers"),
        (np.full(39, np.nan, np.float32).tobytes(), "NaN or Inf"),
        (np.r_[np.zeros(38), np.inf].astype(np.float32).tobytes(), "NaN or Inf"),
        ([0.0] * 38 + [-float("inf")], "NaN or Inf"),
    ],
)
def test_bad_observations(client, obs, match):
    _raw_error(client, P.ACT, msgpack.packb({"obs": obs}, use_bin_type=True), "bad_obs", match)


def test_act_without_payload_or_obs(client):
    _raw_error(client, P.ACT, None, "bad_request", "act needs a payload")
    _raw_error(client, P.ACT, msgpack.packb({"seq": 1}), "bad_request", "obs: Field required")


def test_task_mismatch_is_refused(client):
    active = client.status().active_task
    other = next(t for t in TASKS if t != active)
    with pytest.raises(P.RemoteTaskMismatch, match=f"task_mismatch: active task is '{active}'"):
        client.act(obs_batch(1)[0], task=other)
    assert client.act(obs_batch(1)[0], task=active).task == active


@pytest.mark.parametrize(
    ("task", "error", "match"),
    [
        ("no-such-task-v3", P.RemoteUnknownTask, "unknown_task: unknown task 'no-such-task-v3'"),
        ("sha256:" + "0" * 64, P.RemoteUnknownTask, "unknown_task: object sha256:0+ not found"),
        ("../etc/passwd", P.RemoteBadRequest, "bad_request: invalid task name"),
    ],
)
def test_select_errors_keep_the_active_task(client, task, error, match):
    before = client.status()
    with pytest.raises(error, match=match):
        client.select(task)
    after = client.status()
    assert (after.active_task, after.adapter) == (before.active_task, before.adapter)


def test_select_without_task(client):
    _raw_error(client, P.SELECT, msgpack.packb({}), "bad_request", "task: Field required")
    _raw_error(client, P.SELECT, None, "bad_request", "select needs a payload")


def _add_payload(task: str, adapter: bytes, digest: str | None = None, field: str = "adapter") -> bytes:
    m = {"task": task, field: adapter}
    if digest is not None:
        m["digest"] = digest
    return msgpack.packb(m, use_bin_type=True)


def test_add_adapter_of_another_base(lib, client):
    with pytest.raises(P.RemoteIncompatibleAdapter, match="incompatible_adapter: adapter was trained on base"):
        client.add_adapter("foreign-v3", lib.foreign_bundle)
    assert "foreign-v3" not in client.status().tasks


def test_add_corrupted_bundles(lib, client):
    good = lib.bundles[TASKS[1]]
    flipped = bytearray(good)
    flipped[len(good) // 2] ^= 0x01  # still parses: only the digest tells
    _raw_error(
        client,
        P.ADD,
        _add_payload("corrupt-v3", bytes(flipped), digest_of(good)),
        "corrupt_adapter",
        "not the announced",
    )
    _raw_error(client, P.ADD, _add_payload("corrupt-v3", good[: len(good) // 2]), "corrupt_adapter", "truncated")
    _raw_error(
        client, P.ADD, _add_payload("corrupt-v3", b"\x08" + b"\x00" * 200), "corrupt_adapter", "not a safetensors file"
    )
    _raw_error(client, P.ADD, _add_payload("corrupt-v3", lib.base_bundle), "corrupt_adapter", "not an adapter")
    _raw_error(client, P.ADD, _add_payload("bad/name", good), "bad_request", "invalid task name")
    _raw_error(
        client,
        P.ADD,
        _add_payload("corrupt-v3", good, "sha256:xyz"),
        "bad_request",
        "digest: String should match pattern",
    )
    assert "corrupt-v3" not in client.status().tasks


def test_add_reads_the_older_field_name_bundle(lib, client):
    """A controller that still names the adapter's bytes ``bundle`` (the older name) is served."""
    good = lib.bundles[TASKS[1]]
    reply = P.decode_reply(
        P.ADD, client.request(P.ADD, _add_payload("older-name-v3", good, field="bundle"), timeout=30)
    )
    assert (reply.task, reply.adapter) == ("older-name-v3", digest_of(good))
    assert "older-name-v3" in client.status().tasks


def test_client_refuses_oversize_bundle_locally(client):
    with pytest.raises(P.TooLarge, match="adapters/add payload of .* exceeds"):
        client.add_adapter("big-v3", b"\x00" * (P.MAX_PAYLOAD[P.ADD] + 1))


def test_errors_are_counted_and_published(server, client):
    seen: list[P.Event] = []
    got = threading.Event()

    def on_event(ev):
        seen.append(ev)
        if ev.event == "error":
            got.set()

    sub = client.subscribe_events(on_event)
    try:
        deadline = time.monotonic() + 30
        while not got.is_set() and time.monotonic() < deadline:  # the subscription needs a moment to propagate
            with pytest.raises(P.RemoteBadRequest):
                client.request(P.ACT, b"\xc1")
            got.wait(0.2)
    finally:
        sub.undeclare()
    ev = next(e for e in seen if e.event == "error")
    assert ev.robot == "r1" and (ev.model_extra or {})["code"] == "bad_request"
    assert client.status().errors > 0


# --------------------------------------------------------------------------- concurrency


def test_concurrent_acts_during_100_switches(lib, server, client, tmp_path):
    a, b = TASKS[0], TASKS[1]
    client.select(a)
    workers = []
    for i in range(2):
        out = tmp_path / f"w{i}.npz"
        p = subprocess.Popen(
            [
                sys.executable,
                "tests/service_helpers.py",
                "act-worker",
                "--endpoint",
                server["endpoint"],
                "--robot",
                "r1",
                "--out",
                str(out),
                "--seed",
                str(i),
            ],
            cwd=REPO,
            env=subprocess_env(),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        workers.append((p, out))
    try:
        for p, _ in workers:
            assert p.stdout.readline().strip() == "ready"
        for p, _ in workers:
            p.stdin.write("go\n")
            p.stdin.flush()
        acks = [client.select(b if k % 2 == 0 else a) for k in range(100)]
        assert all(ack.cached for ack in acks[2:])
    finally:
        for p, _ in workers:
            if p.poll() is None:
                p.stdin.write("stop\n")
                p.stdin.close()
        summaries = [json.loads(p.stdout.readline()) for p, _ in workers]
        for p, _ in workers:
            p.wait(timeout=60)
    assert all(s["n_errors"] == 0 for s in summaries), summaries
    seen = set()
    for _, out in workers:
        data = np.load(out)
        assert len(data["obs"]) > 0
        for task in (a, b):
            rows = data["adapter"] == lib.adapters[task]
            if not rows.any():
                continue
            seen.add(task)
            assert (data["task"][rows] == task).all()
            want = offline_actions(lib.store_dir, task, data["obs"][rows])
            other = offline_actions(lib.store_dir, b if task == a else a, data["obs"][rows])
            np.testing.assert_allclose(data["action"][rows], want, rtol=1e-5, atol=1e-6)
            # the two tasks are distinguishable on (almost) every row: a mixed reply could not pass
            assert (~np.isclose(want, other, rtol=1e-5, atol=1e-6).all(axis=1)).mean() > 0.9
    assert seen == {a, b}  # both adapters served while switching


# --------------------------------------------------------------------------- controller, supervisor


def test_controller_example_with_supervisor_plan(lib, server, client):
    from supervisor.api import Plan, PlanStep, Supervisor

    task = TASKS[1]
    results: list = []
    with Supervisor("r1", zconfig.client_config([server["endpoint"]])) as sup:
        plan = Plan(steps=[PlanStep(task=task, episodes=1, timeout=240)])
        runner = threading.Thread(target=lambda: results.extend(sup.run(plan)))
        runner.start()
        while client.status().active_task != task:
            time.sleep(0.05)
        proc = subprocess.run(
            [
                sys.executable,
                "examples/robot_controller.py",
                "--robot",
                "r1",
                "--connect",
                server["endpoint"],
                "--episodes",
                "1",
                "--max-steps",
                "300",
                "--task",
                task,
            ],
            cwd=REPO,
            env=subprocess_env(),
            capture_output=True,
            text=True,
            timeout=240,
        )
        runner.join(timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"{task}: success 0/1" in proc.stdout and "act latency p50" in proc.stdout and "p99" in proc.stdout
    acts = re.search(r"\((\d+) acts\)", proc.stdout)
    assert acts and int(acts.group(1)) >= 300, proc.stdout  # one act a step; a missed reply is asked again
    assert len(results) == 1 and results[0].outcome == "episodes" and results[0].episodes == 1
    assert results[0].reports[0]["steps"] == 300


def test_supervisor_cli(lib, server, client):  # client: waits until the server answers
    def run(*args):
        return subprocess.run(
            [sys.executable, "-m", "supervisor.cli", *args],
            cwd=REPO,
            env=subprocess_env(),
            capture_output=True,
            text=True,
            timeout=120,
        )

    ok = run("select", TASKS[2], "--robot", "r1", "--connect", server["endpoint"])
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.startswith(f"{TASKS[2]} {lib.adapters[TASKS[2]]} select ") and " ms" in ok.stdout
    st = run("status", "--robot", "r1", "--connect", server["endpoint"], "--json")
    assert st.returncode == 0 and json.loads(st.stdout)["active_task"] == TASKS[2]
    from policylib.serve.hostqos import auto_poll_us

    assert json.loads(st.stdout)["act_poll_us"] == auto_poll_us()[0]  # serve's default window on this machine
    text = run("status", "--robot", "r1", "--connect", server["endpoint"])
    want = f"act polling  {auto_poll_us()[0]:g} µs window" if auto_poll_us()[0] else "act polling  off"
    assert text.returncode == 0 and f"active task  {TASKS[2]}" in text.stdout and want in text.stdout
    bad = run("select", "no-such-task-v3", "--robot", "r1", "--connect", server["endpoint"])
    assert bad.returncode == 2 and bad.stderr.strip().count("\n") == 0  # an unknown task is a usage error
    assert bad.stderr.startswith("error: unknown_task: unknown task 'no-such-task-v3'")
    gone = run("select", TASKS[0], "--robot", "nobody", "--connect", server["endpoint"], "--timeout", "1")
    assert gone.returncode == 3 and gone.stderr.startswith("error: timeout: no reply on policylib/nobody/select")


def test_plan_file_errors(tmp_path):
    from supervisor.api import PlanError, load_plan

    p = tmp_path / "plan.yaml"
    p.write_text("steps:\n  - task: reach-v3\n")
    with pytest.raises(PlanError, match="needs 'duration', 'until: success' or 'episodes'"):
        load_plan(p)
    p.write_text("steps: [{task: reach-v3, until: forever}]\n")
    with pytest.raises(PlanError, match="steps.0.until"):
        load_plan(p)
    p.write_text("steps: [\n")
    with pytest.raises(PlanError, match="not valid YAML"):
        load_plan(p)
    with pytest.raises(PlanError, match="cannot read plan"):
        load_plan(tmp_path / "missing.yaml")
    from policylib.library import read_listing

    shipped = set(read_listing()["tasks"])
    assert {s.task for s in load_plan(REPO / "examples" / "plan.yaml").steps} <= shipped  # runs on the shipped library


# --------------------------------------------------------------------------- restart, shutdown, client mode


def test_restart_after_kill_9_restores_the_active_task(lib, tmp_path):
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    log = tmp_path / "r2.log"
    proc = start_server(lib.store_dir, endpoint, "r2", log=log)
    try:
        with client_for(endpoint, "r2") as c:
            assert c.wait_ready(timeout=60).active_task is None
            with pytest.raises(P.RemoteNoActiveTask, match="no_active_task"):
                c.act(obs_batch(1)[0])
            c.select(TASKS[2])
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)
            proc = start_server(lib.store_dir, endpoint, "r2", "--task", TASKS[0], log=log)
            st = c.wait_ready(timeout=60)
            assert (st.active_task, st.adapter) == (TASKS[2], lib.adapters[TASKS[2]])  # not --task
            r = c.act(obs_batch(1)[0], task=TASKS[2])
            assert r.adapter == lib.adapters[TASKS[2]]
    finally:
        rc = stop_server(proc)
    assert rc == 0  # SIGTERM: clean shutdown
    text = log.read_text()
    assert "restored active task pick-place-v3" in text and "received SIGTERM, shutting down" in text
    assert "stopped serving robot r2" in text


def test_client_mode_through_a_router(lib, tmp_path):
    port = zconfig.free_port()
    router_ep = zconfig.tcp_endpoint(port)
    with zenoh.open(zconfig.build_config("router", listen=[router_ep])):
        proc = start_server(
            lib.store_dir,
            router_ep,
            "r3",
            "--mode",
            "client",
            "--connect",
            router_ep,
            "--task",
            TASKS[1],
            log=tmp_path / "r3.log",
        )
        try:
            conf = zconfig.build_config("client", connect=[router_ep])
            from policylib.serve.client import PolicyClient

            with PolicyClient("r3", conf) as c:
                assert c.wait_ready(timeout=60).active_task == TASKS[1]
                assert c.act(obs_batch(1)[0], task=TASKS[1]).adapter == lib.adapters[TASKS[1]]
        finally:
            assert stop_server(proc) == 0


def test_unknown_start_task_is_a_clear_error(lib, tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "policylib",
            "serve",
            "--store",
            str(lib.store_dir),
            "--robot",
            "r4",
            "--listen",
            zconfig.tcp_endpoint(zconfig.free_port()),
            "--task",
            "no-such-task-v3",
        ],
        cwd=REPO,
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1].startswith("error: unknown task 'no-such-task-v3'")


def test_build_config():
    conf = zconfig.build_config("peer", listen=["tcp/127.0.0.1:1"], connect=["tcp/127.0.0.1:2"])
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:1"]
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:2"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(zconfig.server_config().get_json("listen/endpoints")) == [zconfig.DEFAULT_ENDPOINT]
    assert json.loads(zconfig.client_config().get_json("connect/endpoints")) == [zconfig.DEFAULT_ENDPOINT]
    with pytest.raises(ValueError, match="unknown zenoh mode 'mesh'"):
        zconfig.build_config("mesh")


def test_free_ports_are_distinct_bindable_and_outside_the_ephemeral_range(monkeypatch):
    """Outgoing connections take their source ports from the ephemeral range, so a port handed out
    there could be taken before its server binds it."""
    import socket

    monkeypatch.delenv(zconfig.PORT_RANGE_ENV, raising=False)  # the default range
    floor = zconfig._ephemeral_floor()
    assert zconfig.free_port_range() == range(max(1024, floor - 12000), floor)
    ports = [zconfig.free_port() for _ in range(64)]
    assert len(set(ports)) == 64
    assert all(1024 <= p < floor for p in ports)
    for p in ports[:8]:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", p))


def test_free_ports_come_from_the_configured_range(monkeypatch):
    monkeypatch.setenv(zconfig.PORT_RANGE_ENV, "23000-23031")
    assert zconfig.free_port_range() == range(23000, 23032)
    ports = {zconfig.free_port() for _ in range(8)}
    assert len(ports) == 8 and all(23000 <= p <= 23031 for p in ports)
    for bad in ("23000", "23000-", "a-b", "900-2000", "30000-20000", "60000-70000", "1-2-3"):
        monkeypatch.setenv(zconfig.PORT_RANGE_ENV, bad)
        with pytest.raises(ConfigError, match=f"POLICYLIB_PORT_RANGE='{bad}' is not a port range LOW-HIGH"):
            zconfig.free_port()


def test_each_test_worker_draws_from_its_own_ports(monkeypatch):
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker is None:
        pytest.skip("not under pytest-xdist")
    own = zconfig.free_port_range()  # set by tests/conftest.py for this worker
    monkeypatch.delenv(zconfig.PORT_RANGE_ENV)
    whole, i = zconfig.free_port_range(), int(worker[2:])
    size = len(whole) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])
    assert own == range(whole.start + i * size, whole.start + (i + 1) * size)


def test_config_file_mode_is_kept_unless_overridden(tmp_path):
    f = tmp_path / "zenoh.json5"
    f.write_text(
        '{mode: "client", connect: {endpoints: ["tcp/10.0.0.9:7447"]}, scouting: {multicast: {enabled: true}}}'
    )
    conf = zconfig.client_config(config_file=f)  # no --mode: the file's mode
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/10.0.0.9:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False  # explicit endpoints only
    assert json.loads(zconfig.client_config(mode="peer", config_file=f).get_json("mode")) == "peer"
    assert json.loads(zconfig.server_config(config_file=f).get_json("mode")) == "client"
    assert json.loads(zconfig.build_config(None).get_json("mode")) == "peer"  # no file: peer


def test_demo_with_a_placeholder_library():
    port = str(zconfig.free_port())
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            "import typer; from policylib.cli.demo import demo_cmd; typer.run(demo_cmd)",
            "--placeholder",
            "--episodes-per-task",
            "1",
            "--max-steps",
            "40",
            "--tasks",
            "reach-v3,push-v3",
            "--port",
            port,
        ],
        cwd=REPO,
        env=subprocess_env(COLUMNS="200"),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-3000:]
    out = proc.stdout
    assert "PLACEHOLDER" in out and f"tcp/127.0.0.1:{port}" in out
    for task in ("reach-v3", "push-v3"):
        assert f"{task}: 0/1 successful episodes" in out
    assert "act p50 ms" in out and "act p99 ms" in out
