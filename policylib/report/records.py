"""Run records (``runs/**/run.json``) as the report reads them: loaded by
:func:`policylib.library.selection.load_run_records`, named by their configuration with
:func:`policylib.library.selection.config_name`.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from typing import Any

import numpy as np

from policylib.library.selection import config_name
from policylib.stats import wilson_interval

logger = logging.getLogger(__name__)

#: The paper's six tasks, in its order.
PAPER_TASKS = [
    "basketball-v3",
    "peg-unplug-side-v3",
    "button-press-topdown-wall-v3",
    "hammer-v3",
    "drawer-open-v3",
    "window-open-v3",
]
#: Runs per configuration in the paper.
PAPER_RUNS_PER_CONFIG = 100
#: Timestep budget of a fine-tune.
BUDGET = 2_000_000

#: Per (task, configuration): ``runs``, ``solved``, ``failed``, ``in_progress``, ``tts`` (timesteps to
#: success of the solved runs) and ``final`` (final evaluation success rates).
Summary = dict[tuple[str, str], dict[str, Any]]


def wilson95(final_eval: dict[str, Any]) -> tuple[float | None, float | None]:
    """95% Wilson interval of a final evaluation (from its counts; the recorded one without counts)."""
    k, n = final_eval.get("successes"), final_eval.get("episodes")
    if isinstance(k, int) and isinstance(n, int) and n > 0:
        return wilson_interval(k, n)
    lo, hi = final_eval.get("wilson95") or (None, None)
    return lo, hi


def summarize(records: list[dict[str, Any]]) -> Summary:
    """Per (task, config): finished runs, successes, failures, timesteps-to-success."""
    out: dict[tuple[str, str], dict[str, Any]] = defaultdict(
        lambda: {"runs": 0, "solved": 0, "failed": 0, "in_progress": 0, "tts": [], "final": []}
    )
    for r in records:
        if r["mode"] == "base":
            continue
        s = out[(r["task"], config_name(r))]
        if r["status"] == "interrupted":
            s["in_progress"] += 1
            continue
        s["runs"] += 1
        if r["timesteps_to_success"] is not None:
            s["solved"] += 1
            s["tts"].append(r["timesteps_to_success"])
        else:
            s["failed"] += 1
        if r.get("final_eval"):
            s["final"].append(r["final_eval"]["success_rate"])
    return dict(out)


def mean_curve(records: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """Mean eval success over runs at every evaluated timestep (the paper's success figure).

    A run contributes its latest evaluation at or before each timestep; after its last
    evaluation (early stop at the bar, or the budget) it keeps that value. Before its first
    evaluation it counts as 0.
    """
    xs = np.asarray(sorted({p["timesteps"] for r in records for p in r["eval_curve"]}), dtype=np.int64)
    ys = np.zeros(len(xs))
    for r in records:
        ts = np.asarray([p["timesteps"] for p in r["eval_curve"]], dtype=np.int64)
        vs = np.asarray([p["success_rate"] for p in r["eval_curve"]], dtype=float)
        idx = np.searchsorted(ts, xs, side="right") - 1
        ys += np.where(idx >= 0, vs[np.clip(idx, 0, None)], 0.0) if len(ts) else 0.0
    return xs, ys / max(1, len(records))
