"""The operator's flows in the network lab, on a :class:`benchmarks.network.NetworkRig` over TCP or TLS.

Each function runs one flow with real processes on the rig's hosts and asserts what holds by
construction; times are logged as figures. ``tests/test_netfaults.py`` runs them over plain
TCP, ``tests/test_netfaults_tls.py`` over the deployment's transport (mutual TLS, the
router's ACL; every process with the certificate of its role).
"""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import time
from pathlib import Path

from conftest import REPO

from adapters_store import Store
from benchmarks.common import repo_env
from benchmarks.network import ROBOT, TASK
from policylib.exitcodes import EXIT_UNREACHABLE

logger = logging.getLogger(__name__)
OTHER = "hammer-v3"
#: a bound on waits for an outcome (never asserted as a time)
WAIT = 60.0


def ops(rig, *args: str, role: str = "supervisor", module: str = "supervisor.cli", timeout: float = 120):
    """A command on the operator's host with the config of ``role`` (the lab's config over TCP)."""
    argv = [sys.executable, "-m", module, *args, "--zenoh-config", str(rig.config(role))]
    return rig.ops.run(argv, env=repo_env(), cwd=REPO, timeout=timeout)


def to_router(rig) -> list[str]:
    """The options of a client command on the operator's host: the router, client mode."""
    return ["--connect", rig.router_ep, "--mode", "client"]


def status_or_none(rig) -> dict | None:
    """The robot's status as ``policylib-supervisor status --json`` prints it (``None``: no reply)."""
    p = ops(rig, "status", "--robot", ROBOT, *to_router(rig), "--json")
    return json.loads(p.stdout) if p.returncode == 0 else None


def status(rig) -> dict:
    """The robot's status; it must answer."""
    p = ops(rig, "status", "--robot", ROBOT, *to_router(rig), "--json")
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def select(rig, task: str, *extra: str) -> subprocess.CompletedProcess:
    """``policylib-supervisor select task --json`` on the operator's host."""
    return ops(rig, "select", task, "--robot", ROBOT, *to_router(rig), "--json", *extra)


def eventually(check, what: str):
    """Poll ``check`` until it returns something true (at most :data:`WAIT` seconds); return it."""
    end = time.monotonic() + WAIT
    while not (got := check()):
        assert time.monotonic() < end, f"{what} did not happen"
        time.sleep(0.1)
    return got


def assert_by_construction(r: dict) -> None:
    """What the fail-safe controller guarantees on any link: acts happened, nothing executed late or
    non-finite, one executed action per step, one policy action per good reply (a good reply is
    fresh: its seq is the request's, its task and adapter the episode's)."""
    a = r["audit"]
    assert r["acts"] > 0 and a["late_executed"] == 0 and a["nonfinite_executed"] == 0, r
    assert a["executed_matches_steps"] and a["one_policy_action_per_good_reply"], r


def select_during_a_partition(rig, robots: bool = False) -> None:
    """A select while the server is cut off times out and changes nothing; after the heal, status
    agrees with the last acknowledged select, and a select's ``ok`` means its task is active.

    :param robots: also check, on the same partition, that ``policylib robots`` drops the robot
        and lists it again after the heal (what :func:`robots_across_a_partition` checks alone).
    """
    before = status(rig)["active_task"]
    other = OTHER if before != OTHER else TASK
    if robots:
        eventually(lambda: ROBOT in listed(rig), "r0 listed")
    t0 = time.monotonic()
    with rig.lab.partitioned(rig.server):
        p = select(rig, other, "--timeout", "2")
        assert p.returncode == EXIT_UNREACHABLE and "timeout" in p.stderr and not p.stdout.strip(), p
        if robots:
            eventually(lambda: ROBOT not in listed(rig), "r0 dropped")
            dropped = time.monotonic() - t0
    t1 = time.monotonic()
    if robots:
        eventually(lambda: ROBOT in listed(rig), "r0 listed again")
        logger.warning("robots over %s: dropped %.2f s after the partition, back %.2f s after the heal", rig.scheme,
                       dropped, time.monotonic() - t1)  # fmt: skip
    assert eventually(lambda: status_or_none(rig), "a status after the heal")["active_task"] == before
    p = select(rig, other)
    assert p.returncode == 0 and json.loads(p.stdout)["task"] == other, p.stderr
    assert status(rig)["active_task"] == other
    assert select(rig, TASK).returncode == 0


def select_across_a_router_restart(rig) -> None:
    """With the router killed, a select times out and changes nothing; once it is back (the same
    server, no restart of it), status agrees with the last acknowledged select and a new select holds."""
    before = status(rig)["active_task"]
    other = OTHER if before != OTHER else TASK
    rig.kill_router()
    try:
        p = select(rig, other, "--timeout", "2")
        assert p.returncode == EXIT_UNREACHABLE and not p.stdout.strip(), p
    finally:
        rig.start_router()
    assert eventually(lambda: status_or_none(rig), "a status after the restart")["active_task"] == before
    p = select(rig, other)
    assert p.returncode == 0 and json.loads(p.stdout)["task"] == other, p.stderr
    assert status(rig)["active_task"] == other
    assert select(rig, TASK).returncode == 0


def push_cut_then_retried(rig, tmp_path: Path) -> None:
    """A push over a slow stalling link, cut mid-transfer, stores nothing; its retry stores it with one
    history line, and a repeat of the acknowledged push adds none."""
    nl = rig.netlab
    adapter = tmp_path / "a.safetensors"
    src = Store(rig.store_dir)
    task = "window-open-v3"
    adapter.write_bytes(rescaled(src, task))
    before = len(src.history(task))
    proxy = nl.FaultProxy((rig.router.addr, 7447), ("127.0.0.1", 7449), listen_ns=rig.ops.ns, target_ns=rig.ops.ns,
                          faults=nl.LinkFaults(rate_bps=20_000, stall_rate_hz=2.0))  # fmt: skip
    push = ["push", str(adapter), "--task", task, "--robot", ROBOT, "--connect", f"{rig.scheme}/127.0.0.1:7449",
            "--mode", "client", "--zenoh-config", str(rig.config("operator"))]  # fmt: skip
    with proxy:  # the cut push ends at its timeout (its retries find no router): a short one
        proc = rig.ops.popen([sys.executable, "-m", "policylib", *push, "--timeout", "5"], env=repo_env(), cwd=REPO,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
        half = adapter.stat().st_size // 2
        eventually(lambda: proxy.stats.bytes > half or proc.poll() is not None, "a transfer under way")
        proxy.cut()
        proxy.set(refuse=True)
        _, err = proc.communicate(timeout=WAIT)
        assert proc.returncode != 0, (err, proxy.stats, half)
        assert len(Store(rig.store_dir).history(task)) == before  # nothing partial, no line
        proxy.set(refuse=False, rate_bps=None)
        for _ in range(2):  # the retry, then a repeat of the acknowledged push
            p = rig.ops.run([sys.executable, "-m", "policylib", *push, "--timeout", "20"], env=repo_env(), cwd=REPO,
                            timeout=120)  # fmt: skip
            assert p.returncode == 0, p.stderr
    hist = Store(rig.store_dir).history(task)
    assert len(hist) == before + 1 and hist[-1]["digest"].startswith("sha256:")
    assert not Store(rig.store_dir).verify()


def rescaled(store: Store, task: str) -> bytes:
    """``task``'s adapter with its ``lora_B`` scaled by 1.01: a new digest, still a valid adapter."""
    from safetensors.numpy import load, save

    data = store.get(store.ref(task))
    n = int.from_bytes(data[:8], "little")
    meta = json.loads(data[8 : 8 + n]).get("__metadata__", {})
    return save({k: (v * 1.01).astype(v.dtype) if "lora_B" in k else v for k, v in load(data).items()}, metadata=meta)


def listed(rig) -> list[str]:
    """The robots ``policylib robots --json`` lists from the operator's host (none: no reply)."""
    p = ops(rig, "robots", "-e", rig.router_ep, "--mode", "client", "--json", module="policylib")
    return [r["robot"] for r in json.loads(p.stdout)] if p.returncode == 0 else []


def robots_across_a_partition(rig) -> None:
    """``policylib robots`` drops the partitioned server's robot and lists it again after the heal."""
    eventually(lambda: ROBOT in listed(rig), "r0 listed")
    t0 = time.monotonic()
    with rig.lab.partitioned(rig.server):
        eventually(lambda: ROBOT not in listed(rig), "r0 dropped")
        dropped = time.monotonic() - t0
    t1 = time.monotonic()
    eventually(lambda: ROBOT in listed(rig), "r0 listed again")
    logger.warning("robots over %s: dropped %.2f s after the partition, back %.2f s after the heal", rig.scheme,
                   dropped, time.monotonic() - t1)  # fmt: skip
