"""The report's section on the shipped library: each policy's held-out figures, mark and selection.

For every policy of ``library.json``: the early-stopping figure (selected for being high),
each held-out set (:mod:`policylib.report.heldout`) with its seeds and the policylib version
that measured it, the mark against the bar that the pooled held-out interval gives
(:mod:`policylib.library.marks`), and how the shipped file was chosen among the runs of its
configuration (:mod:`policylib.library.selection`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from policylib.errors import AdapterError
from policylib.library import LIBRARY_DIR, read_listing
from policylib.library.marks import HELDOUT_KEYS, mark_of
from policylib.report.heldout import HELDOUT_SECOND_SEED, HELDOUT_SEED
from policylib.spec import EVAL_EPISODES, SUCCESS_THRESHOLD
from policylib.stats import wilson_interval


def _early_stopping_text(entry: dict[str, Any]) -> str:
    """``50/50 [93%, 100%]``: the early-stopping evaluation recorded when the library was built."""
    s = entry.get("eval_success")
    if s is None:
        return "—"
    n = entry.get("eval_episodes") or EVAL_EPISODES
    lo, hi = entry.get("wilson95") or wilson_interval(round(s * n), n)
    return f"{round(s * n)}/{n} [{lo:.1%}, {hi:.1%}]"


def _set_text(h: dict[str, Any] | None) -> str:
    """``193/200 = 96.5% [93.0%, 98.3%] (seeds 20000-20003, 0.2.0)``, or ``not measured``."""
    if not h:
        return "not measured"
    lo, hi = h["wilson95"]
    seeds = str(h.get("seeds", "")).split(",")[0]
    return (
        f"{h['successes']}/{h['episodes']} = {h['success']:.1%} [{lo:.1%}, {hi:.1%}] "
        f"(seeds {seeds}, policylib {h.get('policylib_version', '?')})"
    )


def _selection_text(entry: dict[str, Any]) -> str:
    """How the entry's file was chosen, with the final success range of the runs it was chosen among."""
    sel = entry.get("selection")
    if not sel:
        return "not recorded"
    text = sel["statement"]
    rng = sel.get("final_success_range")
    if rng and sel.get("runs_considered", 0) > 1:
        text += f"; their final evaluations: {rng[0]:.0%} to {rng[1]:.0%}"
    return text + f"; policylib {', '.join(sel.get('policylib_versions') or ['?'])}"


def _intro(bar: float) -> list[str]:
    return [
        "The early-stopping figure is the evaluation at which training stopped (for a run that reached the bar, "
        f"the first of its evaluations to reach {bar:.0%}), on the training run's evaluation seed, so it is "
        "selected for being high. The held-out figures come from `policylib library evaluate`: the policy as the "
        f"server runs it (NumPy actor, deterministic actions) on seeds no training or evaluation during training "
        f"uses, {EVAL_EPISODES} episodes per seed (each of the seed's {EVAL_EPISODES} goals once), success = "
        f'`info["success"]` at any step: set 1 from seed {HELDOUT_SEED:,}, set 2 (`--second`) from seed '
        f"{HELDOUT_SECOND_SEED:,}, independent of set 1. Intervals: 95% Wilson.",
        "",
        f"The mark pools the held-out sets and compares the 95% interval with the {bar:.0%} bar: **at bar** if "
        "its lower bound is at or above the bar, **below bar** if its upper bound is below it, **undecided** "
        "otherwise. `reached_bar` in `library.json` is false exactly for a policy below the bar; selecting one "
        "still works, and `library list`, `adapters show`, the server's start-up log, its select reply and "
        "`status` name the figure.",
        "",
    ]


def heldout_lines(library: Path = LIBRARY_DIR) -> list[str]:
    """The markdown section of a library's held-out figures, marks and selections.

    :param library: library directory (default: the shipped one).
    :return: the section's lines (a note instead of the tables when there is no listing).
    """
    lines = ["## Shipped library: held-out evaluation", ""]
    try:
        listing = read_listing(library)
    except AdapterError as e:
        return [*lines, f"No library listing: {e}."]
    bar = float(listing.get("success_bar", SUCCESS_THRESHOLD))
    lines += _intro(bar)
    lines += [
        "| policy | task | early stopping [95%] | held-out set 1 [95%] | held-out set 2 [95%] "
        "| pooled held-out [95%] | mark |",
        "|---|---|---|---|---|---|---|",
    ]
    rows = [("base", listing["base"]["task"], listing["base"])]
    rows += [(f"adapter r{e.get('r')}", task, e) for task, e in listing.get("tasks", {}).items()]
    for kind, task, e in rows:
        m = mark_of(e, bar)
        pooled = m.figure().removeprefix("held-out ") if m.episodes else "not measured"
        sets = " | ".join(_set_text(e.get(k)) for k in HELDOUT_KEYS)
        lines.append(f"| {kind} | {task} | {_early_stopping_text(e)} | {sets} | {pooled} | **{m.verdict}** |")
    tasks = listing.get("tasks", {})
    if tasks:
        lines += [
            "",
            "How each shipped file was chosen (recounted from the run records; a file that is the best of N "
            "runs says nothing about how often its configuration reaches the bar: the fine-tune table does):",
            "",
            "| task | configuration | chosen run | selection |",
            "|---|---|---|---|",
        ]
        for task, e in tasks.items():
            sel = e.get("selection") or {}
            lines.append(f"| {task} | {sel.get('config', '—')} | `{e.get('run', '—')}` | {_selection_text(e)} |")
        rule = next((e["selection"]["rule"] for e in tasks.values() if e.get("selection")), None)
        if rule:
            lines += ["", f"Selection rule: {rule}."]
    return lines
