"""Real links, real faults, over the deployment's transport: mutual TLS and the router's ACL.

The rig of ``tests/test_netfaults.py`` (a router, the policy server, the robot's controller
behind the lab's fault proxy, an operator's host, each in a network namespace of its own),
with the PKI of ``policylib secure init``: every process holds the certificate of its role
(``r0-server``, ``r0-controller``, ``supervisor``, ``operator``) and the router enforces the
fleet's ACL. The controller runs at 50 Hz on a real Meta-World environment through a clean
link, a stalling one, a partition longer than the lease (a fresh TLS link after the heal) and
a router killed and restarted, on one controller process. The supervisor's ``until: success``
step runs across a partition of the robot while its episode reports are replayed after the
heal. Assertions hold by construction; times are logged as figures. Needs root and iproute2
(skipped with the reason otherwise).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import subprocess
import sys
import threading
import time

import pytest
from conftest import REPO
from netfault_helpers import (
    OTHER,
    WAIT,
    assert_by_construction,
    eventually,
    push_cut_then_retried,
    select,
    select_across_a_router_restart,
    select_during_a_partition,
    to_router,
)
from netlab import require_lab

from benchmarks.common import repo_env
from benchmarks.network import ROBOT, TASK, NetworkRig, conditions
from policylib.exitcodes import EXIT_FAILURE

logger = logging.getLogger(__name__)
SHORT = {c.name: c for c in conditions(short=True)}
#: the controller's run: each condition a few seconds, the partition longer than the 3 s lease
RUN = [
    dataclasses.replace(SHORT["clean"], seconds=2.0),
    dataclasses.replace(SHORT["loss"], seconds=3.0),
    dataclasses.replace(SHORT["partition"], what="link down 4 s, then up", fault_s=4.0),
    SHORT["router"],
]


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    require_lab()
    with NetworkRig(tmp_path_factory.mktemp("netfaults-tls"), tls=True) as r:
        yield r


# --------------------------------------------------------------------------- the controller


def test_over_tls_the_controller_executes_nothing_late_and_recovers(rig):
    assert select(rig, TASK).returncode == 0  # the task the controller runs
    rows = rig.run_sequence(RUN)
    for r in rows:
        logger.warning("network over TLS %s: %s", r["condition"], json.dumps(r))  # the figures, for the log
    assert [r["condition"] for r in rows] == [c.name for c in RUN]
    assert_by_construction(rows[0])  # each row's audit is the whole run's
    for r in rows:
        if r["condition"] in ("partition", "router"):  # seconds without a reply: K misses in a row
            assert r["safe_stops"] >= 1 and r["to_resume_ms"] is not None, r  # ... and back without a restart
    assert rows[0]["ok"] > 0, rows[0]  # the clean link over TLS answers


@pytest.mark.slow
@pytest.mark.parametrize("cond", conditions(short=False), ids=lambda c: c.name)
def test_over_tls_the_long_matrix(rig, cond):
    assert select(rig, TASK).returncode == 0
    r = rig.run(cond)
    logger.warning("network over TLS %s: %s", cond.name, json.dumps(r))
    assert_by_construction(r)


# --------------------------------------------------------------------------- select and robots, push


@pytest.mark.slow
def test_over_tls_a_partition_times_a_select_out_keeps_the_last_ack_and_drops_the_robot_until_the_heal(rig):
    select_during_a_partition(rig, robots=True)


@pytest.mark.slow
def test_over_tls_a_select_while_the_router_is_down_times_out_and_status_keeps_the_last_ack(rig):
    select_across_a_router_restart(rig)


@pytest.mark.slow
def test_over_tls_a_push_cut_mid_transfer_stores_nothing_and_a_retry_adds_one_history_line(rig, tmp_path):
    push_cut_then_retried(rig, tmp_path)


# --------------------------------------------------------------------------- the supervisor's until: success

#: The robot's side of the plan test: episode reports on ``events/controller`` with the
#: controller's certificate, every 0.2 s, numbered, for the task it is told; on stdin ``task T``,
#: ``success`` (the next report succeeds), ``replay`` (every report sent so far again, byte for
#: byte, as a controller that re-sends after a reconnect would) and ``active`` (the robot's
#: active task, by ``status``); each answered with a line.
REPORTER = """
import secrets, sys, threading, time
from policylib.serve import protocol, zconfig
from policylib.serve.client import PolicyClient
connect, config, robot, task = sys.argv[1:5]
session = zconfig.open_session(zconfig.build_config("client", connect=[connect], config_file=config))
client = PolicyClient(robot, session=session, timeout=2.0)
pub = session.declare_publisher(protocol.Keys(robot).controller_events)
run, state, sent, lock = secrets.token_hex(6), {"task": task, "success": False, "n": 0}, [], threading.Lock()

def commands():
    for line in sys.stdin:
        cmd, *arg = line.split()
        if cmd == "active":
            try:
                print("active", client.status().active_task, flush=True)
            except Exception as e:
                print("active -", type(e).__name__, flush=True)
            continue
        with lock:
            if cmd == "task":
                state["task"] = arg[0]
            elif cmd == "success":
                state["success"] = True
            elif cmd == "replay":
                for p in sent:
                    pub.put(p)
            print("done", cmd, state["n"], flush=True)

threading.Thread(target=commands, daemon=True).start()
print("ready", run, flush=True)
while True:
    with lock:
        state["n"] += 1
        p = protocol.encode_event("episode", robot=robot, task=state["task"], success=state["success"],
                                  episode=state["n"], run=run)
        state["success"] = False
        sent.append(p)
        pub.put(p)
    time.sleep(0.2)
"""

PLAN = f"""robot: {ROBOT}
steps:
  - task: {OTHER}
    until: success
    timeout: {{timeout}}
  - task: {TASK}
    until: success
    timeout: 60
"""


class _Proc:
    """A process of the lab with its stdout lines read in a thread."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc, self.lines, self._cv = proc, [], threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            with self._cv:
                self.lines.append(line.strip())
                self._cv.notify_all()

    def next_line(self, after: int, prefix: str = "") -> tuple[int, str]:
        """The first line at index ``after`` or later starting with ``prefix`` (waits at most WAIT s)."""
        with self._cv:
            ok = self._cv.wait_for(
                lambda: any(w.startswith(prefix) for w in self.lines[after:]) or self.proc.poll() is not None, WAIT
            )
            for i, w in enumerate(self.lines[after:], after):
                if w.startswith(prefix):
                    return i, w
        raise AssertionError(f"no line {prefix!r} (ended: {self.proc.poll()}, waited: {ok}): {self.lines}")

    def ask(self, command: str, prefix: str) -> str:
        n = len(self.lines)
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return self.next_line(n, prefix)[1]


def test_over_tls_an_until_success_step_across_a_partition_ends_at_its_timeout_and_counts_each_report_once(
    rig, tmp_path
):
    timeout = 12.0
    plan = tmp_path / "plan.yml"
    plan.write_text(PLAN.format(timeout=timeout))
    reporter = _Proc(rig.robot.popen(
        [sys.executable, "-c", REPORTER, rig.router_ep, str(rig.config(f"{ROBOT}-controller")), ROBOT, OTHER],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=repo_env(), cwd=REPO))  # fmt: skip
    run_id = reporter.next_line(0, "ready")[1].split()[1]
    sup = _Proc(rig.ops.popen(
        [sys.executable, "-m", "supervisor.cli", "run", str(plan), *to_router(rig), "--json",
         "--zenoh-config", str(rig.config("supervisor"))],
        stdout=subprocess.PIPE, stderr=(tmp_path / "supervisor.log").open("w"), text=True, env=repo_env(),
        cwd=REPO))  # fmt: skip
    eventually(lambda: reporter.ask("active", "active") == f"active {OTHER}", "step 1's select")
    time.sleep(1.0)  # reports counted before the partition
    t_part = time.monotonic()
    with rig.lab.partitioned(rig.robot):  # longer than the lease: the robot's link closes, then a fresh one
        time.sleep(4.0)
    t_heal = time.monotonic()
    eventually(lambda: reporter.ask("active", "active") == f"active {OTHER}", "the robot's link back")
    t_back = time.monotonic()
    replayed = int(reporter.ask("replay", "done replay").split()[2])  # reports 1..replayed, all sent again
    _, first = sup.next_line(0, "{")
    step1 = json.loads(first)
    reporter.ask(f"task {TASK}", "done task")
    eventually(lambda: reporter.ask("active", "active") == f"active {TASK}", "step 2's select")
    reporter.ask("success", "done success")
    _, second = sup.next_line(1, "{")
    step2 = json.loads(second)
    sup.proc.wait(WAIT)
    logger.warning("until: success over TLS: step 1 %s after %.2f s (timeout %g s), link back %.2f s after the heal "
                   "of a %.1f s partition; step 2 %s after %.2f s", step1["outcome"], step1["elapsed_s"], timeout,
                   t_back - t_heal, t_heal - t_part, step2["outcome"], step2["elapsed_s"])  # fmt: skip
    assert step1["task"] == OTHER and step1["outcome"] == "timeout" and not step1["ok"], step1
    keys = [(r["run"], r["episode"]) for r in step1["reports"]]
    assert len(keys) == len(set(keys)) == step1["episodes"] and step1["successes"] == 0, step1  # each once
    assert {k[0] for k in keys} == {run_id}
    assert max(k[1] for k in keys) > replayed, (replayed, keys)  # reports sent after the replay were counted
    assert step2["task"] == TASK and step2["outcome"] == "success" and step2["successes"] == 1, step2
    assert sup.proc.returncode == EXIT_FAILURE  # one step timed out
