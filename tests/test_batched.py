"""Batched acts: the batched pass in process, and a server of several robots under load (real processes).

The server test runs act workers in their own processes (one per robot, back to back, so that
acts of several robots wait together and are computed in batched passes) while the test
process storms one robot with selects: every reply's action must equal the offline action of
the adapter it names, the other robots' replies must all name their own task, and the server
must have answered acts in batched passes (its log says how many).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time

import numpy as np
import pytest
from service_helpers import REPO, TASKS, build_library, client_for, offline_actions, start_server, stop_server
from service_helpers import subprocess_env as env

from adapters_store import Store
from policylib.serve import protocol as P
from policylib.serve import zconfig
from policylib.serve.batch import act_batch
from policylib.serve.batched import BatchedActs, _Robot
from policylib.serve.fleet import Fleet
from policylib.serve.inbox import Inbox
from policylib.serve.server import PolicyServer

ROBOTS = ("b0", "b1", "b2", "b3")


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    return build_library(tmp_path_factory.mktemp("batched-lib"))


def _actors(lib):
    """Per task: the unmerged and the folded actor, and the adapter digest."""
    fleet = Fleet(Store(lib.store_dir))
    out = {}
    for t in TASKS:
        d = lib.adapters[t]
        out[t] = (fleet.build(t, d, merge=False).actor, fleet.build(t, d, merge=True).actor, d)
    return out


def test_act_batch_equals_each_actor_alone(lib):
    actors = _actors(lib)
    rng = np.random.default_rng(3)
    n = 23
    obs = rng.normal(0.0, 1.0, (n, 39)).astype(np.float32)
    obs[7, 5] = np.nan  # one bad row: only its own action is non-finite
    rows = [(TASKS[i % 3], i % 4 == 0) for i in range(n)]  # three adapters, unmerged and folded mixed
    keys = [actors[t][2] for t, _ in rows]
    acts = [actors[t][1] if folded else actors[t][0] for t, folded in rows]
    got = act_batch(keys, acts, obs)
    assert got.shape == (n, 4) and got.dtype == np.float32
    finite = np.isfinite(got).all(axis=1)
    assert not finite[7] and finite.sum() == n - 1
    want = np.stack([a(o) for a, o in zip(acts, obs, strict=True)])
    np.testing.assert_allclose(got[finite], want[finite], rtol=1e-5, atol=1e-6)
    # a row's action depends on its own adapter: another task's actor gives another action
    other = np.stack([actors[TASKS[(i + 1) % 3]][0](o) for i, o in enumerate(obs)])
    assert (~np.isclose(got[finite], other[finite], rtol=1e-5, atol=1e-6).all(axis=1)).all()
    one = act_batch(keys[:1], acts[:1], obs[:1])
    np.testing.assert_allclose(one[0], want[0], rtol=1e-5, atol=1e-6)


def test_act_batch_errors(lib):
    actors = _actors(lib)
    a, _, d = actors[TASKS[0]]
    obs = np.zeros((2, 39), np.float32)
    with pytest.raises(ValueError, match="one key and one actor per observation row"):
        act_batch([d], [a, a], obs)
    with pytest.raises(ValueError, match="one key and one actor per observation row"):
        act_batch([d, d], [a, a], obs[0])
    with pytest.raises(ValueError, match=r"observations of 38 values for actors that take \[39\]"):
        act_batch([d, d], [a, a], np.zeros((2, 38), np.float32))
    assert act_batch([], [], np.zeros((0, 39), np.float32)).shape == (0, 0)


def _workers(endpoint: str, tmp_path) -> list[tuple[subprocess.Popen, object]]:
    workers = []
    for i, r in enumerate(ROBOTS):
        out = tmp_path / f"acts-{r}.npz"
        cmd = [sys.executable, "tests/service_helpers.py", "act-worker", "--endpoint", endpoint, "--robot", r]
        cmd += ["--out", str(out), "--seed", str(i)]
        p = subprocess.Popen(cmd, cwd=REPO, env=env(), stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        workers.append((p, out))
    return workers


@pytest.mark.slow
def test_batched_server_under_load_keeps_each_robots_policy(lib, tmp_path):
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    robots_file = tmp_path / "robots.yaml"
    robots_file.write_text("".join(f"- {r}\n" for r in ROBOTS[1:]))  # and --robot b0
    log = tmp_path / "server.log"
    proc = start_server(lib.store_dir, endpoint, ROBOTS[0], "--robots", str(robots_file), log=log)
    try:
        clients = {r: client_for(endpoint, r) for r in ROBOTS}
        for c in clients.values():
            c.wait_ready(timeout=60)
        tasks = {r: TASKS[i % 3] for i, r in enumerate(ROBOTS)}
        for r, c in clients.items():
            c.select(tasks[r])
        workers = _workers(endpoint, tmp_path)
        try:
            for p, _ in workers:
                assert p.stdout.readline().strip() == "ready"
            for p, _ in workers:
                p.stdin.write("go\n")
                p.stdin.flush()
            storm = clients[ROBOTS[0]]
            for k in range(80):  # the storm: robot b0 switches between two tasks while every robot acts
                storm.select(TASKS[k % 2])
        finally:
            for p, _ in workers:
                if p.poll() is None:
                    p.stdin.write("stop\n")
                    p.stdin.close()
            summaries = [json.loads(p.stdout.readline()) for p, _ in workers]
            for p, _ in workers:
                p.wait(timeout=60)
        for c in clients.values():
            c.close()
    finally:
        stop_server(proc)
    assert all(s["n_errors"] == 0 and s["acts"] > 0 for s in summaries), summaries
    seen_b0 = set()
    for r, (_, out) in zip(ROBOTS, workers, strict=True):
        data = np.load(out)
        if r != ROBOTS[0]:  # the storm never reached the other robots
            assert (data["task"] == tasks[r]).all() and (data["adapter"] == lib.adapters[tasks[r]]).all()
        for task in TASKS:
            rows = data["adapter"] == lib.adapters[task]
            if not rows.any():
                continue
            seen_b0 |= {task} if r == ROBOTS[0] else set()
            assert (data["task"][rows] == task).all()
            want = offline_actions(lib.store_dir, task, data["obs"][rows])
            np.testing.assert_allclose(data["action"][rows], want, rtol=1e-5, atol=1e-6)
    assert seen_b0 == set(TASKS[:2])  # both of the storm's tasks served b0 while it switched
    m = re.search(r"answered (\d+) acts in (\d+) batched passes", log.read_text())
    assert m is not None and int(m.group(2)) > 0 and int(m.group(1)) >= 2 * int(m.group(2)), m


# --------------------------------------------------------------------------- queues, real sessions in process


def _result(handler):
    """The action of a query's first reply, or the error it replied (raised)."""
    reply = handler.recv()
    if reply.ok is not None:
        return P.decode_act_reply(reply.ok.payload.to_bytes())
    raise P.decode_error(reply.err.payload.to_bytes())


@pytest.fixture
def sessions():
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    with zconfig.open_session(zconfig.server_config(listen=[endpoint])) as srv:
        with zconfig.open_session(zconfig.client_config([endpoint])) as cli:
            yield srv, cli


def _queries(srv, cli, key: str, payloads: list[bytes]) -> tuple[list, list]:
    """Send ``payloads`` to ``key`` and take the real queries the server side receives, in order."""
    inbox = Inbox(len(payloads), lambda q: None)
    qa = srv.declare_queryable(key, inbox.handler())
    time.sleep(1.0)  # the declaration reaches the client session
    handlers = [cli.get(key, payload=p, timeout=10.0) for p in payloads]
    queries = [inbox.recv() for _ in payloads]
    return handlers, queries + [qa]


def test_inbox_refuses_beyond_its_capacity_and_ends(sessions):
    srv, cli = sessions
    refused = []

    def refuse(q):
        refused.append(q)
        q.reply_err(P.encode_error("bad_request", "the inbox is full"))

    inbox = Inbox(1, refuse)
    qa = srv.declare_queryable("p28/inbox", inbox.handler())
    time.sleep(1.0)
    handlers = [cli.get("p28/inbox", payload=b"x", timeout=10.0) for _ in range(3)]
    for h in handlers[1:]:
        with pytest.raises(P.RemoteBadRequest, match="the inbox is full"):
            _result(h)
    assert len(refused) == 2
    first = inbox.recv()
    first.reply("p28/inbox", b"ok")
    first.drop()
    assert handlers[0].recv().ok.payload.to_bytes() == b"ok"
    inbox.close()
    assert inbox.recv() is None and inbox.recv() is None
    del qa


def test_a_flooding_robot_is_refused_beyond_its_queue_and_served_in_order(lib, sessions):
    srv, cli = sessions
    server = PolicyServer(lib.store_dir, robots=["q0", "q1"])  # not started: its services and runtimes only
    svc = server.service("q0")
    svc.runtime.select(TASKS[1], must_persist=False)
    obs = np.random.default_rng(5).normal(0.0, 1.0, (5, 39)).astype(np.float32)
    handlers, queries = _queries(srv, cli, "policylib/q0/act", [P.encode_act(o, seq=i) for i, o in enumerate(obs)])
    acts = BatchedActs(queue_size=2)
    robot = _Robot(svc)
    for q in queries[:5]:
        acts._inbox.put((robot, q))
    answered = []
    while len(answered) < 3:
        batch = acts._take()
        assert len(batch) == 1  # one robot: one act per pass
        acts._answer(batch)
        batch[0][1].drop()
        answered.append(batch[0][1])
    for h in handlers[3:]:  # the newest two, beyond the two waiting behind the first
        with pytest.raises(P.RemoteBadRequest, match="has more than 2 acts waiting"):
            _result(h)
    got = [_result(h) for h in handlers[:3]]
    assert [g.seq for g in got] == [0, 1, 2] and all(g.task == TASKS[1] for g in got)
    want = offline_actions(lib.store_dir, TASKS[1], obs[:3])
    np.testing.assert_allclose(np.stack([g.action for g in got]), want, rtol=1e-5, atol=1e-6)
    assert svc.served[P.ACT] == 3 and svc.errors[P.ACT] == 2
    server.fleet.close()
