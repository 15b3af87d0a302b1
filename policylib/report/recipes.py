"""The report's section on the recipe experiment: each named preset against the paper's configuration.

A preset (:mod:`policylib.train.presets`) is a candidate cause of unreliable LoRA fine-tunes.
Its runs are the configuration ``lora-<r>+<preset>``; the comparison is the paper's
``lora-<r>`` on the same tasks and seeds. Each row states both solved fractions with 95%
Wilson intervals and a conclusion that follows from the intervals alone (as the findings do).
"""

from __future__ import annotations

from typing import Any

from policylib.library.selection import config_name
from policylib.report.findings import AGREES, DISAGREES, Counts, greater

#: The target of the recipe: solved runs out of five at r=8 on both hard tasks.
TARGET = (
    "at r=8, at least 4 of 5 seeds reach the bar on basketball and peg-unplug-side within 2M steps, and the adapters "
    "shipped from the recipe clear the bar on held-out seeds (interval lower bound >= 95%, point estimate >= 98%)"
)


def _finished(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [r for r in records if r["mode"] != "base" and r.get("status") != "interrupted"]


def _solved(rs: list[dict[str, Any]]) -> Counts:
    return Counts(sum(r.get("timesteps_to_success") is not None for r in rs), len(rs))


def _conclusion(preset: Counts, paper: Counts) -> str:
    if not preset.runs:
        return "no finished run yet"
    if not paper.runs:
        return "no run of the paper's configuration on these seeds"
    v = greater(preset, paper)
    if v == AGREES:
        return "**better**: its interval lies above the paper configuration's"
    if greater(paper, preset) == AGREES or v == DISAGREES:
        return "**worse**: its interval lies below the paper configuration's"
    return "not distinguishable yet: the intervals overlap"


def _not_run_lines() -> list[str]:
    """The section before any preset run: the presets and what each changes."""
    from policylib.train.presets import load_presets

    return [
        "## Recipe experiment: named presets against the paper's configuration",
        "",
        f"Target: {TARGET}. No run of a preset yet; `policylib sweep runs/plans/recipe.yaml` trains each preset of "
        "`policylib/train/presets.yml` on seeds 0-2 of basketball-v3 and peg-unplug-side-v3 at r=8:",
        "",
        *[f"- `{name}`: {p.about}" for name, p in load_presets().items()],
    ]


def recipe_lines(records: list[dict[str, Any]]) -> list[str]:
    """The markdown lines of the recipe section (the list of presets when no record names one)."""
    fin = _finished(records)
    by: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in fin:
        by.setdefault((r["task"], config_name(r)), []).append(r)
    rows = sorted(k for k in by if "+" in k[1])
    if not rows:
        return _not_run_lines()
    lines = [
        "## Recipe experiment: named presets against the paper's configuration",
        "",
        f"Target: {TARGET}. Each preset of `policylib/train/presets.yml` changes one thing in the paper's "
        "configuration (`runs/plans/recipe.yaml` runs them); its runs are compared with the paper's configuration "
        "on the same tasks and seeds. solved/finished [95% Wilson].",
        "",
        "| task | preset | preset runs | paper configuration, same seeds | conclusion |",
        "|---|---|---|---|---|",
    ]
    for task, config in rows:
        base_config, preset = config.split("+", 1)
        runs = by[(task, config)]
        seeds = {r["seed"] for r in runs}
        paper = [r for r in by.get((task, base_config), []) if r["seed"] in seeds]
        p, q = _solved(runs), _solved(paper)
        lines.append(f"| {task} | {preset} ({base_config}) | {p.text()} | {q.text()} | {_conclusion(p, q)} |")
    return lines
