"""The opt-in CPU latency request (PM QoS) of ``policylib serve --cpu-latency-us``."""

from __future__ import annotations

import os
import struct

import pytest

from policylib.errors import ConfigError
from policylib.serve.hostqos import DEVICE, cpu_latency_request
from tests.conftest import run_cli


def test_request_is_written_and_held_for_the_block(tmp_path):
    dev = tmp_path / "fake_cpu_dma_latency"
    dev.write_bytes(b"")
    with cpu_latency_request(25, device=str(dev)):
        assert struct.unpack("i", dev.read_bytes()) == (25,)


def test_request_errors(tmp_path):
    with pytest.raises(ConfigError, match="does not exist: CPU latency requests need Linux"):
        with cpu_latency_request(0, device=str(tmp_path / "missing")):
            pass
    with pytest.raises(ConfigError, match="cannot open .* for a CPU latency request"):
        with cpu_latency_request(0, device=str(tmp_path)):  # a directory
            pass
    with pytest.raises(ConfigError, match="must be 0..2e9 µs, got -1"):
        with cpu_latency_request(-1):
            pass


@pytest.mark.skipif(not os.access(DEVICE, os.W_OK), reason=f"{DEVICE} is not writable here")
def test_the_real_device():
    with cpu_latency_request(0):
        with open(DEVICE, "rb") as dev:  # reading gives the strictest request the kernel holds: ours
            assert struct.unpack("i", dev.read(4)) == (0,)


def test_serve_cli_reports_a_bad_request(tmp_path):
    p = run_cli("serve", "--store", str(tmp_path / "store"), "--cpu-latency-us", "-5", check=False)
    assert p.returncode == 2 and "error: the CPU latency request must be 0..2e9 µs, got -5" in p.stderr


@pytest.mark.skipif(not os.access(DEVICE, os.W_OK), reason=f"{DEVICE} is not writable here")
def test_serve_with_a_cpu_latency_request(tmp_path):
    import numpy as np
    from service_helpers import TASKS, build_library, client_for, start_server, stop_server

    from policylib.serve import zconfig

    lib = build_library(tmp_path / "lib", TASKS[:1])
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    log = tmp_path / "server.log"
    proc = start_server(lib.store_dir, endpoint, "qos", "--task", TASKS[0], "--cpu-latency-us", "0", log=log)
    try:
        with client_for(endpoint, "qos") as c:
            c.wait_ready(timeout=60)
            assert c.act(np.zeros(39, np.float32)).task == TASKS[0]
    finally:
        assert stop_server(proc) == 0
    assert "holding a CPU latency request of 0 µs" in log.read_text()


def test_cpu_lists():
    from policylib.serve.hostqos import parse_cpu_list

    assert parse_cpu_list("1") == {1}
    assert parse_cpu_list("0,2-4") == {0, 2, 3, 4}
    for bad, msg in (
        ("", "not a CPU list: ''"),
        ("a", "not a CPU list: 'a'"),
        ("1-", "not a CPU list"),
        ("3-1", "range 3-1 runs backwards"),
        ("-1", "not a CPU list"),
    ):
        with pytest.raises(ConfigError, match=msg):
            parse_cpu_list(bad)


def test_pin_cpus_in_a_child_process():
    import subprocess
    import sys

    code = (
        "import os; from policylib.serve.hostqos import pin_cpus; "
        "cpu = min(os.sched_getaffinity(0)); print(sorted(pin_cpus(str(cpu)))); print(sorted(os.sched_getaffinity(0)))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split("\n")
    cpu = min(os.sched_getaffinity(0))
    assert out[0] == out[1] == f"[{cpu}]"
    with pytest.raises(ConfigError, match="none of these CPUs is available"):
        from policylib.serve.hostqos import pin_cpus

        pin_cpus("4096")


def test_serve_cli_reports_a_bad_cpu_list(tmp_path):
    p = run_cli("serve", "--store", str(tmp_path / "store"), "--cpus", "x", check=False)
    assert p.returncode == 2 and "error: not a CPU list: 'x'" in p.stderr
    assert not (tmp_path / "store").exists()  # refused before anything was touched


def test_serve_pinned_to_one_cpu(tmp_path):
    import numpy as np
    from service_helpers import TASKS, build_library, client_for, start_server, stop_server

    from policylib.serve import zconfig

    cpu = max(os.sched_getaffinity(0))
    lib = build_library(tmp_path / "lib", TASKS[:1])
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    proc = start_server(lib.store_dir, endpoint, "pinned", "--task", TASKS[0], "--cpus", str(cpu))
    try:
        with client_for(endpoint, "pinned") as c:
            c.wait_ready(timeout=60)
            assert c.act(np.zeros(39, np.float32)).task == TASKS[0]
        # the whole server, every thread of it, runs on that CPU only
        tids = os.listdir(f"/proc/{proc.pid}/task")
        assert len(tids) > 3
        assert all(os.sched_getaffinity(int(t)) == {cpu} for t in tids)
    finally:
        assert stop_server(proc) == 0
