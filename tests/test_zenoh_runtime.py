"""policylib's sessions run zenoh's runtimes on one thread unless the operator sets ZENOH_RUNTIME.

Zenoh reads ``ZENOH_RUNTIME`` once per process, so every case runs in a fresh interpreter.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest
from service_helpers import TASKS, build_library, client_for, start_server, stop_server

from policylib.serve import zconfig

#: A fresh process: open a session through policylib, answer one query on it, print what it ran on.
PROBE = textwrap.dedent(
    """
    import json, os, sys
    import zenoh
    from policylib.errors import PolicylibError
    from policylib.serve import zconfig

    ep = zconfig.tcp_endpoint(zconfig.free_port())
    try:
        server = zconfig.open_session(zconfig.build_config("peer", listen=[ep]))
    except PolicylibError as e:
        print(json.dumps({"error": type(e).__name__, "message": str(e)}))
        sys.exit(0)
    q = server.declare_queryable("probe/echo", zenoh.handlers.FifoChannel(8))
    client = zconfig.open_session(zconfig.build_config("peer", connect=[ep]))
    import threading
    def answer():
        with q.recv() as query:
            query.reply("probe/echo", query.payload.to_bytes())
    t = threading.Thread(target=answer)
    t.start()
    reply = None
    for _ in range(50):  # the peers may take a moment to see each other's queryable
        replies = list(client.get("probe/echo", payload=b"ping", timeout=1.0))
        if replies:
            reply = replies[0].ok.payload.to_bytes().decode()
            break
    t.join(5)
    names = sorted({open(f"/proc/self/task/{t}/comm").read().strip() for t in os.listdir("/proc/self/task")})
    print(json.dumps({"env": os.environ.get("ZENOH_RUNTIME"), "reply": reply, "threads": names}))
    """
)


def _probe(env_value: str | None) -> dict:
    env = {k: v for k, v in os.environ.items() if k != zconfig.RUNTIME_ENV}
    if env_value is not None:
        env[zconfig.RUNTIME_ENV] = env_value
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def _zenoh_roles(threads: list[str]) -> set[str]:
    return {t.split("-")[0] for t in threads if t.split("-")[0] in ("app", "acc", "tx", "rx", "net")}


def test_policylib_sessions_run_zenoh_on_one_thread():
    got = _probe(None)
    assert got["env"] == zconfig.ONE_THREAD_RUNTIME and got["reply"] == "ping"
    # two sessions and a query: no rx, tx, net or acc threads (app-N are its worker and tokio's blocking pool)
    assert _zenoh_roles(got["threads"]) == {"app"}


def test_an_operators_zenoh_runtime_is_kept():
    got = _probe("()")  # zenoh's own defaults: each role on threads of its own
    assert got["env"] == "()" and got["reply"] == "ping"
    assert {"acc", "net", "rx", "tx"} <= _zenoh_roles(got["threads"])


def test_a_zenoh_runtime_zenoh_cannot_parse_is_a_config_error():
    got = _probe("garbage")
    assert got["error"] == "ConfigError"
    assert got["message"].startswith("zenoh cannot start its runtimes from ZENOH_RUNTIME='garbage'")
    assert "unset it for policylib's setting" in got["message"]


def test_use_one_runtime_thread_sets_the_variable_once(monkeypatch):
    monkeypatch.delenv(zconfig.RUNTIME_ENV, raising=False)
    assert zconfig.use_one_runtime_thread() is True and os.environ[zconfig.RUNTIME_ENV] == zconfig.ONE_THREAD_RUNTIME
    monkeypatch.setenv(zconfig.RUNTIME_ENV, "(app: (worker_threads: 2))")
    assert zconfig.use_one_runtime_thread() is False and os.environ[zconfig.RUNTIME_ENV] == "(app: (worker_threads: 2))"


@pytest.fixture
def lib(tmp_path_factory):
    return build_library(tmp_path_factory.mktemp("lib"))


def test_policylib_serve_runs_zenoh_on_one_thread(lib, tmp_path):
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    proc = start_server(lib.store_dir, endpoint, "rt-probe", "--task", TASKS[0], log=tmp_path / "server.log")
    try:
        with client_for(endpoint, "rt-probe") as client:
            client.wait_ready(timeout=60)
            client.act([0.0] * 39)
        tasks = os.listdir(f"/proc/{proc.pid}/task")
        names = sorted({open(f"/proc/{proc.pid}/task/{t}/comm").read().strip() for t in tasks})
        assert _zenoh_roles(names) == {"app"}, names
    finally:
        stop_server(proc)
