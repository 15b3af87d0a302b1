"""Selecting by task or digest over the wire, as an operator does: ``policylib serve`` on an
empty store (seeded from the shipped library), ``policylib-supervisor select`` with task
names, digests and prefixes, and the robot controller example when the active task is not
one it can run."""

from __future__ import annotations

import json
import subprocess
import sys
from types import SimpleNamespace

import pytest
from service_helpers import REPO, _variant, client_for, start_server, stop_server, subprocess_env

from policylib.errors import ConfigError
from policylib.library import read_listing
from policylib.serve import protocol, zconfig
from supervisor.targets import looks_like_digest, resolve_target

ROBOT = "r-select"
LISTING = read_listing()
DRAWER = LISTING["tasks"]["drawer-open-v3"]["adapter"]
HAMMER = LISTING["tasks"]["hammer-v3"]["adapter"]
UNKNOWN_TASK = "hammer-copy"


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """``policylib serve --store EMPTY`` (an existing, empty directory) on a free loopback port."""
    tmp = tmp_path_factory.mktemp("select")
    (tmp / "store").mkdir()
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    log = tmp / "serve.log"
    proc = start_server(tmp / "store", endpoint, ROBOT, log=log)
    try:
        with client_for(endpoint, ROBOT) as client:
            first = client.wait_ready(timeout=120)  # the status before any test pushed or selected
        yield {"endpoint": endpoint, "log": log, "store": tmp / "store", "first": first}
    finally:
        stop_server(proc)


def _supervisor(*args: str, endpoint: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "supervisor.cli", *args, "--robot", ROBOT, "--connect", endpoint]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=REPO, env=subprocess_env())


def _status(endpoint: str) -> protocol.StatusReply:
    with client_for(endpoint, ROBOT) as client:
        return client.status()


def test_serve_seeds_an_empty_store(served):
    assert sorted(served["first"].tasks) == sorted(LISTING["tasks"])  # the shipped library's tasks, no others
    assert "held no base: seeded it from the shipped library" in served["log"].read_text()


def test_serve_seeds_an_empty_default_store_the_same_way(tmp_path):
    (tmp_path / "store").mkdir()
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    env = subprocess_env(POLICYLIB_STORE=str(tmp_path / "store"))
    cmd = [sys.executable, "-m", "policylib", "serve", "--robot", ROBOT, "--listen", endpoint]
    with open(tmp_path / "serve.log", "wb") as log:
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        with client_for(endpoint, ROBOT) as client:
            tasks = client.wait_ready(timeout=120).tasks
    finally:
        stop_server(proc)
    assert sorted(tasks) == sorted(LISTING["tasks"])
    assert "held no base: seeded it from the shipped library" in (tmp_path / "serve.log").read_text()


def test_a_target_is_resolved_before_it_is_sent():
    status = protocol.StatusReply(
        robot=ROBOT, base="sha256:" + "0" * 64, active_task="hammer-v3", adapter=HAMMER, tasks=["hammer-v3", "beef"]
    )
    assert resolve_target("drawer-open-v3", status) == "drawer-open-v3"
    assert resolve_target("beef", status) == "beef"  # hex-looking, but one of the robot's tasks
    assert resolve_target(DRAWER[7:], status) == DRAWER  # the 64 hex digits alone
    assert resolve_target(DRAWER.upper().replace("SHA256:", "sha256:"), status) == DRAWER
    with pytest.raises(ConfigError, match="does not list its adapters' digests; give the full digest"):
        resolve_target(HAMMER[:12], status)  # the active adapter alone cannot rule out another match
    with pytest.raises(ConfigError, match="is not a digest or digest prefix; a select takes a task name"):
        resolve_target("sha256:xyz", status)
    listed = SimpleNamespace(tasks=["a", "b"], adapter=None, active_task=None, adapters={"a": DRAWER, "b": HAMMER})
    assert resolve_target(DRAWER[7:15], listed) == DRAWER
    assert resolve_target("sha256:" + HAMMER[7:13], listed) == HAMMER
    twins = SimpleNamespace(
        tasks=[], adapter=None, adapters={"a": "sha256:abcd" + "0" * 60, "b": "sha256:abcd" + "1" * 60}
    )
    with pytest.raises(ConfigError, match="digest prefix 'abcd' is ambiguous on the robot: it matches"):
        resolve_target("abcd", twins)
    with pytest.raises(ConfigError, match="no adapter of the robot has a digest starting with 'ffff'"):
        resolve_target("ffff", listed)
    assert looks_like_digest("sha256:") and looks_like_digest("abcd") and not looks_like_digest("reach-v3")


def test_select_by_task_digest_and_prefix(served):
    ep = served["endpoint"]
    p = _supervisor("select", "drawer-open-v3", "--json", endpoint=ep)
    assert p.returncode == 0, p.stderr
    ack = json.loads(p.stdout)
    assert ack["task"] == "drawer-open-v3" and ack["adapter"] == DRAWER and ack["select_ms"] > 0
    p = _supervisor("select", HAMMER[:14], endpoint=ep)  # sha256: and 7 hex digits, resolved by the status
    assert p.returncode == 0 and p.stdout.startswith(f"hammer-v3 {HAMMER} select "), p.stderr
    st = _status(ep)
    assert (st.active_task, st.adapter) == ("hammer-v3", HAMMER)  # the task its ref names, not the digest
    p = _supervisor("select", "drawr-open-v3", endpoint=ep)
    assert p.returncode == 2 and "did you mean drawer-open-v3" in p.stderr, p.stderr  # an unknown task: bad input
    p = _supervisor("select", DRAWER[7:], endpoint=ep)  # a full digest as bare hex
    assert p.returncode == 0 and DRAWER in p.stdout, p.stderr
    assert (_status(ep).active_task, _status(ep).adapter) == ("drawer-open-v3", DRAWER)


def test_the_controller_waits_out_an_active_task_it_cannot_run(served):
    from policylib.library.seed import read_object

    ep = served["endpoint"]
    with client_for(ep, ROBOT) as client:  # a task name Meta-World does not know, its own digest
        client.add_adapter(UNKNOWN_TASK, _variant(read_object(HAMMER), UNKNOWN_TASK, 1.5))
    assert _supervisor("select", UNKNOWN_TASK, endpoint=ep).returncode == 0
    cmd = [sys.executable, "examples/robot_controller.py", "--robot", ROBOT, "--connect", ep, "--episodes", "1"]
    proc = subprocess.run(
        [*cmd, "--retry-for", "2", "--timeout", "5"],
        cwd=REPO,
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert "is not a Meta-World v3 task; select a task by name; retrying in 0.5 s" in proc.stderr
    assert "giving up after" in proc.stderr and "Traceback" not in proc.stderr


def test_run_prints_json_per_step(served, tmp_path):
    plan = tmp_path / "plan.yaml"
    plan.write_text("steps:\n  - task: window-open-v3\n    duration: 0.5\n")
    p = _supervisor("run", str(plan), "--json", endpoint=served["endpoint"])
    assert p.returncode == 0, p.stderr
    step = json.loads(p.stdout)
    assert step["task"] == "window-open-v3" and step["outcome"] == "duration" and step["ok"] is True


def test_serve_base_takes_any_digest_form(tmp_path):
    from policylib.cli.serve import _base_digest
    from policylib.library import open_library

    st = open_library(tmp_path / "s")
    base = LISTING["base"]["digest"]
    assert _base_digest(st, None) is None
    for given in (base, base[7:], base[7:15], base[:15].upper().replace("SHA256", "sha256")):
        assert _base_digest(st, given) == base


def test_the_supervisor_has_its_three_commands():
    p = subprocess.run(
        [sys.executable, "-m", "supervisor.cli", "--help"], capture_output=True, text=True, timeout=120, cwd=REPO
    )
    assert p.returncode == 0
    for command in ("select", "status", "run"):
        assert f" {command} " in p.stdout


def test_a_policy_below_the_bar_is_named_at_start_on_select_in_status_and_show(served):
    """Selecting a task the shipped library marks below its bar works, and every view names the figure."""
    from conftest import run_cli

    from policylib.library.marks import below_bar_adapters

    task, mark = below_bar_adapters()[LISTING["tasks"]["basketball-v3"]["adapter"]]
    assert task == "basketball-v3" and mark.interval[1] < LISTING["success_bar"]
    assert f"task basketball-v3 is {mark.text()}; selecting it still works" in served["log"].read_text()
    ep = served["endpoint"]
    before = _status(ep)
    assert before.below_bar == {"basketball-v3": mark.text()}
    p = _supervisor("select", "basketball-v3", endpoint=ep)
    assert p.returncode == 0 and p.stdout.startswith("basketball-v3 ")
    assert "warning: selected basketball-v3" in p.stderr and mark.figure() in p.stderr
    assert f"below bar    basketball-v3: {mark.text()}" in _supervisor("status", endpoint=ep).stdout
    assert _status(ep).active_task == "basketball-v3"
    shown = run_cli("adapters", "show", "basketball-v3", "--store", str(served["store"]))
    assert f"library: basketball-v3: {mark.text()}" in shown.stdout and "warning: the shipped library's" in shown.stderr
    shown = run_cli("adapters", "show", "hammer-v3", "--store", str(served["store"]), "--json")
    assert json.loads(shown.stdout)["library_mark"]["verdict"] == "at bar" and not shown.stderr.strip()
    listed = run_cli("library", "list")
    assert "BELOW 98% BAR" in listed.stdout and f"warning: basketball-v3 is {mark.text()}" in listed.stderr
    if before.active_task:
        assert _supervisor("select", before.active_task, endpoint=ep).returncode == 0
