"""The fail-safe controller (:mod:`policylib.serve.controller`) against real servers.

Servers run in subprocesses (killed with SIGKILL, frozen with SIGSTOP, switched mid-episode,
reached through a Zenoh router that is killed and restarted) or in this process (a server
whose policy computes NaN; a rogue act queryable that answers with stale, non-finite and
late replies). The environment is :class:`FakeArm`, a deterministic stand-in with 39-float
observations (the Meta-World sim is not the point here). Assertions are on counts, states
and the executed actions, never on durations.
"""

from __future__ import annotations

import dataclasses
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import zenoh
from service_helpers import TASKS, _variant, build_library, client_for, offline_actions, start_server, stop_server

from adapters_store.names import digest_of
from policylib.errors import BadPolicyError, ConfigError, ServiceTimeout
from policylib.serve import protocol as P
from policylib.serve import zconfig
from policylib.serve.controller import HOLD, Controller, ControlLoop, FailSafe, State, Verdict
from policylib.spec import ACT_DIM, OBS_DIM

HZ = 20.0
K = 4
M = 3
#: a bound for waits on the server; never asserted on
WAIT = 60.0


class FakeArm:
    """A deterministic environment: observation ``t`` depends on the step count only.

    :param hook: called as ``hook(steps)`` after each step (a fault injected at a known step).
    :ivar applied: ``(obs, action)`` of every executed step.
    """

    def __init__(self, hook: Callable[[int], None] | None = None) -> None:
        self.hook = hook
        self.t = 0
        self.applied: list[tuple[np.ndarray, np.ndarray]] = []

    def _obs(self) -> np.ndarray:
        return np.sin(np.arange(OBS_DIM, dtype=np.float32) * 0.37 + self.t * 0.05).astype(np.float32)

    def reset(self):
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.applied.append((self._obs(), np.asarray(action, np.float32).copy()))
        self.t += 1
        if self.hook is not None:
            self.hook(self.t)
        return self._obs(), 0.0, False, False, {}

    def close(self) -> None:
        pass


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    return build_library(tmp_path_factory.mktemp("controller-lib"))


@pytest.fixture
def store_copy(lib, tmp_path) -> Path:
    dst = tmp_path / "store"
    shutil.copytree(lib.store_dir, dst)
    return dst


def _serve(store: Path, robot: str, tmp_path: Path, *args: str):
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    proc = start_server(store, endpoint, robot, *args, log=tmp_path / f"{robot}.log")
    return endpoint, proc


def _policy_rows(ep, env: FakeArm) -> tuple[np.ndarray, np.ndarray]:
    """Observations and actions of the executed policy (not fallback) actions."""
    src = [s for _, s, _ in ep.executed]
    assert len(src) == len(env.applied)
    rows = [i for i, s in enumerate(src) if s == "policy"]
    obs = np.stack([env.applied[i][0] for i in rows]) if rows else np.zeros((0, OBS_DIM), np.float32)
    act = np.stack([env.applied[i][1] for i in rows]) if rows else np.zeros((0, ACT_DIM), np.float32)
    return obs, act


def _assert_on_time(ep, loop: ControlLoop) -> None:
    ages = [a for _, s, a in ep.executed if s == "policy"]
    assert ages and max(ages) <= loop.deadline  # no executed action older than its deadline


def _events(client) -> tuple[list, object]:
    got: list = []
    return got, client.subscribe_events(got.append)


# --------------------------------------------------------------------------- the server dies or freezes


def test_killed_server_safe_stop_within_k_periods(lib, tmp_path):
    endpoint, proc = _serve(lib.store_dir, "k1", tmp_path, "--task", TASKS[0])
    try:
        with client_for(endpoint, "k1") as client:
            client.wait_ready(timeout=WAIT)
            events, _sub = _events(client)

            def kill_at_10(steps: int) -> None:
                if steps == 10:
                    proc.send_signal(signal.SIGKILL)
                    proc.wait(timeout=WAIT)

            env = FakeArm(kill_at_10)
            loop = ControlLoop(client, FailSafe(hz=HZ, miss_limit=K, resume_after=M, abort_after_s=0.5))
            ep = loop.run_episode(env, TASKS[0], max_steps=200)
            loop.close()
    finally:
        stop_server(proc)
    assert ep.aborted and loop.state is State.SAFE_STOP and ep.safe_stops == 1
    # ten policy actions, then exactly K fallbacks (hold), then nothing is executed
    assert [s for _, s, _ in ep.executed] == ["policy"] * 10 + ["fallback"] * K
    assert ep.steps == 10 + K and ep.fallbacks == K and ep.misses >= K
    assert all(np.array_equal(a, np.zeros(ACT_DIM, np.float32)) for _, a in env.applied[10:])
    _assert_on_time(ep, loop)
    obs, act = _policy_rows(ep, env)
    np.testing.assert_allclose(act, offline_actions(lib.store_dir, TASKS[0], obs), rtol=1e-5, atol=1e-6)
    stops = [e for e in events if e.event == "safe_stop"]
    assert len(stops) == 1 and stops[0].task == TASKS[0] and stops[0].model_extra["misses"] == K


def test_frozen_server_falls_back_then_recovers(lib, tmp_path):
    endpoint, proc = _serve(lib.store_dir, "k2", tmp_path, "--task", TASKS[0])
    timers: list[threading.Timer] = []
    try:
        with client_for(endpoint, "k2") as client:
            client.wait_ready(timeout=WAIT)
            events, _sub = _events(client)

            def freeze_at_10(steps: int) -> None:
                if steps == 10:
                    proc.send_signal(signal.SIGSTOP)
                    timers.append(threading.Timer(2.0, proc.send_signal, (signal.SIGCONT,)))
                    timers[-1].start()

            env = FakeArm(freeze_at_10)
            loop = ControlLoop(client, FailSafe(hz=HZ, miss_limit=K, resume_after=M))
            ep = loop.run_episode(env, TASKS[0], max_steps=40)
            loop.close()
    finally:
        for t in timers:
            t.join()
        proc.send_signal(signal.SIGCONT)
        stop_server(proc)
    sources = [s for _, s, _ in ep.executed]
    assert sources[:10] == ["policy"] * 10 and sources[10 : 10 + K] == ["fallback"] * K
    assert ep.safe_stops >= 1 and ep.safe_stop_s > 0 and loop.state is State.RUNNING
    assert ep.steps == 40 and sources[-1] == "policy" and sources.count("policy") >= 40 - 2 * K - 10
    _assert_on_time(ep, loop)
    obs, act = _policy_rows(ep, env)
    np.testing.assert_allclose(act, offline_actions(lib.store_dir, TASKS[0], obs), rtol=1e-5, atol=1e-6)
    kinds = [e.event for e in events if e.event in ("safe_stop", "resumed")]
    assert kinds[:2] == ["safe_stop", "resumed"]
    assert next(e for e in events if e.event == "resumed").model_extra["by"] == "replies"


# --------------------------------------------------------------------------- the policy changes mid-episode


def test_task_switch_mid_episode_never_applies_the_new_task(lib, tmp_path):
    endpoint, proc = _serve(lib.store_dir, "k3", tmp_path, "--task", TASKS[0])
    try:
        with client_for(endpoint, "k3") as client, client_for(endpoint, "k3") as supervisor:
            client.wait_ready(timeout=WAIT)
            supervisor.wait_ready(timeout=WAIT)  # its session knows the server before the hook needs it
            envs: dict[str, FakeArm] = {}

            def switch_at_10(steps: int) -> None:
                if steps == 10:
                    supervisor.select(TASKS[1])

            def make_env(task: str) -> FakeArm:
                envs[task] = FakeArm(switch_at_10 if task == TASKS[0] else None)
                return envs[task]

            with Controller(client, make_env, max_steps=30, failsafe=FailSafe(hz=HZ, miss_limit=K)) as ctl:
                first = ctl.episode()
                second = ctl.episode()
                assert ctl.interrupted == 1 and ctl.episodes == 1
    finally:
        stop_server(proc)
    assert first.task == TASKS[0] and first.interrupted and first.stale >= 1 and first.steps == 10
    obs, act = _policy_rows(first, envs[TASKS[0]])
    assert len(act) == 10
    np.testing.assert_allclose(act, offline_actions(lib.store_dir, TASKS[0], obs), rtol=1e-5, atol=1e-6)
    new = offline_actions(lib.store_dir, TASKS[1], obs)
    assert not np.isclose(act, new, rtol=1e-5, atol=1e-6).all(axis=1).any()  # none is the new task's
    assert second.task == TASKS[1] and not second.interrupted and second.adapter == lib.adapters[TASKS[1]]
    obs2, act2 = _policy_rows(second, envs[TASKS[1]])
    np.testing.assert_allclose(act2, offline_actions(lib.store_dir, TASKS[1], obs2), rtol=1e-5, atol=1e-6)


def test_new_adapter_of_the_same_task_mid_episode_is_refused(lib, store_copy, tmp_path):
    endpoint, proc = _serve(store_copy, "k4", tmp_path, "--task", TASKS[0])
    old = lib.adapters[TASKS[0]]
    variant = _variant(lib.bundles[TASKS[0]], TASKS[0], 2.0)
    try:
        with client_for(endpoint, "k4") as client, client_for(endpoint, "k4") as trainer:
            client.wait_ready(timeout=WAIT)
            trainer.wait_ready(timeout=WAIT)

            def push_and_select_at_10(steps: int) -> None:
                if steps == 10:
                    trainer.add_adapter(TASKS[0], variant)
                    assert trainer.select(TASKS[0]).adapter == digest_of(variant)

            env = FakeArm(push_and_select_at_10)
            loop = ControlLoop(client, FailSafe(hz=HZ, miss_limit=K))
            ep = loop.run_episode(env, TASKS[0], adapter=old, max_steps=30)
            loop.close()
    finally:
        stop_server(proc)
    # the server answers for the same task, but another adapter: the controller refuses it
    assert ep.interrupted and ep.stale == 1 and ep.steps == 10 and ep.adapter == old
    obs, act = _policy_rows(ep, env)
    np.testing.assert_allclose(act, offline_actions(store_copy, old, obs), rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------- bad replies


class RogueActServer:
    """An ``act`` queryable in this process that answers per ``script(seq)``.

    ``script`` returns ``"ok"``, ``"stale"`` (the previous seq), ``"nan"`` (a NaN action),
    ``"other"`` (another task) or ``"slow"`` (answers after ``delay`` seconds).
    """

    def __init__(self, session: zenoh.Session, robot: str, task: str, script, delay: float) -> None:
        self.keys = P.Keys(robot)
        self.script, self.delay = script, delay
        self.encode = P.ActReplyEncoder(task, "sha256:" + "ab" * 32)
        self.other = P.ActReplyEncoder("other-task-v3", "sha256:" + "ab" * 32)
        self.threads: list[threading.Thread] = []
        self.queryable = session.declare_queryable(self.keys.act, self._on_query)

    def _on_query(self, query) -> None:
        _obs, seq, _task = P.decode_act(query.payload.to_bytes())
        kind = self.script(seq)
        action = np.full(ACT_DIM, 0.5, np.float32)
        key = zenoh.KeyExpr(self.keys.act)
        if kind == "slow":

            def later(q=query) -> None:
                time.sleep(self.delay)
                with q:
                    q.reply(key, self.encode(action, seq))

            self.threads.append(threading.Thread(target=later))
            self.threads[-1].start()
            return
        if kind == "nan":
            action[1] = np.nan
        encode = self.other if kind == "other" else self.encode
        query.reply(key, encode(action, seq - 1 if kind == "stale" else seq))


def test_stale_nonfinite_and_late_replies_are_discarded_and_counted():
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    script = {1: "stale", 2: "nan", 3: "slow"}
    with zenoh.open(zconfig.build_config("peer", listen=[endpoint])) as rogue_session:
        rogue = RogueActServer(rogue_session, "k5", "reach-v3", lambda seq: script.get(seq % 4, "ok"), 0.3)
        with client_for(endpoint, "k5") as client:
            env = FakeArm()
            loop = ControlLoop(client, FailSafe(hz=HZ, miss_limit=K, resume_after=M))
            ep = loop.run_episode(env, "reach-v3", max_steps=24)
            loop.close()
        for t in rogue.threads:
            t.join()
    # every 4th request is good: 3 consecutive misses never reach K = 4
    assert ep.steps == 24 and ep.safe_stops == 0 and ep.acts == 24
    assert (ep.stale, ep.nonfinite, ep.late + ep.timeouts) == (6, 6, 6) and ep.misses == 18
    assert ep.fallbacks == 18 and [s for _, s, _ in ep.executed].count("policy") == 6
    for (_, src, _), (_obs, action) in zip(ep.executed, env.applied, strict=True):
        want = np.full(ACT_DIM, 0.5, np.float32) if src == "policy" else np.asarray(HOLD, np.float32)
        assert np.array_equal(action, want)
    _assert_on_time(ep, loop)


def test_a_reachable_server_that_does_not_answer_in_time_is_a_timeout():
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    with zenoh.open(zconfig.build_config("peer", listen=[endpoint])) as rogue_session:
        rogue = RogueActServer(rogue_session, "k10", "reach-v3", lambda seq: "slow", 0.5)
        with client_for(endpoint, "k10", timeout=0.1) as client:  # zenoh answers the query with its own "Timeout"
            with pytest.raises(ServiceTimeout, match="no reply on policylib/k10/act within 0.1 s"):
                client.act(np.zeros(OBS_DIM, np.float32), seq=1)
        for t in rogue.threads:
            t.join()


def test_another_task_in_the_reply_interrupts_the_episode():
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    with zenoh.open(zconfig.build_config("peer", listen=[endpoint])) as rogue_session:
        RogueActServer(rogue_session, "k6", "reach-v3", lambda seq: "other" if seq == 5 else "ok", 0.0)
        with client_for(endpoint, "k6") as client:
            env = FakeArm()
            loop = ControlLoop(client, FailSafe(hz=HZ))
            ep = loop.run_episode(env, "reach-v3", max_steps=20)
            loop.close()
    assert ep.interrupted and ep.steps == 4 and ep.stale == 1 and len(env.applied) == 4


def test_bad_policy_is_never_sent_and_the_controller_stops(lib, store_copy):
    from policylib.serve.actor import Actor
    from policylib.serve.server import PolicyServer

    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    config = zconfig.server_config(listen=[endpoint])
    with PolicyServer(store_copy, robot="k7", config=config, task=TASKS[0]) as server:
        rt = server.service("k7").runtime
        assert rt.settle(30)  # the fold thread has swapped in its folded copy
        p = rt.active
        entry, norm = rt.fleet.preload(TASKS[0]), rt.fleet.preload(TASKS[0]).meta["obs_norm"]
        # normalization statistics that no validated adapter can have: every action is NaN
        nan_mean = entry.mean * np.float32(np.nan)
        args = (nan_mean, entry.var, norm["clip"], norm["epsilon"], rt.fleet.low, rt.fleet.high)
        rt.apply_fold(
            {p.digest: dataclasses.replace(p, actor=Actor(rt.fleet.base_actor, *args, lowrank=entry.lowrank))}
        )
        with pytest.raises(BadPolicyError, match="non-finite action"):
            rt.act(np.zeros(OBS_DIM, np.float32))
        _bad_policy_over_the_wire(endpoint)


def _bad_policy_over_the_wire(endpoint: str) -> None:
    with client_for(endpoint, "k7") as client:
        client.wait_ready(timeout=WAIT)
        events, _sub = _events(client)
        with pytest.raises(P.RemoteBadPolicy, match="bad_policy: .*non-finite action"):
            client.act(np.zeros(OBS_DIM, np.float32), task=TASKS[0])
        env = FakeArm()
        loop = ControlLoop(client, FailSafe(hz=HZ, miss_limit=K, abort_after_s=0.3))
        ep = loop.run_episode(env, TASKS[0], max_steps=50)
        loop.close()
        deadline = time.monotonic() + WAIT
        while sum(e.event == "error" for e in events) < 1 + K and time.monotonic() < deadline:
            time.sleep(0.05)
    assert ep.aborted and ep.safe_stops == 1 and ep.nonfinite >= K and ep.fallbacks == K and ep.steps == K
    assert all(np.array_equal(a, np.zeros(ACT_DIM, np.float32)) for _, a in env.applied)
    errors = [e for e in events if e.event == "error"]
    assert errors and all(e.model_extra["code"] == "bad_policy" and e.model_extra["endpoint"] == "act" for e in errors)
    assert any(e.event == "safe_stop" and e.model_extra["reason"] == "nonfinite" for e in events)


# --------------------------------------------------------------------------- operator reset, settings


def test_operator_reset_mode_waits_for_the_reset(lib, tmp_path):
    endpoint, proc = _serve(lib.store_dir, "k8", tmp_path, "--task", TASKS[0])
    try:
        with client_for(endpoint, "k8") as client:
            client.wait_ready(timeout=WAIT)
            loop = ControlLoop(client, FailSafe(hz=HZ, miss_limit=K, reset="operator"))
            resets: list[int] = []

            def freeze_at_5(steps: int) -> None:
                if steps == 5:  # the server stops answering for a moment
                    proc.send_signal(signal.SIGSTOP)
                    threading.Timer(0.5, proc.send_signal, (signal.SIGCONT,)).start()

            env = FakeArm(freeze_at_5)

            def operator_resets() -> None:  # once the loop is stopped, and long after the server answers again
                end = time.monotonic() + WAIT
                while loop.state is not State.SAFE_STOP and time.monotonic() < end:
                    time.sleep(0.01)
                time.sleep(1.5)
                resets.append(len(env.applied))
                loop.reset()

            operator = threading.Thread(target=operator_resets)
            operator.start()
            ep = loop.run_episode(env, TASKS[0], max_steps=20)
            operator.join()
            loop.close()
    finally:
        proc.send_signal(signal.SIGCONT)
        stop_server(proc)
    sources = [s for _, s, _ in ep.executed]
    assert sources[:5] == ["policy"] * 5 and sources[5 : 5 + K] == ["fallback"] * K
    assert resets == [5 + K]  # nothing executed in SAFE_STOP, although the server answered again
    assert ep.steps == 20 and loop.state is State.RUNNING and sources[-1] == "policy"
    assert ep.acts == ep.steps  # operator mode sends no probes


def test_failsafe_settings_are_checked():
    assert FailSafe(hz=50).deadline == pytest.approx(0.02) and FailSafe().deadline == 0.1
    assert FailSafe(hz=50, deadline_s=0.005).deadline == 0.005
    for bad, match in (
        (dict(hz=0), "hz must be a positive number"),
        (dict(hz=50, deadline_s=0.03), "must fit in one period"),
        (dict(miss_limit=0), "must be >= 1"),
        (dict(reset="later"), "reset must be one of auto, operator"),
        (dict(fallback=(0.0, 1.0)), "must be 4 finite numbers"),
        (dict(fallback=(0.0, 0.0, np.nan, 0.0)), "must be 4 finite numbers"),
        (dict(abort_after_s=0), "abort_after_s must be > 0"),
    ):
        with pytest.raises(ConfigError, match=match):
            FailSafe(**bad)
    assert np.allclose(FailSafe(fallback=lambda obs: obs[:4] * 0 + 0.1).fallback_action(np.ones(39)), [0.1] * 4)
    with pytest.raises(ConfigError, match="finite values"):
        FailSafe(fallback=lambda obs: [np.inf] * 4).fallback_action(np.ones(39))
    assert Verdict.OK.value == "ok" and State.SAFE_STOP.value == "safe_stop"


# --------------------------------------------------------------------------- client mode through a router

_ROUTER = """
import sys, time, zenoh
from policylib.serve import zconfig
s = zenoh.open(zconfig.build_config("router", listen=[sys.argv[1]]))
print("ready", flush=True)
while True:
    time.sleep(3600)
"""


def _router(endpoint: str) -> subprocess.Popen:
    from service_helpers import REPO, subprocess_env

    proc = subprocess.Popen(
        [sys.executable, "-c", _ROUTER, endpoint], cwd=REPO, env=subprocess_env(), stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "ready"
    return proc


def test_acts_resume_after_the_router_returns(lib, tmp_path):
    router_ep = zconfig.tcp_endpoint(zconfig.free_port())
    routers = [_router(router_ep)]
    proc = start_server(
        lib.store_dir, router_ep, "k9", "--mode", "client", "--connect", router_ep, "--task", TASKS[1],
        log=tmp_path / "k9.log",
    )  # fmt: skip
    restarted = threading.Event()
    try:
        conf = zconfig.build_config("client", connect=[router_ep])
        from policylib.serve.client import PolicyClient

        with PolicyClient("k9", conf) as client:
            client.wait_ready(timeout=WAIT)

            def restart() -> None:
                time.sleep(1.0)
                routers.append(_router(router_ep))
                restarted.set()

            def kill_router_at_10(steps: int) -> None:
                if steps == 10:
                    routers[0].send_signal(signal.SIGKILL)
                    routers[0].wait(timeout=WAIT)
                    threading.Thread(target=restart, daemon=True).start()

            env = FakeArm(kill_router_at_10)
            loop = ControlLoop(client, FailSafe(hz=HZ, miss_limit=K, resume_after=M, abort_after_s=WAIT))
            ep = loop.run_episode(env, TASKS[1], max_steps=30)
            loop.close()
    finally:
        stop_server(proc)
        for r in routers:
            stop_server(r)
    assert restarted.is_set() and not ep.aborted
    sources = [s for _, s, _ in ep.executed]
    assert sources[:10] == ["policy"] * 10 and "fallback" in sources[10:]
    assert ep.steps == 30 and sources[-1] == "policy" and loop.state is State.RUNNING
    _assert_on_time(ep, loop)
    obs, act = _policy_rows(ep, env)
    np.testing.assert_allclose(act, offline_actions(lib.store_dir, TASKS[1], obs), rtol=1e-5, atol=1e-6)
