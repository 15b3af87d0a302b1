"""The robot side of ``policylib bench network``: a fail-safe controller that logs every period.

It runs in its own process (in the lab, inside the robot's network namespace)::

    python -m benchmarks.network_driver --connect tcp/10.20.0.1:7447 --robot r0 \
        --task reach-v3 --hz 50 --out ticks.json

It opens a client-mode session to the router given, waits for the robot's server, prints
``ready`` and runs :class:`~policylib.serve.controller.ControlLoop` episodes back to back on a
real Meta-World environment until SIGTERM (or ``--seconds``). Then it writes one JSON
document: every period's verdict, round trip and state with its ``time.monotonic()`` time
(the clock every process of the machine shares, so the orchestrator can place its faults on
the same axis), the ``safe_stop``/``resumed`` events with their times, and every executed
action with its source, its age at execution and whether it was finite (audited here, after
the loop's own checks).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["AuditedEnv", "EventTap", "main"]

#: seconds of warm-up before ``ready``
WARMUP_S = 2.0


class EventTap:
    """The client as the loop sees it, with the events it publishes timed and kept.

    :param client: a :class:`~policylib.serve.client.PolicyClient`.
    """

    def __init__(self, client: Any) -> None:
        self._client = client
        self.session, self.robot, self.spin_s = client.session, client.robot, client.spin_s
        self.events: list[tuple[float, str]] = []

    def publish_event(self, event: str, **fields: Any) -> None:
        t = time.monotonic()
        self.events.append((t, event))
        print(f"{event} {t:.6f}", flush=True)  # the orchestrator waits for these lines
        self._client.publish_event(event, **fields)


class AuditedEnv:
    """An environment that records each executed action: its time and whether it was finite."""

    def __init__(self, env: Any) -> None:
        self.env = env
        self.steps: list[tuple[float, bool]] = []

    def reset(self):
        return self.env.reset()

    def step(self, action):
        a = np.asarray(action)
        self.steps.append((time.monotonic(), bool(np.isfinite(a).all()) and a.shape == (4,)))
        return self.env.step(a)

    def close(self) -> None:
        self.env.close()


def _warm_up(client: Any, env: Any, hz: float, seconds: float = WARMUP_S) -> None:
    """Act and step for ``seconds`` at ``hz`` outside the loop (errors ignored), so the
    simulator, the act querier and the routes are warm before anything is measured."""
    from policylib.errors import ServiceError

    obs, _ = env.reset()
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        t = time.monotonic()
        try:
            client.act(obs)
        except ServiceError:
            pass
        obs, *_ = env.step(np.zeros(4, np.float32))
        time.sleep(max(0.0, 1.0 / hz - (time.monotonic() - t)))


def _args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m benchmarks.network_driver")
    p.add_argument("--connect", required=True, help="the router's endpoint")
    p.add_argument("--robot", required=True)
    p.add_argument("--task", required=True)
    p.add_argument("--hz", type=float, default=50.0)
    p.add_argument("--miss-limit", type=int, default=5)
    p.add_argument("--resume-after", type=int, default=10)
    p.add_argument("--seconds", type=float, default=3600.0)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--zenoh-config", type=Path, default=None)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Run the controller (see the module doc); return the exit status."""
    a = _args(argv)
    from policylib.serve import zconfig
    from policylib.serve.client import PolicyClient
    from policylib.serve.controller import ControlLoop, FailSafe
    from policylib.serve.hostqos import CONTROLLER_SPIN_US
    from policylib.train.envs import make_env

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    timer = threading.Timer(a.seconds, stop.set)
    timer.daemon = True
    timer.start()
    env = AuditedEnv(make_env(a.task, 0, evaluation=True))
    ticks: list[tuple[float, str, float | None, str]] = []

    def on_tick(verdict, rtt, state) -> None:
        ticks.append((time.monotonic(), verdict.value, None if rtt is None else round(rtt * 1e3, 3), state.value))

    conf = zconfig.build_config("client", connect=[a.connect], config_file=a.zenoh_config)
    with PolicyClient(a.robot, conf, timeout=5.0, spin_us=CONTROLLER_SPIN_US) as client:
        client.wait_ready(timeout=60)
        tap = EventTap(client)
        fs = FailSafe(hz=a.hz, miss_limit=a.miss_limit, resume_after=a.resume_after)
        with PolicyClient(a.robot, session=client.session, timeout=fs.deadline) as warm:
            _warm_up(warm, env, a.hz)
        loop = ControlLoop(tap, fs, on_tick=on_tick)
        ticks.clear()
        tap.events.clear()
        env.steps.clear()
        print("ready", flush=True)
        executed: list[tuple[int, str, float]] = []
        episodes = []
        try:
            while not stop.is_set():
                ep = loop.run_episode(env, a.task, stop=stop)
                executed += [(s, src, round(age * 1e3, 3)) for s, src, age in ep.executed]
                episodes.append(ep.counters())
        finally:
            loop.close()
    env.close()
    doc = {
        "deadline_ms": fs.deadline * 1e3,
        "ticks": ticks,
        "events": tap.events,
        "executed": executed,
        "steps": env.steps,
        "episodes": episodes,
    }
    a.out.write_text(json.dumps(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
