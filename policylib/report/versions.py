"""The policylib versions behind each configuration of the run records, and whether they mix.

A configuration whose runs were trained by several policylib versions may mix two ways of
training. The records cannot say what changed in the code, but they do say what each run
was trained with, so for every configuration the report states its versions, the solved
runs of each version (with a 95% interval), and the learning settings the records show to
differ between the versions (hyperparameters, rollout backend, evaluation cadence and
screen, budget, LoRA scaling and targets). A setting a version did not record is
``not recorded``.
"""

from __future__ import annotations

import json
from collections import defaultdict
from typing import Any

from policylib.library.selection import config_name
from policylib.lora.config import record_r
from policylib.report.findings import AGREES, Counts, greater
from policylib.spec import PAPER_LORA_TARGETS

_UNRECORDED = "not recorded"


def learning_settings(record: dict[str, Any]) -> dict[str, str]:
    """The settings of a run record that can change what it learns, each as comparable text."""
    cfg = record.get("config") or {}
    lc = record.get("lora_config") or cfg.get("lora_config")
    out = {
        "hyperparameters": json.dumps(record.get("hyperparameters"), sort_keys=True),
        "rollout backend": str(cfg.get("rollout", _UNRECORDED)),
        "evaluation interval": str(cfg.get("eval_every", _UNRECORDED)),
        "evaluation episodes": str(cfg.get("eval_episodes", _UNRECORDED)),
        "evaluation screen": str(cfg.get("eval_screen", _UNRECORDED)),
        "budget": str(record.get("budget", cfg.get("timesteps"))),
        "success threshold": str(record.get("success_threshold", cfg.get("success_threshold"))),
    }
    if record.get("mode") == "lora":
        if isinstance(lc, dict):
            scaling, targets = lc["lora_alpha"] / lc["r"], lc["target_modules"]
        else:
            scaling = 1.0 if cfg.get("lora_alpha") is None else cfg["lora_alpha"] / record_r(record)
            targets = cfg.get("lora_targets") or list(PAPER_LORA_TARGETS)
        out["LoRA scaling"] = f"{scaling:g}"
        out["LoRA targets"] = ",".join(targets)
    return out


def versions_by_config(records: list[dict[str, Any]]) -> dict[tuple[str, str], dict[str, list[dict[str, Any]]]]:
    """Finished fine-tune records per (task, configuration) and policylib version."""
    out: dict[tuple[str, str], dict[str, list[dict[str, Any]]]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        if r["mode"] == "base" or r.get("status") == "interrupted":
            continue
        out[(r["task"], config_name(r))][str(r.get("policylib_version", "unknown"))].append(r)
    return {k: dict(v) for k, v in out.items()}


def _differences(by_version: dict[str, list[dict[str, Any]]]) -> list[str]:
    """The learning settings whose values differ between the versions of one configuration."""
    values: dict[str, dict[str, set[str]]] = defaultdict(lambda: defaultdict(set))
    for version, recs in by_version.items():
        for r in recs:
            for k, v in learning_settings(r).items():
                values[k][version].add(v)
    out = []
    for k, per in values.items():
        if len({frozenset(v) for v in per.values()}) > 1:
            shown = "; ".join(
                f"{ver}: {', '.join(sorted(v)) if k != 'hyperparameters' else f'{len(v)} set(s)'}"
                for ver, v in sorted(per.items())
            )
            out.append(f"{k} ({shown})")
    return out


def version_text(by_version: dict[str, list[dict[str, Any]]]) -> str:
    """``0.1.0, 0.2.0 (mixed)`` for the fine-tune table."""
    vs = sorted(by_version)
    return ", ".join(vs) + (" (mixed)" if len(vs) > 1 else "")


def version_lines(records: list[dict[str, Any]]) -> list[str]:
    """The report's section on the policylib versions behind each configuration."""
    table = versions_by_config(records)
    mixed = {k: v for k, v in sorted(table.items()) if len(v) > 1}
    lines = [
        "### policylib versions behind each configuration",
        "",
        f"{len(mixed)} of the {len(table)} configurations (task x configuration) mix runs of several policylib "
        "versions. For each, the solved runs per version (solved/finished [95% Wilson]) and the learning settings "
        "the records show to differ between its versions; the records cannot show a change inside the code "
        "(`policylib.train.config`: both rollout backends sample the same actions). The tables above pool the "
        "versions; the last column says whether the per-version intervals separate (then the versions' runs "
        "should not be pooled) or overlap.",
        "",
    ]
    if not mixed:
        return lines[:-2] + [lines[-2].split(".")[0] + "."]
    lines += [
        "| task | config | per version | settings that differ between versions | intervals |",
        "|---|---|---|---|---|",
    ]
    for (task, config), by_version in mixed.items():
        counts = {
            v: Counts(sum(r.get("timesteps_to_success") is not None for r in rs), len(rs))
            for v, rs in sorted(by_version.items())
        }
        per = "; ".join(f"{v}: {c.text()}" for v, c in counts.items())
        diffs = _differences(by_version)
        apart = any(greater(a, b) == AGREES for a in counts.values() for b in counts.values() if a is not b)
        lines.append(
            f"| {task} | {config} | {per} | {'; '.join(diffs) or 'none recorded'} "
            f"| {'**separate**' if apart else 'overlap'} |"
        )
    return lines
