"""The rate section of ``bench serve`` and the batched-acts figures of ``bench fleet``."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.batching import cpu_per_act_us, cpu_seconds, fleet_targets
from benchmarks.rate import markdown, paced, rate_targets


def _m(p50, p99, n=100):
    return {"p50": p50, "p99": p99, "n": n, "errors": 0}


def _passes(act50, ws50, act0):
    return {
        "default": {
            "0": {"hz": 0.0, "load": 1.0, "rows": {"act": _m(act0, 400), "websocket": _m(200, 300)}},
            "50": {"hz": 50.0, "load": 2.5, "rows": {"act": _m(act50, 900), "websocket": _m(ws50, 1200)}},
        }
    }


def test_rate_targets_and_markdown():
    t = rate_targets(_passes(act50=400, ws50=500, act0=300))
    assert t["p50_vs_websocket_ok"] and t["p99_ok"] and t["vs_back_to_back"] == pytest.approx(4 / 3)
    assert t["vs_back_to_back_ok"]
    t = rate_targets(_passes(act50=700, ws50=500, act0=300))
    assert not t["p50_vs_websocket_ok"] and not t["vs_back_to_back_ok"]
    assert rate_targets({"default": {}}) == {}
    r = {
        "date": "2026-01-01",
        "machine": "m",
        "settings": {"n": 100, "block": 50},
        "passes": _passes(400, 500, 300),
        "targets": rate_targets(_passes(400, 500, 300)),
    }
    text = markdown(r)
    assert "| back to back, p50 / p99 (µs) | 50 Hz, p50 / p99 (µs) |" in text
    assert "| policylib act (`PolicyClient`, as the controller example) | 300 / 400 | 400 / 900 |" in text
    assert "| 1-minute load average at the rate's start | 1.00 | 2.50 |" in text
    assert "act p50 is 1.33x its own back-to-back p50; target <= 1.5x: **met**" in text
    assert "Targets at 50 Hz: not measured" in markdown({**r, "targets": {}})


def test_markdown_orders_the_passes_and_shows_the_layouts():
    passes = _passes(400, 500, 300)
    passes = {"contention": passes["default"], **passes}  # as a record's sorted keys give them
    lay = {"p50": 25.0, "p99": 30.0, "n": 10}
    layout = {k: {"warm": lay, "cold": {**lay, "p50": 160.0}, "bytes": 2**20} for k in ("unmerged", "transposed")}
    warm_ups = {"default": {"act_warm": {"acts": 2500, "warm_ups": 1800}}}
    r = {"date": "d", "machine": "m", "settings": {"n": 1, "block": 1}, "passes": passes, "layout": layout}
    r["warm_ups"] = warm_ups
    text = markdown({**r, "targets": rate_targets(passes)})
    head = next(line for line in text.splitlines() if line.startswith("| path |"))
    assert head.index("| back to back, p50") < head.index("| 50 Hz, p50") < head.index("back to back + 2 CPU-bound")
    assert "| folded, `(in + 1, out)` C-contiguous, `[x; 1] @ M` (served) | 1.00 | 25.0 / 30.0 | 160.0 / 30.0 |" in text
    assert text.index("(served)") < text.index("shared base + low-rank terms")
    assert "(their logs at shutdown): act_warm 1,800 in 2,500 acts." in text


def test_paced_keeps_the_rate_and_counts_errors():
    calls = {"ok": lambda i: i, "bad": lambda i: 1 / 0}
    res = paced(calls, 200.0, n=6, block=3, n_obs=4, warmup=1)
    assert res["ok"]["n"] == 6 and res["ok"]["errors"] == 0
    assert res["bad"] == {"n": 0, "errors": 7}  # the warm-up call and the six timed ones


def test_fleet_targets_and_cpu():
    def one(p99, cpu=None):
        return {"one": {"pooled": {"p99": p99}, "cpu_per_act_us": cpu}}

    lines = fleet_targets({64: one(4000.0, 120.0), 128: one(12000.0)})
    assert "- Act p99 at 64 robots in one process: 4,000 µs; target <= 5,000 µs: **met**." in lines
    assert "- Act p99 at 128 robots in one process: 12,000 µs; target <= 10,000 µs: **not met**." in lines
    assert any("answered): 120 µs; target <= 150 µs: **met**" in x for x in lines)
    lines = fleet_targets({})
    assert sum("not measured in this run" in x for x in lines) == 3
    assert cpu_per_act_us(0.003, 20) == pytest.approx(150.0) and np.isnan(cpu_per_act_us(1.0, 0))
    import os

    assert cpu_seconds([os.getpid()]) > 0 and cpu_seconds([2**22 + 12345]) == 0.0


@pytest.mark.slow
def test_bench_rate_quick(tmp_path):
    from benchmarks.rate import ROW_LABELS, run_rate_bench
    from benchmarks.rate_layout import LAYOUT_LABELS

    out = tmp_path / "benchmarks.md"
    res = run_rate_bench(out, quick=True)
    rows = res["passes"]["default"]["100"]["rows"]
    assert set(rows) == set(ROW_LABELS)  # every path, the act through two clients
    assert all(m["n"] == 40 and m["errors"] == 0 for m in rows.values()), rows
    assert set(res["layout"]) == set(LAYOUT_LABELS)
    text = out.read_text()
    assert "<!-- bench:serve-rate:start -->" in text and "| raw zenoh echo |" in text
    assert "Targets at 50 Hz: not measured in this run." in text  # the quick run has no 50 Hz
