"""The opt-in CPU latency request (PM QoS) of ``policylib serve --cpu-latency-us``."""

from __future__ import annotations

import os
import struct

import pytest

from policylib.latency import DEVICE, LatencyQosError, cpu_latency_request
from tests.conftest import run_cli


def test_request_is_written_and_held_for_the_block(tmp_path):
    dev = tmp_path / "fake_cpu_dma_latency"
    dev.write_bytes(b"")
    with cpu_latency_request(25, device=str(dev)):
        assert struct.unpack("i", dev.read_bytes()) == (25,)


def test_request_errors(tmp_path):
    with pytest.raises(LatencyQosError, match="does not exist: CPU latency requests need Linux"):
        with cpu_latency_request(0, device=str(tmp_path / "missing")):
            pass
    with pytest.raises(LatencyQosError, match="cannot open .* for a CPU latency request"):
        with cpu_latency_request(0, device=str(tmp_path)):  # a directory
            pass
    with pytest.raises(LatencyQosError, match="must be 0..2e9 µs, got -1"):
        with cpu_latency_request(-1):
            pass


@pytest.mark.skipif(not os.access(DEVICE, os.W_OK), reason=f"{DEVICE} is not writable here")
def test_the_real_device():
    with cpu_latency_request(0):
        pass


def test_serve_cli_reports_a_bad_request(tmp_path):
    p = run_cli("serve", "--store", str(tmp_path / "store"), "--cpu-latency-us", "-5", check=False)
    assert p.returncode == 2 and "error: the CPU latency request must be 0..2e9 µs, got -5" in p.stderr


@pytest.mark.skipif(not os.access(DEVICE, os.W_OK), reason=f"{DEVICE} is not writable here")
def test_serve_with_a_cpu_latency_request(tmp_path):
    import numpy as np

    from policylib import zconfig
    from service_helpers import TASKS, build_library, client_for, start_server, stop_server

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
