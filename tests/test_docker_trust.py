"""The bootstrap of docker/compose.trust.yaml, run without Docker: the ``trust-init`` and
``policy-server`` commands of the overlay as written, on a real store seeded from the shipped
(DEMO-signed) library, with each container path mapped to a temporary directory.

Without ``trust-init`` the server refuses its DEMO-signed start task and exits 2 (what made
the overlay restart for ever); after it, the server serves the start task signed by the
deployment's key.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from service_helpers import REPO, stop_server, subprocess_env

from policylib.library import open_library
from policylib.serve.zconfig import free_port, tcp_endpoint
from policylib.trust.keys import generate_key

OVERLAY = REPO / "docker" / "compose.trust.yaml"
START_TASK = "window-open-v3"


def _service(name: str) -> list[str]:
    """A service's entrypoint + command from the overlay, with the compose defaults of its variables."""
    svc = yaml.safe_load(OVERLAY.read_text())["services"][name]
    words = [*svc.get("entrypoint", []), *svc["command"]]
    return [w.replace("${ROBOT:-robot0}", "robot0").replace("${START_TASK:-window-open-v3}", START_TASK) for w in words]


def _mapped(words: list[str], mounts: dict[str, Path]) -> list[str]:
    out = []
    for w in words:
        for target, source in mounts.items():
            if w == target or w.startswith(target + "/"):
                w = str(source) + w[len(target) :]
        out.append(w)
    return out


def _trust_init(mounts: dict[str, Path]) -> subprocess.CompletedProcess[str]:
    """The overlay's ``trust-init`` command (``policylib library sign ...``) with its mounts mapped."""
    words = _mapped(_service("trust-init"), mounts)
    assert words[:3] == ["policylib", "library", "sign"]
    cmd = [sys.executable, "-m", *words]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=REPO, env=subprocess_env())


def _server(mounts: dict[str, Path], log: Path) -> tuple[subprocess.Popen, str]:
    """The overlay's server command, on loopback TCP instead of the router's TLS (that is compose.yaml's)."""
    words = _mapped(_service("policy-server"), mounts)
    i = words.index("--zenoh-config")
    endpoint = tcp_endpoint(free_port())
    words[i : i + 2] = ["--listen", endpoint]
    words[words.index("--metrics-port") + 1] = str(free_port())
    assert words[0] == "serve" and words[-2:] == ["--trust", str(mounts["/trust"])]
    cmd = [sys.executable, "-m", "policylib", *words]
    out = open(log, "wb")
    proc = subprocess.Popen(cmd, cwd=REPO, env=subprocess_env(), stdout=out, stderr=subprocess.STDOUT)
    out.close()
    return proc, endpoint


@pytest.fixture
def deployment(tmp_path):
    """A store seeded from the shipped library (as store-init does), TRUST_DIR with alice.pub, SIGNING_KEY alice.key."""
    open_library(tmp_path / "data" / "store")
    trust = tmp_path / "trusted"
    key, pub = generate_key("alice", tmp_path / "keys")
    trust.mkdir()
    (trust / pub.name).write_bytes(pub.read_bytes())
    return {"/data": tmp_path / "data", "/keys/signing.key": key, "/trust": trust}


def test_without_trust_init_the_server_refuses_its_demo_signed_start_task(deployment, tmp_path):
    proc, _ = _server(deployment, tmp_path / "serve.log")
    try:
        code = proc.wait(timeout=120)
    finally:
        stop_server(proc)
    assert code == 2, (tmp_path / "serve.log").read_text()[-2000:]
    assert "signed by 'DEMO-policylib-demo'" in (tmp_path / "serve.log").read_text()


def test_trust_init_then_the_server_serves_the_start_task_signed_by_the_key(deployment, tmp_path):
    first = _trust_init(deployment)
    assert first.returncode == 0, first.stderr
    assert f"signed {START_TASK} as alice" in first.stdout and "6 of 6 tasks signed as alice" in first.stdout
    again = _trust_init(deployment)  # a restart of the one-shot adds nothing
    assert again.returncode == 0 and "0 of 6 tasks signed as alice" in again.stdout, again.stderr
    proc, endpoint = _server(deployment, tmp_path / "serve.log")
    try:
        st = None
        for _ in range(60):
            p = subprocess.run(
                [sys.executable, "-m", "supervisor", "status", "-e", endpoint, "--json", "--timeout", "3"],
                capture_output=True, text=True, timeout=60, cwd=REPO, env=subprocess_env(),
            )  # fmt: skip
            if p.returncode == 0:
                st = json.loads(p.stdout)
                break
            assert proc.poll() is None, (tmp_path / "serve.log").read_text()[-2000:]
            time.sleep(0.5)
    finally:
        stop_server(proc)
    assert st is not None and st["active_task"] == START_TASK and st["signer"] == "alice", st


def test_trust_init_refuses_a_key_the_server_does_not_trust(deployment, tmp_path):
    other, _ = generate_key("mallory", tmp_path / "other")
    p = _trust_init({**deployment, "/keys/signing.key": other})
    last = p.stderr.strip().splitlines()[-1]
    assert p.returncode == 2 and last.startswith("error: ") and "is not among the trusted keys (alice" in last, p.stderr
    assert "signed" not in p.stdout
    missing = _trust_init({**deployment, "/keys/signing.key": tmp_path / "nothing.key"})
    last = missing.stderr.strip().splitlines()[-1]
    assert missing.returncode == 2 and last.startswith("error: ") and "nothing.key" in last, missing.stderr
