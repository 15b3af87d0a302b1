"""`serve --metrics-port`: a real server process serving two robots over Zenoh, scraped over HTTP
and read with prometheus_client's own parser."""

from __future__ import annotations

import json
import socket
import time
import urllib.request

import numpy as np
import pytest
from service_helpers import EXTRA_TASK, TASKS, _variant, build_library, client_for, start_server, stop_server

from policylib.errors import NetworkError
from policylib.serve import zconfig
from tests.conftest import run_cli


def _scrape(port: int) -> dict[str, list]:
    """``/metrics`` parsed by prometheus_client: family name -> its samples."""
    from prometheus_client.parser import text_string_to_metric_families

    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as r:
        text = r.read().decode()
    return {f.name: f.samples for f in text_string_to_metric_families(text)}


def _value(fams: dict, family: str, sample: str, **labels: str) -> float:
    hits = [s.value for s in fams[family] if s.name == sample and all(s.labels.get(k) == v for k, v in labels.items())]
    assert len(hits) == 1, (sample, labels, fams[family])
    return hits[0]


def _scrape_until(port: int, ready, deadline_s: float = 30.0) -> dict:
    """Scrape until ``ready(families)`` (the drain thread moves act times every quarter second)."""
    end = time.monotonic() + deadline_s
    while True:
        fams = _scrape(port)
        if ready(fams) or time.monotonic() > end:
            return fams
        time.sleep(0.1)


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    return build_library(tmp_path_factory.mktemp("metrics-lib"))


def test_metrics_per_robot_after_acts_selects_errors_and_a_push(lib, tmp_path):
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    port = zconfig.free_port()
    proc = start_server(
        lib.store_dir, endpoint, "m1", "--robot", "m2", "--task", TASKS[0], "--metrics-port", str(port),
        log=tmp_path / "server.log",
    )  # fmt: skip
    try:
        with client_for(endpoint, "m1") as c:
            c.wait_ready(timeout=60)
            obs = np.random.default_rng(0).normal(0, 1, (40, 39)).astype(np.float32)
            for o in obs:
                c.act(o)
            c.select(TASKS[1])
            c.select(TASKS[0])  # cached by now: a hit
            with pytest.raises(Exception, match="unknown_task|not in the store|no adapter"):
                c.select("reach-v2")
            first = c.add_adapter(EXTRA_TASK, lib.extra_bundle)
        assert first.previous is None  # a new task
        # a trainer's push says what it replaced
        variant = tmp_path / "variant.safetensors"
        variant.write_bytes(_variant(lib.extra_bundle, EXTRA_TASK, 5.0))
        push = ("push", str(variant), "--task", EXTRA_TASK, "--robot", "m1", "--connect", endpoint)
        p = run_cli(*push)
        assert p.stderr.strip().endswith(f"task {EXTRA_TASK} on robot m1: replaced {first.adapter}"), p.stderr
        again = json.loads(run_cli(*push, "--json").stdout)
        assert again["previous"] == again["digest"] == p.stdout.strip()
        fams = _scrape_until(
            port,
            lambda f: (
                _value(f, "policylib_act_latency_seconds", "policylib_act_latency_seconds_count", robot="m1") == 40
            ),
        )
    finally:
        stop_server(proc)
    hist = "policylib_act_latency_seconds"
    assert _value(fams, hist, hist + "_count", robot="m1") == 40
    assert _value(fams, hist, hist + "_bucket", robot="m1", le="+Inf") == 40
    assert 0 < _value(fams, hist, hist + "_sum", robot="m1") < 40 * 1.0
    assert _value(fams, hist, hist + "_count", robot="m2") == 0
    req = "policylib_requests"
    assert _value(fams, req, req + "_total", robot="m1", endpoint="act", outcome="ok") == 40
    assert _value(fams, req, req + "_total", robot="m1", endpoint="select", outcome="ok") == 2
    assert _value(fams, req, req + "_total", robot="m1", endpoint="select", outcome="error") == 1
    assert _value(fams, req, req + "_total", robot="m1", endpoint="adapters/add", outcome="ok") == 3
    assert _value(fams, req, req + "_total", robot="m2", endpoint="act", outcome="ok") == 0
    codes = {s.labels["code"]: s.value for s in fams["policylib_errors"] if s.labels["robot"] == "m1"}
    assert sum(codes.values()) == 1 and "unknown_task" in codes, codes
    cache = "policylib_select_cache"
    assert _value(fams, cache, cache + "_total", robot="m1", result="hit") >= 1
    info = [s.labels for s in fams["policylib_active_adapter_info"] if s.labels["robot"] == "m1"]
    assert info == [{"robot": "m1", "task": TASKS[0], "adapter": lib.adapters[TASKS[0]], "base": lib.base}]
    assert _value(fams, "policylib_adapter_cache_adapters", "policylib_adapter_cache_adapters") >= 3
    assert _value(fams, "policylib_adapter_cache_bytes", "policylib_adapter_cache_bytes") > 0


def test_a_busy_metrics_port_is_one_clear_error(lib):
    from policylib.serve.metrics import ServerMetrics
    from policylib.serve.server import PolicyServer

    server = PolicyServer(lib.store_dir, robot="busy")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        with pytest.raises(NetworkError, match=rf"--metrics-port {taken}: cannot listen on 127.0.0.1:{taken}"):
            ServerMetrics(server, taken, addr="127.0.0.1").start()
    from policylib.errors import ConfigError

    with pytest.raises(ConfigError, match="not a TCP port"):
        ServerMetrics(server, 70000)
    server.fleet.close()


def _dashboard_metrics() -> set[str]:
    import json
    import re
    from pathlib import Path

    doc = json.loads((Path(__file__).resolve().parents[1] / "docker" / "grafana-dashboard.json").read_text())
    exprs = [t["expr"] for p in doc["panels"] for t in p["targets"]] + [v["query"] for v in doc["templating"]["list"]]
    return {m for e in exprs for m in re.findall(r"policylib_[a-z_]+", e)}


def test_the_dashboard_and_compose_ask_for_what_the_server_serves(lib):
    """Every metric docker/grafana-dashboard.json queries is one the server exposes, and docker's
    Prometheus scrapes the port compose gives `serve --metrics-port`."""
    from pathlib import Path

    import yaml
    from prometheus_client import generate_latest
    from prometheus_client.parser import text_string_to_metric_families

    from policylib.serve.metrics import ServerMetrics
    from policylib.serve.server import PolicyServer

    server = PolicyServer(lib.store_dir, robot="dash")
    try:
        from prometheus_client import CollectorRegistry

        reg = CollectorRegistry(auto_describe=False)
        reg.register(ServerMetrics(server, 0))
        text = generate_latest(reg).decode()
    finally:
        server.fleet.close()
    fams = list(text_string_to_metric_families(text))
    served = {s.name for f in fams for s in f.samples} | {f.name + "_total" for f in fams if f.type == "counter"}
    assert _dashboard_metrics() and _dashboard_metrics() <= served, _dashboard_metrics() - served
    docker = Path(__file__).resolve().parents[1] / "docker"
    compose = yaml.safe_load((docker / "compose.yaml").read_text())
    cmd = compose["services"]["policy-server"]["command"]
    port = cmd[cmd.index("--metrics-port") + 1]
    prom = yaml.safe_load((docker / "prometheus.yml").read_text())
    assert prom["scrape_configs"][0]["static_configs"][0]["targets"] == [f"policy-server:{port}"]
