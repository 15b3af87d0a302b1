"""The paper's stated findings, each decided from 95% intervals on our runs' solved fractions.

Every configuration's solved fraction (runs that reached the bar / finished runs) gets a 95%
Wilson interval (:func:`policylib.stats.wilson_interval`). A finding is a claim about those
fractions, and its verdict follows from the intervals alone:

- a claim ``fraction >= p``: **agrees** if the interval's lower bound is at least ``p``,
  **disagrees** if its upper bound is below ``p``, **undecided** otherwise (the interval
  overlaps the claim);
- a claim ``fraction of A > fraction of B``: **agrees** if A's lower bound is above B's upper
  bound, **disagrees** if B's lower bound is above A's upper bound, **undecided** when the
  intervals overlap (non-overlap of two 95% intervals is a conservative test);
- a finding made of several such comparisons disagrees if one of them disagrees, agrees if
  all agree, and is undecided otherwise. With no finished run at all it is **not run**.

Each row states the comparison that decides it.
"""

from __future__ import annotations

from typing import NamedTuple

from policylib.report.records import Summary
from policylib.stats import wilson_interval

#: The tasks the paper calls easier (rank 1 suffices).
EASY_TASKS = ["button-press-topdown-wall-v3", "hammer-v3", "drawer-open-v3", "window-open-v3"]
#: The tasks the paper calls harder.
HARD_TASKS = ["basketball-v3", "peg-unplug-side-v3"]
LORA_CONFIGS = ("lora-1", "lora-2", "lora-4", "lora-8", "lora-12")
#: The ranks of "a rank of about 2 to 8".
MID_RANKS = ("lora-2", "lora-4", "lora-8")
#: "Consistently reaches the bar", as a solved fraction.
CONSISTENT = 0.9
#: "A high failure rate", as a failed fraction (exceeded).
HIGH_FAILURE = 0.5

AGREES, DISAGREES, UNDECIDED, NOT_RUN = "agrees", "disagrees", "undecided", "not run"


class Finding(NamedTuple):
    """One row of the findings table."""

    claim: str
    ours: str
    decided_by: str
    verdict: str


class Counts(NamedTuple):
    """Solved and finished runs of one configuration, or of several pooled."""

    solved: int
    runs: int

    @property
    def interval(self) -> tuple[float, float]:
        """95% Wilson interval of the solved fraction (``(0, 1)`` without runs)."""
        return wilson_interval(self.solved, self.runs)

    def text(self) -> str:
        """``3/5 [23%, 88%]``, or ``not run``."""
        if not self.runs:
            return "not run"
        lo, hi = self.interval
        return f"{self.solved}/{self.runs} [{lo:.0%}, {hi:.0%}]"


def counts(summary: Summary, task: str, configs: tuple[str, ...] | list[str]) -> Counts:
    """Finished runs of ``task`` under ``configs``, pooled."""
    ss = [summary.get((task, c)) or {} for c in configs]
    return Counts(sum(s.get("solved", 0) for s in ss), sum(s.get("runs", 0) for s in ss))


def at_least(c: Counts, p: float) -> str:
    """Verdict on the claim ``solved fraction >= p`` from the interval of ``c``."""
    lo, hi = c.interval
    return AGREES if lo >= p else DISAGREES if hi < p else UNDECIDED


def greater(a: Counts, b: Counts) -> str:
    """Verdict on the claim ``solved fraction of a > solved fraction of b`` from the two intervals."""
    (alo, ahi), (blo, bhi) = a.interval, b.interval
    return AGREES if alo > bhi else DISAGREES if blo > ahi else UNDECIDED


def combine(verdicts: list[str], any_run: bool) -> str:
    """One verdict from several: disagrees if one does, agrees if all do, else undecided."""
    if not any_run:
        return NOT_RUN
    if DISAGREES in verdicts:
        return DISAGREES
    return AGREES if verdicts and all(v == AGREES for v in verdicts) else UNDECIDED


def _pooled_name(summary: Summary, task: str, configs: tuple[str, ...]) -> str:
    """``lora-4/8`` for the configurations of ``configs`` that ``task`` has runs of (all if none)."""
    run = [c for c in configs if counts(summary, task, [c]).runs] or list(configs)
    return "lora-" + "/".join(c.removeprefix("lora-") for c in run)


def _finding_rank1_easy(summary: Summary) -> Finding:
    """Rank 1 consistently solves the four easier tasks."""
    per = {t: counts(summary, t, ["lora-1"]) for t in EASY_TASKS}
    verdicts = [at_least(c, CONSISTENT) for c in per.values()]
    return Finding(
        "Rank 1 consistently reaches the bar on button-press-topdown-wall, hammer, drawer-open and window-open",
        "; ".join(f"{t}: lora-1 {c.text()}" for t, c in per.items()),
        f"per task, lora-1 solved fraction >= {CONSISTENT:.0%}: agrees if every lower bound is >= {CONSISTENT:.0%}, "
        f"disagrees if one upper bound is < {CONSISTENT:.0%} (the paper's 'a little slower' is not decided)",
        combine(verdicts, any(c.runs for c in per.values())),
    )


def _finding_hard_tasks(summary: Summary) -> Finding:
    """The hard tasks need a rank of about 2 to 8: ranks 2-8 solve more often than rank 1."""
    parts, verdicts, any_run = [], [], False
    for t in HARD_TASKS:
        mid, r1 = counts(summary, t, MID_RANKS), counts(summary, t, ["lora-1"])
        any_run = any_run or bool(mid.runs or r1.runs)
        verdicts.append(greater(mid, r1))
        parts.append(f"{t}: {_pooled_name(summary, t, MID_RANKS)} {mid.text()}, lora-1 {r1.text()}")
    return Finding(
        "basketball and peg-unplug-side are harder and need a rank of about 2 to 8",
        "; ".join(parts),
        "per task, solved fraction of lora-2, lora-4 and lora-8 pooled > that of lora-1: agrees if the pooled "
        "lower bound is above the lora-1 upper bound on both tasks, disagrees if the lora-1 lower bound is above "
        "the pooled upper bound on one",
        combine(verdicts, any_run),
    )


def _finding_rank1_basketball(summary: Summary) -> Finding:
    """Rank 1 struggles on basketball: a high, not absolute, failure rate."""
    c = counts(summary, "basketball-v3", ["lora-1"])
    lo, hi = c.interval
    fail_lo, fail_hi = 1 - hi, 1 - lo
    if not c.runs:
        verdict = NOT_RUN
    elif fail_lo > HIGH_FAILURE and fail_hi < 1.0:
        verdict = AGREES
    else:
        verdict = DISAGREES if fail_hi <= HIGH_FAILURE else UNDECIDED
    ours = f"lora-1 {c.text()}"
    if c.runs:
        ours += f"; failed {c.runs - c.solved}/{c.runs} [{fail_lo:.0%}, {fail_hi:.0%}]"
    return Finding(
        "rank 1 struggles on basketball: a high but not absolute failure rate",
        ours,
        f"lora-1 failed fraction in ({HIGH_FAILURE:.0%}, 100%): agrees if its interval lies inside (lower bound > "
        f"{HIGH_FAILURE:.0%}, upper bound < 100%, i.e. at least one run solved), disagrees if its upper bound is "
        f"<= {HIGH_FAILURE:.0%}",
        verdict,
    )


def _finding_drawer_lora(summary: Summary) -> Finding:
    """Drawer-open: LoRA fails less often than the full fine-tune."""
    lora, full = counts(summary, "drawer-open-v3", LORA_CONFIGS), counts(summary, "drawer-open-v3", ["full"])
    per = "; ".join(
        f"{c} {counts(summary, 'drawer-open-v3', [c]).text()}"
        for c in LORA_CONFIGS
        if counts(summary, "drawer-open-v3", [c]).runs
    )
    return Finding(
        "drawer-open is the one task where LoRA beats the full fine-tune (fewer failures)",
        f"LoRA (all ranks) {lora.text()} ({per or 'none'}); full {full.text()}",
        "solved fraction of LoRA, all ranks pooled, > that of the full fine-tune: agrees if the LoRA lower bound "
        "is above the full upper bound, disagrees if the full lower bound is above the LoRA upper bound",
        combine([greater(lora, full)], bool(lora.runs and full.runs)),
    )


def _finding_drawer_transfer(summary: Summary) -> Finding:
    """Drawer-open: from scratch struggles, fine-tuned policies succeed."""
    fts = counts(summary, "drawer-open-v3", [*LORA_CONFIGS, "full"])
    sc = counts(summary, "drawer-open-v3", ["scratch"])
    return Finding(
        "drawer-open benefits from transfer: PPO from scratch struggles, fine-tunes succeed",
        f"fine-tunes (LoRA and full) {fts.text()}; from scratch {sc.text()}",
        "solved fraction of the fine-tunes (every LoRA rank and full, pooled) > that of PPO from scratch: agrees "
        "if the fine-tunes' lower bound is above the scratch upper bound, disagrees if the scratch lower bound is "
        "above the fine-tunes' upper bound",
        combine([greater(fts, sc)], bool(fts.runs and sc.runs)),
    )


def paper_findings(summary: Summary) -> list[Finding]:
    """The paper's stated results (its Results section), each decided from our runs' intervals.

    :param summary: from :func:`policylib.report.records.summarize`.
    :return: one :class:`Finding` per result; its verdict is ``agrees``, ``disagrees``,
        ``undecided`` or ``not run`` (see the module docstring).
    """
    checks = (
        _finding_rank1_easy,
        _finding_hard_tasks,
        _finding_rank1_basketball,
        _finding_drawer_lora,
        _finding_drawer_transfer,
    )
    return [check(summary) for check in checks]


def previous_verdicts(markdown: str) -> dict[str, str]:
    """The verdicts of a findings table in an earlier report: claim -> verdict.

    :param markdown: the text of the earlier ``docs/reproduction.md`` (may be empty).
    :return: the claims of its findings table and their verdicts (empty without a table).
    """
    out: dict[str, str] = {}
    for line in markdown.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 4 and cells[-1].startswith("**") and cells[-1].endswith("**"):
            verdict = cells[-1].strip("*")
            if verdict in (AGREES, DISAGREES, UNDECIDED, NOT_RUN):
                out[cells[0]] = verdict
    return out


def _change(claim: str, verdict: str, previous: dict[str, str] | None) -> str:
    """``unchanged``, ``**changed** (was undecided)`` or ``new``, against the previous report."""
    if previous is None or claim not in previous:
        return "new"
    was = previous[claim]
    return "unchanged" if was == verdict else f"**changed** (was {was})"


def render_findings(
    rows: list[Finding], summary: Summary | None = None, previous: dict[str, str] | None = None
) -> list[str]:
    """The markdown lines of the findings table.

    :param rows: from :func:`paper_findings`.
    :param summary: the summary they come from (for the range of runs per configuration).
    :param previous: the verdicts of the previous report (:func:`previous_verdicts`), for the
        column that says which verdicts changed.
    """
    runs = sorted({s["runs"] for s in (summary or {}).values() if s["runs"]})
    span = f" Our configurations have {runs[0]} to {runs[-1]} finished runs (the paper's: 100)." if runs else ""
    out = [
        "### The paper's findings against our runs",
        "",
        "Each finding as the paper states it (Results section; it gives boxplots, not numbers), our runs' solved "
        "fractions (solved/runs with a 95% Wilson interval), the comparison that decides it, and the verdict that "
        "follows from the intervals: agrees, disagrees, or undecided when an interval overlaps the paper's claim."
        + span,
        "",
        "The column `since the last report` compares each verdict with the one in the report this one replaced.",
        "",
        "| paper | ours: solved/runs [95% interval] | decided by | since the last report | verdict |",
        "|---|---|---|---|---|",
    ]
    out += [
        f"| {f.claim} | {f.ours} | {f.decided_by} | {_change(f.claim, f.verdict, previous)} | **{f.verdict}** |"
        for f in rows
    ]
    return out
