"""`policylib bench serve` runs end to end on a small scale (no timing is asserted)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from typer.testing import CliRunner

from benchmarks.load import CpuLoad
from benchmarks.peers import GrpcPeer, WebsocketPeer, packb, unpackb
from benchmarks.serve import QUICK, run_serve_bench
from benchmarks.serve_load import CONDITIONS, LOAD_ROWS, interleaved
from benchmarks.serve_wire import MTLS_ROW
from policylib.cli.app import app
from policylib.errors import ServiceTimeout
from policylib.exitcodes import EXIT_USAGE
from policylib.serve.zconfig import free_port


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def _section(text: str, name: str) -> str:
    start, end = f"<!-- bench:{name}:start -->", f"<!-- bench:{name}:end -->"
    assert text.count(start) == 1 and text.count(end) == 1, name
    return text[text.index(start) : text.index(end)]


@pytest.mark.slow  # its load pass runs CPU-bound processes beside the other tests
def test_bench_serve_small(tmp_path):
    md = tmp_path / "benchmarks.md"
    md.write_text("# Benchmarks\n\nkept text\n")
    res = run_serve_bench(md, **QUICK)
    text = md.read_text()
    assert "kept text" in text and "## Serve\n" in text and "## Serve under load" in text
    serve, load_md = _section(text, "serve"), _section(text, "serve-load")
    assert serve.count("\n| ") >= 10
    assert load_md.count("\n| ") == 2 + len(LOAD_ROWS)  # header, separator, one row per path (both conditions)
    # the records the sections are rendered from
    for name in ("serve", "serve-load"):
        record = json.loads((tmp_path / "benchmarks" / f"{name}.json").read_text())
        assert record["wire"]["act"]["n"] == res["wire"]["act"]["n"] == 200
        assert "/tmp/" not in json.dumps(record)
    load = res["load"]
    for cond in CONDITIONS:  # every path measured idle and loaded, without a failed request
        for row in LOAD_ROWS:
            if row.name in load["unavailable"]:  # a niceness or SCHED_FIFO this user may not set
                assert row.name.startswith(("act_nice", "act_fifo"))
                continue
            assert load[cond][row.name]["n"] == QUICK["n"], (cond, row.name)
            assert load[cond]["client_errors"][row.name] == 0 and load["server_errors"][row.name] == 0
    assert len(load["load_pids"]) == len(os.sched_getaffinity(0)) and load["load_running"] == []
    assert all(_gone(pid) for pid in load["load_pids"])  # the busy loops are terminated and joined
    assert {"idle_act_vs_websocket_p50_ok", "loaded_act_vs_echo_p99_ok", "idle_act_p99_ok"} <= set(load["targets"])
    assert {"idle_echo_vs_websocket_echo_p50", "loaded_echo_vs_websocket_echo_p50"} <= set(load["targets"])
    w = res["wire"]
    for row in ("echo", "echo_poll", "act", "act_block"):  # every row measured, each server reporting its own time
        assert w[row]["n"] == 200 and w[f"server_{row}_us"]["n"] > 0
        assert w[row]["p50"] <= w[row]["p99"]
    assert w["server_act_errors"] == 0 and w["server_act_block_errors"] == 0
    assert w["echo_cpoll"]["n"] == 200 and w["act_cpoll"]["n"] == 200  # the clients polling for their replies
    # the act over mutual TLS with ACLs, interleaved with the others: every request answered, no server error
    assert w[MTLS_ROW]["n"] == 200 and w[f"server_{MTLS_ROW}_us"]["n"] > 0 and w[f"server_{MTLS_ROW}_errors"] == 0
    assert w[f"{MTLS_ROW}_poll_us"] == w["act_poll_us"]  # the act row's polling
    cc = res["check_cost"]  # the finite-action check's cost: the shipped act against the same act without it
    assert cc["checked"]["n"] == 200 and cc["unchecked"]["n"] == 200 and len(cc["block_diff_us"]) == 10
    assert cc["noise_us"] > 0  # ten blocks' p50s of real round trips are never all equal
    assert res["targets"]["check_cost_within_noise_ok"] == (abs(cc["diff_us"]) <= cc["noise_us"])
    assert {"check_cost_us", "check_cost_fraction"} <= set(res["targets"])
    # the shipped act and the polling echo picked the same window; the blocking rows never poll
    assert w["act_poll_us"] == w["echo_poll_poll_us"] and w["act_block_poll_us"] == 0 and w["echo_poll_us"] == 0
    assert set(res["inproc"]) == {"merged", "unmerged", "gaps"}
    assert set(res["stalls"]) == {str(c) for c in os.sched_getaffinity(0)}
    for v in res["stalls"].values():  # a stall is a gap over 200 µs; the time lost is at most count x longest
        assert (v["max_ms"] > 0.2) if v["per_s"] > 0 else (v["max_ms"] == 0 and v["lost"] == 0)
        assert v["lost"] <= v["per_s"] * v["max_ms"] * 1e-3 * (1 + 1e-9)
    q = res["wire_qos"]
    assert ("unavailable" in q) or q["act"]["n"] == 200
    pq = res["wire_pinned"]
    assert ("unavailable" in pq) or (pq["act"]["n"] == 200 and pq["server_act_errors"] == 0)
    assert ("unavailable" in pq) or (pq[MTLS_ROW]["n"] == 200 and pq[f"server_{MTLS_ROW}_errors"] == 0)
    if "unavailable" not in pq:  # pinned to one CPU: serve's default does not poll there
        assert pq["act_poll_us"] == 0 and pq["echo_poll_poll_us"] == 0
    for key in (
        "act_vs_echo",
        "act_vs_echo_poll",
        "block_vs_echo",
        "cpoll_vs_echo",
        "cpoll_vs_echo_cpoll",
        "mtls_vs_act",
        "cached_speedup",
        "cold_speedup",
    ):
        assert res["targets"][key] > 0
    mem = res["memory"]["adapters"]  # resident memory measured with 0 and 10 small adapters held
    assert [m["count"] for m in mem] == list(QUICK["mem_counts"]) and mem[-1]["tensor_bytes"] > mem[0]["tensor_bytes"]
    assert all(m["rss_after"] > 0 for m in mem)


def test_cpu_load_stops_its_loops():
    with CpuLoad(max_s=60) as load:
        assert len(load.running()) == len(load.cpus) > 0
    assert load.running() == [] and all(_gone(pid) for pid in load.pids)


def test_cpu_load_stops_on_error():
    load = CpuLoad(max_s=60)
    with pytest.raises(RuntimeError, match="inside"), load:
        raise RuntimeError("inside the loaded block")
    assert load.pids and all(_gone(pid) for pid in load.pids)


def test_peer_arrays_round_trip():
    obs = np.arange(39, dtype=np.float32)
    back = unpackb(packb({"obs": obs, "k": np.float32(2.5)}))
    assert back["obs"].dtype == np.float32 and np.array_equal(back["obs"], obs) and back["k"] == 2.5


def test_peers_without_a_server_time_out():
    port = free_port()
    with pytest.raises(ServiceTimeout, match="no gRPC server"):
        GrpcPeer(port, timeout=0.5)
    with pytest.raises(ServiceTimeout, match="no websocket server"):
        WebsocketPeer(port, timeout=0.5)


def test_interleaved_counts_failed_calls():
    def flaky(i: int) -> int:
        if i == 3:
            raise ValueError("no")
        return i

    lat, errors = interleaved({"a": lambda i: i, "b": flaky}, n=25, block=10, n_obs=5, warmup=0)
    assert len(lat["a"]) == 25 and errors == {"a": 0, "b": 5} and len(lat["b"]) == 20


def test_bench_serve_cli_rejects_a_bad_section(tmp_path):
    res = CliRunner().invoke(app, ["bench", "serve", "--only", "wire", "--out", str(tmp_path / "b.md")])
    assert res.exit_code == EXIT_USAGE and "--only must be all, load or rate" in res.stderr
    assert not (tmp_path / "b.md").exists()
