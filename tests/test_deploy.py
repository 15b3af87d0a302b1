"""Running as a service: `serve --log-format json` logs one JSON object a line, tells systemd it
is ready over $NOTIFY_SOCKET, and docs/deploy.md's unit passes `systemd-analyze verify`."""

from __future__ import annotations

import json
import re
import shutil
import signal
import socket
import subprocess
import sys

import pytest
from service_helpers import REPO, build_library, subprocess_env

from policylib.serve import zconfig
from tests.conftest import run_cli


def test_serve_json_logs_and_systemd_readiness(tmp_path):
    lib = build_library(tmp_path / "lib", tasks=("reach-v3",))
    sock_path = tmp_path / "notify.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(str(sock_path))
        sock.settimeout(120)
        endpoint = zconfig.tcp_endpoint(zconfig.free_port())
        cmd = [sys.executable, "-m", "policylib", "serve", "--store", str(lib.store_dir), "--listen", endpoint,
               "--robot", "svc0", "--task", "reach-v3", "--log-format", "json"]  # fmt: skip
        proc = subprocess.Popen(
            cmd, cwd=REPO, env=subprocess_env(NOTIFY_SOCKET=str(sock_path)), stderr=subprocess.PIPE, text=True
        )
        try:
            ready = sock.recv(4096).decode()
            proc.send_signal(signal.SIGTERM)
            stopping = sock.recv(4096).decode()
            _, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert ready.splitlines() == ["READY=1", "STATUS=serving svc0"] and stopping == "STOPPING=1"
    assert proc.returncode == 0, err
    records = [json.loads(line) for line in err.splitlines() if line.strip()]  # every line is one JSON object
    assert records and all({"time", "level", "logger", "message"} <= r.keys() for r in records)
    assert any(r["message"].startswith("serving robot svc0") for r in records), records


def test_a_bad_log_format_is_one_error_line(tmp_path):
    p = run_cli("serve", "--log-format", "yaml", "--store", str(tmp_path / "s"), check=False)
    assert p.returncode == 2 and p.stderr == "error: --log-format must be text or json, got 'yaml'\n"


def _unit() -> str:
    text = (REPO / "docs" / "deploy.md").read_text()
    return re.search(r"```ini\n(\[Unit\].*?)```", text, re.S).group(1)


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed here")
def test_the_deploy_unit_parses_with_systemd_analyze(tmp_path):
    unit = tmp_path / "policylib-serve.service"
    # the unit's programs must exist for `verify`: point ExecStart at this interpreter's policylib
    exe = shutil.which("policylib") or sys.executable
    text = _unit().replace("/opt/policylib/.venv/bin/policylib", exe)
    unit.write_text(text)
    p = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True)
    problems = [ln for ln in p.stderr.splitlines() if unit.name in ln or "policylib" in ln]
    assert p.returncode == 0 and not problems, p.stderr
    assert "Type=notify" in text and "NotifyAccess=main" in text


def test_a_timeout_under_access_control_says_the_role_may_not_be_allowed():
    """Under a config with access control a denied query looks like no server: the message says both."""
    from policylib.errors import ServiceTimeout
    from policylib.serve.client import PolicyClient

    acl = {"enabled": True, "default_permission": "allow", "rules": [], "subjects": [], "policies": []}
    plain = zconfig.client_config([zconfig.tcp_endpoint(zconfig.free_port())])
    guarded = zconfig.client_config([zconfig.tcp_endpoint(zconfig.free_port())])
    guarded.insert_json5("access_control", json.dumps(acl))
    with PolicyClient("robot0", guarded, timeout=0.5) as c:
        with pytest.raises(ServiceTimeout, match="under access control a query the role may not make gets no reply"):
            c.status()
    with PolicyClient("robot0", plain, timeout=0.5) as c:
        with pytest.raises(ServiceTimeout, match=r"running and reachable\?\)$"):
            c.status()


def test_supervisor_version():
    from policylib import __version__

    p = subprocess.run([sys.executable, "-m", "supervisor", "--version"], cwd=REPO, capture_output=True, text=True,
                       env=subprocess_env())  # fmt: skip
    assert p.returncode == 0 and p.stdout == f"policylib-supervisor {__version__}\n", p.stderr
