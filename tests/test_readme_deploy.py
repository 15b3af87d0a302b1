"""The README's Deploy walkthrough, run as written: one bash script of real processes (keys, the
shipped library signed with the new key, TLS configs, a server that trusts only that key, a
signed push, a select) in an empty directory, with only the port chosen through DEPLOY_PORT."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

from service_helpers import subprocess_env

from policylib.serve import zconfig

REPO = Path(__file__).resolve().parents[1]
MARKER = "<!-- deploy-walkthrough -->"


def deploy_block() -> str:
    """The bash block right after the README's deploy marker."""
    readme = (REPO / "README.md").read_text()
    assert readme.count(MARKER) == 1, "the README has one Deploy walkthrough"
    m = re.match(r"\s*```bash\n(.*?)```", readme.split(MARKER, 1)[1], re.S)
    assert m, "a ```bash block follows the deploy marker"
    return m.group(1)


def test_the_block_is_in_the_order_that_works():
    lines = [line.split(" #", 1)[0].strip() for line in deploy_block().splitlines()]
    order = ["policylib keys generate", "policylib library sign", "policylib serve", "policylib push", "select"]
    found = [next(i for i, line in enumerate(lines) if step in line) for step in order]
    assert found == sorted(found), dict(zip(order, found, strict=True))
    assert "DEPLOY_PORT" in deploy_block()  # the one thing a test (or a user) may change


def test_the_deploy_walkthrough_runs_as_written(tmp_path):
    bindir = str(Path(sys.executable).parent)  # policylib and policylib-supervisor of this environment
    env = subprocess_env(
        POLICYLIB_STORE=str(tmp_path / "store"),
        DEPLOY_PORT=str(zconfig.free_port()),
        PATH=bindir + os.pathsep + os.environ.get("PATH", ""),
    )
    p = subprocess.Popen(
        ["bash", "-euo", "pipefail", "-c", deploy_block()],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,  # its own process group: the background server goes with it
    )
    try:
        out, _ = p.communicate(timeout=600)
    finally:
        try:
            os.killpg(p.pid, signal.SIGKILL)  # whatever the script left running
        except ProcessLookupError:
            pass
    assert p.returncode == 0, out[-4000:]
    assert "tasks signed as alice" in out and "serving robot robot0" in out, out[-4000:]
    assert "is signed by alice" in out  # the server checked the push against the trusted key
    assert re.search(r"drawer-open-v3 sha256:[0-9a-f]{64} select", out), out[-4000:]  # the select's reply
    assert "untrusted_adapter" not in out and (tmp_path / "keys" / "alice.pub").is_file()
