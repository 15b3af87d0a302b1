"""Run records (``runs/**/run.json``) as the report reads them.

A record names its LoRA rank either as ``lora_config: {"r": ...}`` (at the top level or in
``config``) or as the flat key ``rank``; :func:`lora_r` reads both.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from policylib.library.selection import config_name as selection_config_name
from policylib.library.selection import load_run_records
from policylib.lora.config import record_r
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
#: The committed run records of this checkout.
REPO_RUNS = Path(__file__).resolve().parents[2] / "runs"
#: Timestep budget of a fine-tune.
BUDGET = 2_000_000

#: Per (task, configuration): ``runs``, ``solved``, ``failed``, ``in_progress``, ``tts`` (timesteps to
#: success of the solved runs) and ``final`` (final evaluation success rates).
Summary = dict[tuple[str, str], dict[str, Any]]


def load_records(root: Path = Path("runs")) -> list[dict[str, Any]]:
    """Every readable ``run.json`` under ``root`` (sorted by path), each with its path under ``_path``.

    Unreadable records are skipped with a warning (:func:`policylib.library.selection.load_run_records`).
    """
    return load_run_records(root)


def lora_r(record: dict[str, Any]) -> int | None:
    """LoRA ``r`` of a run record: ``lora_config.r`` (top level or in ``config``), else the flat ``rank``.

    :return: ``None`` when the record has neither (not a LoRA run).
    """
    config = record.get("config") or {}
    for holder in (record, config):
        lc = holder.get("lora_config")
        if isinstance(lc, dict) and lc.get("r") is not None:
            return int(lc["r"])
    r = record_r(record)
    return None if r is None else int(r)


def config_name(r: dict[str, Any]) -> str:
    """The configuration of a run record: ``lora-<r>``, ``full``, ``scratch`` or ``base``, with
    ``+<preset>`` for a named recipe (:func:`policylib.library.selection.config_name`)."""
    return selection_config_name(r)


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
