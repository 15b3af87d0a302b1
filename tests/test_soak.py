"""``policylib bench soak`` for 20 s (and one minute with the slow tests): the report's structure, and no bad action executed.

The full soak (``--minutes 60``) is a benchmark; this short one checks that everything runs
at once (server, fail-safe controller on Meta-World, supervisor, trainer, malformed
requests) and that the robot executed no late, stale or non-finite action, and that the
floor (a raw zenoh echo at the soak's rate) is measured and reported. No timing is asserted.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections import Counter

import pytest
from service_helpers import REPO, subprocess_env

from benchmarks.soak import Bucket, Meter
from benchmarks.soak_report import markdown, summarize
from policylib.errors import ConfigError


@pytest.mark.parametrize(
    ("minutes", "buckets"), [(1 / 3, 2), pytest.param(1.0, 3, marks=pytest.mark.slow)], ids=["20s", "1min"]
)
def test_soak(tmp_path, minutes, buckets):
    out = tmp_path / "benchmarks.md"
    args = ["--minutes", f"{minutes:.4f}", "--hz", "50", "--bucket", "10" if buckets == 2 else "20"]
    args += ["--switch-every", "4", "--push-every", "8"]
    args += ["--floor-seconds", "2"]
    proc = subprocess.run(
        [sys.executable, "-m", "policylib", "bench", "soak", *args, "--malformed-every", "0.25", "--out", str(out)],
        cwd=REPO,
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-3000:]
    summary, _, rest = proc.stdout.rpartition("}\n")
    assert "wrote the Soak section" in rest
    res = json.loads(summary + "}")
    ex, tot, rss = res["executed"], res["totals"], res["rss"]
    assert (ex["late"], ex["stale"], ex["nonfinite"]) == (0, 0, 0) and res["targets"]["no_bad_action_executed"]
    assert ex["policy"] > 0 and tot["acts"] >= ex["policy"]
    assert tot["selects"] >= 1 and tot["pushes"] >= 1 and tot["malformed"] >= 1 and tot["episodes"] >= 1
    assert not any(k.startswith(("select_error", "push_error")) for k in tot)  # the disturbers' own requests work
    assert "ok (accepted!)" not in tot["malformed_replies"]  # every malformed request got an error reply
    assert {"bad_request", "bad_obs", "too_large", "unknown_task"} <= set(tot["server_errors"])
    assert set(rss) == {"warmup_s", "at_warmup_mb", "end_mb", "growth_mb", "max_mb"} and rss["max_mb"] > 0
    assert set(res["targets"]) == {
        "no_bad_action_executed",
        "rss_growth_ok",
        "act_p99_ok_every_bucket",
        "worst_act_p99_ms",
    }
    text = out.read_text()
    assert "<!-- bench:soak:start -->" in text and "<!-- bench:soak:end -->" in text and "## Soak" in text
    assert "| from (s) | acts | misses | act p50 ms | act p99 ms | server errors by code |" in text
    assert text.count("\n| ") >= 2 + buckets  # header, separator, one row a bucket
    assert json.loads((tmp_path / "benchmarks" / "soak.json").read_text())["executed"] == ex  # the record
    floor = res["floor"]
    assert floor["hz"] == 50 and floor["seconds"] == 2 and floor["n"] > 0
    assert 0 < floor["p50_ms"] <= floor["p99_ms"] <= floor["max_ms"]
    assert floor["request_bytes"] > 0 and floor["reply_bytes"] > 0
    assert f"{floor['p99_ms']:.3f} ms" in text and f"{floor['max_ms']:.3f} ms" in text  # the floor's figures


def _report(floor: dict | None) -> dict:
    """A report of two buckets from :func:`summarize`, as :func:`benchmarks.soak.run_soak` builds it."""
    meter = Meter(10.0)
    meter.buckets = [Bucket(0.0, acts=3, rtt_s=[0.001, 0.002, 0.003]), Bucket(10.0, acts=2, rtt_s=[0.001, 0.004])]
    meter.buckets.append(Bucket(30.0, acts=1, rtt_s=[0.009]))  # the act in flight when the 30 s run ended
    for b in meter.buckets:
        b.verdicts["ok"] = b.acts
    meter.rss = [(1.0, 100.0), (12.0, 101.0)]
    raw = {
        "meter": meter,
        "executed": Counter(policy=5, episodes=1),
        "tally": Counter(selects=2),
        "malformed_codes": Counter(bad_request=1),
        "deadline_ms": 20.0,
        "failsafe": {"miss_limit": 3, "resume_after": 5},
        "floor": floor,
    }
    cfg = {"minutes": 0.5, "hz": 50.0, "duration_s": 30.0, "bucket_s": 10.0, "switch_every_s": 4.0}
    cfg |= {"push_every_s": 10.0, "malformed_every_s": 0.25, "seed": 0, "cache_mb": 1.0, "warmup_s": 6.0}
    res = summarize(raw, cfg, ["reach-v3", "push-v3"])
    res["machine"] = "a test machine"
    return res


def test_a_bucket_after_the_end_is_not_reported():
    res = _report(None)
    assert [b["start_s"] for b in res["buckets"]] == [0.0, 10.0]
    assert res["targets"]["worst_act_p99_ms"] < 9.0  # the late act's 9 ms is not a bucket's p99


def test_markdown_with_and_without_the_floor():
    floor = {"hz": 50.0, "seconds": 20.0, "p50_ms": 0.912, "p99_ms": 7.884, "max_ms": 9.5, "n": 1000}
    with_floor = _report(floor)
    assert with_floor["floor"] == floor
    text = markdown(with_floor)
    for figure in ("0.912 ms", "7.884 ms", "9.500 ms", "n 1000"):  # the floor's figures, beside the target's
        assert figure in text
    assert "worst 3.970 ms -- **not met**" in text
    without = _report(None)
    assert without["floor"] is None
    text = markdown(without)
    assert "7.884" not in text and "n 1000" not in text
    assert "| from (s) |" in text and "worst 3.970 ms -- **not met**" in text
    assert not math.isnan(without["targets"]["worst_act_p99_ms"])


def test_a_negative_floor_is_refused():
    from benchmarks.soak import run_soak

    with pytest.raises(ConfigError, match="floor_s must be >= 0 seconds"):
        run_soak(0.05, 50.0, None, floor_s=-1.0)
