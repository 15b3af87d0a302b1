"""The network views under the configs of ``policylib secure init``: a real ``policylib serve``
over mutual TLS with its ACL, and the real commands (``robots``, ``events``,
``policylib-supervisor status --watch --robot '*'``) with each role's config."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from service_helpers import REPO, stop_server, subprocess_env

from policylib.serve.secure import SERVER, init_secure
from policylib.serve.zconfig import free_port

ROBOT = "robot0"
TASK = "drawer-open-v3"
VIEWERS = ("supervisor", "operator")


def _cli(*args: str, module: str = "policylib", timeout: float = 60) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", module, *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=REPO, env=subprocess_env())


@pytest.fixture(scope="module")
def secure_server(tmp_path_factory):
    """``policylib serve`` on the shipped library with the server's config of ``secure init`` (and
    ``--log-denials``: the server enforces its ACL)."""
    from policylib.library import open_library

    d = tmp_path_factory.mktemp("views")
    pki = init_secure(d / "pki", ROBOT, port=free_port())
    open_library(d / "store")
    cmd = [sys.executable, "-m", "policylib", "serve", "--store", str(d / "store"), "--robot", ROBOT]
    cmd += ["--task", TASK, "--zenoh-config", str(pki.configs[SERVER]), "--log-denials"]
    log = open(d / "serve.log", "wb")
    proc = subprocess.Popen(cmd, cwd=REPO, env=subprocess_env(), stdout=log, stderr=subprocess.STDOUT)
    try:
        ready = _cli("robots", "--zenoh-config", str(pki.configs["operator"]), "--json", "--timeout", "5")
        for _ in range(30):  # the server loads torch-free, but on a loaded machine it takes a while
            if ready.returncode == 0 and json.loads(ready.stdout or "[]"):
                break
            if proc.poll() is not None:
                raise AssertionError((d / "serve.log").read_text()[-3000:])
            time.sleep(1)
            ready = _cli("robots", "--zenoh-config", str(pki.configs["operator"]), "--json", "--timeout", "5")
        yield pki
    finally:
        stop_server(proc)
        log.close()


@pytest.mark.parametrize("role", VIEWERS)
def test_robots_lists_the_robot_under_the_roles_config(secure_server, role):
    p = _cli("robots", "--zenoh-config", str(secure_server.configs[role]), "--json", "--timeout", "5")
    assert p.returncode == 0, p.stderr
    [row] = json.loads(p.stdout)
    assert row["robot"] == ROBOT and row["active_task"] == TASK and row["adapter"].startswith("sha256:")


@pytest.mark.parametrize("role", VIEWERS)
def test_watch_every_robot_under_the_roles_config(secure_server, role):
    conf = str(secure_server.configs[role])
    args = ("status", "--watch", "--robot", "*", "--count", "1", "--json", "--zenoh-config", conf, "--timeout", "5")
    p = _cli(*args, module="supervisor")
    assert p.returncode == 0, p.stderr
    rows = [json.loads(line) for line in p.stdout.splitlines() if line.strip()]
    assert [r["robot"] for r in rows] == [ROBOT] and rows[0]["active_task"] == TASK, p.stdout


@pytest.mark.parametrize("role", VIEWERS)
def test_events_of_every_robot_under_the_roles_config(secure_server, role):
    """``events`` (default ``--robot '*'``) hears the server's task switch that the supervisor makes."""
    conf = str(secure_server.configs[role])
    cmd = [sys.executable, "-m", "policylib", "events", "--zenoh-config", conf, "--count", "1", "--json"]
    follower = subprocess.Popen(
        cmd, cwd=REPO, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert follower.stderr.readline().startswith("following policylib/*/events")
        time.sleep(1.0)  # the subscription reaches the server
        sup = str(secure_server.configs["supervisor"])
        for task in ("window-open-v3", TASK):  # back to the fixture's task
            sel = _cli("select", task, "--zenoh-config", sup, module="supervisor")
            assert sel.returncode == 0, sel.stderr
        out, err = follower.communicate(timeout=30)
    finally:
        if follower.poll() is None:
            follower.kill()
            follower.wait()
    event = json.loads(out.splitlines()[0])
    assert event["robot"] == ROBOT and event["event"] == "task_selected" and event["task"] == "window-open-v3", err


def test_a_role_without_the_views_is_told_it_may_not_be_allowed(secure_server):
    """The trainer may not see who serves: ``robots`` finds nothing, and says the role may be why."""
    p = _cli("robots", "--zenoh-config", str(secure_server.configs["trainer"]), "--timeout", "2")
    assert p.returncode == 0 and p.stdout == ""
    assert "no robot is serving" in p.stderr and "the role may not make gets no reply" in p.stderr


def test_the_server_logs_a_query_its_acl_denies(secure_server):
    import zenoh
    from fleet_helpers import wait_for_log

    from policylib.serve.zconfig import client_config

    log = Path(secure_server.configs[SERVER]).parent.parent / "serve.log"
    session = zenoh.open(client_config(config_file=str(secure_server.configs["trainer"])))
    try:
        assert list(session.get(f"policylib/{ROBOT}/act", payload=b"{}", timeout=0.5)) == []
    finally:
        session.close()
    wait_for_log(log, f"access control denied {ROBOT}-trainer: Query (ingress) on policylib/{ROBOT}/act", _Alive())
    assert "is authorized to" not in log.read_text()


class _Alive:
    """A stand-in for the fixture's process in :func:`wait_for_log` (the fixture watches it)."""

    @staticmethod
    def poll() -> None:
        return None
