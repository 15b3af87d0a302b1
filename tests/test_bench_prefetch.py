"""`policylib bench prefetch` runs end to end on a small scale (no timing is asserted)."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from benchmarks.prefetch import run_prefetch_bench
from benchmarks.render import record_path
from policylib.cli.app import app


def test_bench_prefetch_small(tmp_path):
    md = tmp_path / "benchmarks.md"
    res = run_prefetch_bench(md, sources=("local",), steps=2, rounds=1, duration_s=0.05)
    (local,) = res["results"]
    assert [s["cached"] for s in local["cold"]] == [False, False]  # never loaded, no prefetch
    assert [(s["cached"], s["prefetch"]) for s in local["plan"]] == [(True, "loaded"), (True, None)]
    assert all(s["round_trip_ms"] >= s["select_ms"] > 0 for s in local["cold"] + local["plan"])
    record = json.loads(record_path(md, "prefetch").read_text())
    assert record["results"] == json.loads(json.dumps(res["results"]))
    text = md.read_text()
    assert "## Prefetch: switches inside a plan" in text and "| local | 2 + 2 |" in text and "0/2 / 2/2" in text


def test_bench_prefetch_refuses_an_unknown_source(tmp_path):
    with pytest.raises(ValueError, match=r"unknown source\(s\) \['disk'\]; expected local, registry"):
        run_prefetch_bench(tmp_path / "b.md", sources=("disk",))
    out = CliRunner().invoke(app, ["bench", "prefetch", "--source", "disk", "--out", str(tmp_path / "b.md")])
    assert out.exit_code == 2 and "--source must be one of local, registry, got disk" in out.output
    assert not (tmp_path / "b.md").exists()
