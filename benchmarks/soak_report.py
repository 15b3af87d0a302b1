"""The soak's report: per-bucket rows, the RSS growth after the warm-up, the audit, the targets, markdown.

:func:`summarize` turns what :func:`benchmarks.soak.run_soak` measured into the report;
:func:`markdown` renders the ``soak`` section of ``docs/benchmarks.md``.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

from benchmarks.common import md_table, met

#: the targets
RSS_GROWTH_MB = 5.0
ACT_P99_MS = 2.0


def rss_growth(samples: list[tuple[float, float]], warmup_s: float) -> dict[str, float]:
    """The server's RSS from the end of the warm-up to the end of the run.

    :param samples: ``(seconds since start, MiB)``, in time order.
    :param warmup_s: where the warm-up ends.
    :return: ``warmup_s``, ``at_warmup_mb``, ``end_mb``, ``growth_mb``, ``max_mb`` (NaN when unknown).
    """
    good = [(t, mb) for t, mb in samples if not math.isnan(mb)]
    after = [mb for t, mb in good if t >= warmup_s]
    start = after[0] if after else math.nan
    end = after[-1] if after else math.nan
    return {
        "warmup_s": warmup_s,
        "at_warmup_mb": start,
        "end_mb": end,
        "growth_mb": end - start,
        "max_mb": max((mb for _, mb in good), default=math.nan),
    }


def summarize(raw: dict[str, Any], cfg: dict[str, Any], tasks: list[str]) -> dict[str, Any]:
    """The soak's report from what it measured.

    :param raw: from :func:`benchmarks.soak._soak` (``meter``, ``executed``, ``tally``, ``floor``, ...).
    :param cfg: the run's settings.
    :param tasks: the tasks switched between.
    :return: ``config``, ``buckets``, ``executed``, ``rss``, ``totals``, ``targets``, and ``floor`` (from
        :func:`benchmarks.soak_floor.measure_floor`; ``None`` when it was skipped).
    """
    meter, executed = raw["meter"], raw["executed"]
    # a bucket that starts when the run ends holds only the last act in flight: not a minute of the run
    buckets = [b.row(i) for i, b in enumerate(meter.buckets) if b.start_s < cfg["duration_s"]]
    rss = rss_growth(meter.rss, cfg["warmup_s"])
    bad = {k: int(executed.get(k, 0)) for k in ("late", "stale", "nonfinite")}
    p99s = [b["act_p99_ms"] for b in buckets if not math.isnan(b["act_p99_ms"])]
    totals = {
        "acts": sum(b["acts"] for b in buckets),
        "misses": sum(b["misses"] for b in buckets),
        "safe_stops": sum(b["safe_stops"] for b in buckets),
        "server_errors": dict(sum((Counter(b["errors"]) for b in buckets), Counter())),
        **{k: int(v) for k, v in raw["tally"].items()},
        "malformed_replies": dict(raw["malformed_codes"]),
        "episodes": int(executed.get("episodes", 0)),
        "interrupted": int(executed.get("interrupted", 0)),
    }
    return {
        "config": {**cfg, "tasks": tasks, "deadline_ms": raw["deadline_ms"], **raw["failsafe"]},
        "buckets": buckets,
        "executed": {"policy": int(executed.get("policy", 0)), "fallback": int(executed.get("fallback", 0)), **bad},
        "rss": rss,
        "totals": totals,
        "floor": raw.get("floor"),
        "targets": {
            "no_bad_action_executed": not any(bad.values()),
            "rss_growth_ok": bool(rss["growth_mb"] < RSS_GROWTH_MB),
            "act_p99_ok_every_bucket": bool(p99s) and max(p99s) < ACT_P99_MS,
            "worst_act_p99_ms": max(p99s, default=math.nan),
        },
    }


def _codes(d: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(d.items())) or "-"


def floor_lines(floor: dict[str, Any] | None) -> tuple[list[str], str]:
    """The floor's paragraph (with its blank line) and the clause for the act-p99 target; nothing when skipped."""
    if not floor:
        return [], ""
    text = (
        "Floor, measured before the soak on the same machine: a raw zenoh-python query/reply echo (same payload "
        f"sizes, no policy) at {floor['hz']:g} Hz with the controller's reply polling, {floor['seconds']:g} s: "
        f"p50 {floor['p50_ms']:.3f} ms, p99 {floor['p99_ms']:.3f} ms, max {floor['max_ms']:.3f} ms (n {floor['n']})."
    )
    return [text, ""], f" (the raw echo at the same rate: p99 {floor['p99_ms']:.3f} ms)"


def markdown(res: dict[str, Any]) -> str:
    """The ``soak`` section of ``docs/benchmarks.md``."""
    c, t, rss, ex, tot = res["config"], res["targets"], res["rss"], res["executed"], res["totals"]
    floor, floor_clause = floor_lines(res.get("floor"))
    rows = [
        (
            f"{b['start_s']:g}",
            b["acts"],
            b["misses"],
            f"{b['act_p50_ms']:.3f}",
            f"{b['act_p99_ms']:.3f}",
            _codes(b["errors"]),
            b["safe_stops"],
            f"{b['server_rss_mb']:.1f}",
        )
        for b in res["buckets"]
    ]
    header = [
        "from (s)",
        "acts",
        "misses",
        "act p50 ms",
        "act p99 ms",
        "server errors by code",
        "safe stops",
        "RSS MiB",
    ]
    lines = [
        f"`policylib bench soak --minutes {c['minutes']:g} --hz {c['hz']:g}`: {c['duration_s']:g} s on loopback. "
        f"The fail-safe controller at {c['hz']:g} Hz (deadline {c['deadline_ms']:g} ms, SAFE_STOP after "
        f"{c['miss_limit']} misses, resume after {c['resume_after']} good replies) on a real Meta-World env "
        f"following the active task; a supervisor switching between {len(c['tasks'])} tasks every "
        f"{c['switch_every_s']:g} s; a trainer pushing a new adapter every {c['push_every_s']:g} s; a malformed "
        f"request every {c['malformed_every_s']:g} s; `policylib serve` in its own process with a {c['cache_mb']:g} MiB "
        "adapter cache. act: the controller's round trip. Buckets of "
        f"{c['bucket_s']:g} s.",
        "",
        f"Machine: {res['machine']}.",
        "",
        *floor,
        *md_table(header, rows, align="lrrrrlrr"),
        "",
        f"- executed: {ex['policy']} policy actions and {ex['fallback']} fallbacks; late {ex['late']}, stale "
        f"{ex['stale']}, non-finite {ex['nonfinite']} -- {met(t['no_bad_action_executed'])}",
        f"- server RSS after the warm-up ({rss['warmup_s']:g} s): {rss['at_warmup_mb']:.1f} -> {rss['end_mb']:.1f} "
        f"MiB, growth {rss['growth_mb']:+.2f} MiB (target < {RSS_GROWTH_MB:g}) -- {met(t['rss_growth_ok'])}; "
        f"max {rss['max_mb']:.1f} MiB",
        f"- act p99 under {ACT_P99_MS:g} ms in every bucket: worst {t['worst_act_p99_ms']:.3f} ms -- "
        f"{met(t['act_p99_ok_every_bucket'])}{floor_clause}",
        f"- {tot['acts']} acts, {tot['misses']} misses, {tot['safe_stops']} safe stops; {tot.get('selects', 0)} "
        f"selects, {tot.get('pushes', 0)} pushes, {tot.get('malformed', 0)} malformed requests (replies: "
        f"{_codes(tot['malformed_replies'])}); {tot['episodes']} episodes, {tot['interrupted']} interrupted by a "
        "switch",
    ]
    return "\n".join(lines)
