"""Both task families from one store: a Meta-World robot and a Pendulum robot, one base each.

Two ``policylib serve`` processes share one store holding the shipped Meta-World library and
the Pendulum example library; each serves one base (``--base``). The Pendulum robot is driven
through the supervisor and the fail-safe controller, and its actions are checked against SB3's
own ``predict``; the Meta-World robot keeps serving its 39-in, 4-out policy beside it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from service_helpers import client_for, start_server, stop_server

from adapters_store import Store
from policylib.library import LIBRARY_DIR, read_listing
from policylib.library.seed import read_object, seed_store
from policylib.serve import protocol as P
from policylib.serve import zconfig

REPO = Path(__file__).resolve().parents[1]
PENDULUM = REPO / "examples" / "pendulum" / "library"
PEND = json.loads((PENDULUM / "library.json").read_text())
MW = read_listing(LIBRARY_DIR)


@pytest.fixture(scope="module")
def store_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("two-families") / "store"
    store = Store(root)
    seed_store(store)  # Meta-World's shipped library
    store.put(read_object(PEND["base"]["digest"], PENDULUM), kind="base")
    for task, entry in PEND["tasks"].items():
        store.add_adapter(read_object(entry["adapter"], PENDULUM), task)
    return root


@pytest.fixture(scope="module")
def robots(store_dir, tmp_path_factory):
    logs = tmp_path_factory.mktemp("logs")
    mw_task, pend_task = sorted(MW["tasks"])[0], "pendulum-g12"
    servers = {}
    for robot, base, task in (("p31mw", MW["base"]["digest"], mw_task), ("p31pend", PEND["base"]["digest"], pend_task)):
        endpoint = zconfig.tcp_endpoint(zconfig.free_port())
        proc = start_server(store_dir, endpoint, robot, "--base", base, "--task", task, log=logs / f"{robot}.log")
        servers[robot] = (endpoint, proc)
    try:
        clients = {}
        for robot, (endpoint, _) in servers.items():
            clients[robot] = client_for(endpoint, robot, timeout=20.0)
            clients[robot].wait_ready(timeout=90)
        yield {"clients": clients, "endpoints": {r: e for r, (e, _) in servers.items()}, "mw_task": mw_task}
        for c in clients.values():
            c.close()
    finally:
        for _, proc in servers.values():
            stop_server(proc)


def _sb3_actions(task: str, obs: np.ndarray) -> np.ndarray:
    """SB3's deterministic ``predict`` of the Pendulum base with the task's adapter merged in."""
    from policylib.files.artifacts import build_policy, load_adapter, load_base

    base = load_base(read_object(PEND["base"]["digest"], PENDULUM))
    adapter = load_adapter(read_object(PEND["tasks"][task]["adapter"], PENDULUM), base)
    policy = build_policy(base, adapter)
    return np.stack([policy.predict(adapter.obs_norm.normalize(o), deterministic=True)[0] for o in obs])


def test_one_store_serves_both_families(robots):
    mw, pend = robots["clients"]["p31mw"], robots["clients"]["p31pend"]
    s_mw, s_pend = mw.status(), pend.status()
    assert (s_mw.family, s_mw.obs_dim, s_mw.act_dim) == ("metaworld-v3", 39, 4)
    assert (s_pend.family, s_pend.obs_dim, s_pend.act_dim) == ("pendulum-gravity", 3, 1)
    assert s_pend.action_low == [-2.0] and s_pend.action_high == [2.0] and s_pend.base == PEND["base"]["digest"]
    a = mw.act(np.zeros(39, np.float32), task=robots["mw_task"])
    assert a.action.shape == (4,) and a.task == robots["mw_task"]
    assert pend.select("pendulum-g12").task == "pendulum-g12"  # another test of the module selects others
    obs = np.random.default_rng(0).uniform([-1, -1, -8], [1, 1, 8], (20, 3)).astype(np.float32)
    got = np.stack([pend.act(o, task="pendulum-g12").action for o in obs])
    np.testing.assert_allclose(got, _sb3_actions("pendulum-g12", obs), rtol=1e-5, atol=1e-5)
    with pytest.raises(P.RemoteBadObs, match="observation must have 3 values"):
        pend.act(np.zeros(39, np.float32))
    with pytest.raises(P.RemoteBadObs, match="observation must have 39 values"):
        mw.act(np.zeros(3, np.float32))
    with pytest.raises(P.RemoteIncompatibleAdapter):  # a Meta-World adapter on the Pendulum base
        pend.select(robots["mw_task"])
    assert pend.status().active_task == "pendulum-g12"  # the failed select changed nothing


def test_supervisor_and_failsafe_controller_drive_the_pendulum_robot(robots):
    import gymnasium as gym

    from policylib.serve.controller import Controller, FailSafe
    from supervisor.api import Supervisor

    endpoint = robots["endpoints"]["p31pend"]
    with Supervisor("p31pend", zconfig.client_config([endpoint]), timeout=20.0) as sup:
        ack = sup.select("pendulum-g6")
    assert ack.task == "pendulum-g6" and ack.adapter == PEND["tasks"]["pendulum-g6"]["adapter"]
    client = robots["clients"]["p31pend"]
    fs = FailSafe(deadline_s=2.0)
    rule = PEND["success"]["success_return"]
    envs = {t: e["env"] for t, e in PEND["tasks"].items()}

    def make_env(task):
        env = gym.make(envs[task]["id"], **envs[task]["kwargs"])
        env.reset(seed=7)
        return env

    with Controller(client, make_env, task="pendulum-g6", failsafe=fs, success_return=rule) as ctl:
        eps = [ctl.episode() for _ in range(3)]
    assert all(ep is not None and ep.steps == 200 and ep.misses == 0 for ep in eps)
    assert all(ep.adapter == ack.adapter for ep in eps)
    assert ctl.loop.hold.tolist() == [0.0]  # the hold of the base's action space [-2, 2]
    assert fs.fallback_action(np.zeros(3), ctl.loop.hold).shape == (1,)
    returns = [ep.episode_return for ep in eps]
    assert [ep.success for ep in eps] == [r >= rule for r in returns]
    assert np.mean(returns) > -600, returns  # the g=6 adapter swings the pendulum up (base alone: about -500)
