"""The cost of a plan before it runs (``policylib sweep --dry-run``): :func:`estimate`.

Rates come from the finished run records below the runs directory (``**/run.json``):
per mode, the median of ``env_steps_per_second`` (training only), times the measured
share of evaluation time (``wall_seconds / train_seconds``, summed over the records). A
mode without records takes the rate of all records together. Two step counts bound the
cost: every run using its whole budget (``max``), and every run stopping as early as the
finished runs of its task and configuration did on average (``expected``: the mean
fraction of the budget they used; the task's mean over all configurations when that
configuration has no record; the whole budget when the task has none). Steps already
trained (a resumable checkpoint) are subtracted; finished runs cost nothing.
"""

from __future__ import annotations

import json
import statistics
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from policylib.sweep.plan import Plan, SweepRun, config_dir
from policylib.sweep.progress import read_progress
from policylib.train.rundir import FINISHED_STATUSES, RECORD_FILE, RunDir


@dataclass(frozen=True)
class Rate:
    """A measured training rate.

    :param steps_per_second: median ``env_steps_per_second`` of the records.
    :param eval_factor: wall time over training time (1.05 = evaluations add 5%).
    :param records: how many records it comes from.
    :param source: which records: a mode's, or ``all`` (the mode had none).
    """

    steps_per_second: float
    eval_factor: float
    records: int
    source: str

    def seconds(self, steps: float) -> float:
        """Wall seconds of one run training ``steps`` steps, evaluations included."""
        return steps / self.steps_per_second * self.eval_factor


@dataclass(frozen=True)
class Estimate:
    """The cost of the unfinished runs of a plan.

    :param todo: runs left to train (not finished).
    :param cpu_hours_max: CPU-hours if every run uses its whole budget.
    :param cpu_hours_expected: CPU-hours if runs stop as early as the finished records did.
    :param rates: the rate used for each mode of the plan (``None``: no record at all).
    """

    runs: int
    todo: int
    steps_max: int
    steps_expected: int
    cpu_hours_max: float | None
    cpu_hours_expected: float | None
    rates: dict[str, Rate | None]


def read_records(runs_root: Path) -> list[dict[str, Any]]:
    """The finished run records below ``runs_root`` that carry a training rate."""
    out = []
    for p in sorted(Path(runs_root).glob(f"**/{RECORD_FILE}")):
        try:
            rec = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        if rec.get("status") in FINISHED_STATUSES and rec.get("env_steps_per_second") and rec.get("train_seconds"):
            out.append(rec)
    return out


def _rate(recs: list[dict[str, Any]], source: str) -> Rate | None:
    if not recs:
        return None
    train = sum(r["train_seconds"] for r in recs)
    wall = sum(r.get("wall_seconds") or r["train_seconds"] for r in recs)
    return Rate(
        steps_per_second=statistics.median(r["env_steps_per_second"] for r in recs),
        eval_factor=max(1.0, wall / train),
        records=len(recs),
        source=source,
    )


def measured_rates(records: list[dict[str, Any]], modes: set[str]) -> dict[str, Rate | None]:
    """The rate of each mode in ``modes``: its records' if it has some, else all records'."""
    overall = _rate(records, "all")
    return {m: _rate([r for r in records if r.get("mode") == m], m) or overall for m in sorted(modes)}


def budget_fractions(records: list[dict[str, Any]]) -> dict[tuple[str, str], float]:
    """Mean fraction of the budget the finished runs used, per ``(task, config)`` and per ``(task, "*")``."""
    groups: dict[tuple[str, str], list[float]] = defaultdict(list)
    for r in records:
        if r.get("budget"):
            frac = min(1.0, r["timesteps"] / r["budget"])
            groups[(r["task"], config_dir(r.get("mode"), r.get("rank")))].append(frac)
            groups[(r["task"], "*")].append(frac)
    return {k: statistics.fmean(v) for k, v in groups.items()}


def _expected_steps(run: SweepRun, fractions: dict[tuple[str, str], float]) -> float:
    frac = fractions.get((run.task, run.config), fractions.get((run.task, "*"), 1.0))
    return frac * run.max_timesteps


def estimate(plan: Plan, runs_root: Path) -> Estimate:
    """Estimate the CPU-hours of the unfinished runs of ``plan`` (see the module docstring).

    :param plan: the plan.
    :param runs_root: the runs directory (its finished records give the rates).
    :return: the estimate; its CPU-hours are ``None`` when no record gives a rate.
    """
    records = read_records(runs_root)
    todo = [r for r in plan.runs if not RunDir(r.out).is_finished()]
    rates = measured_rates(records, {r.mode for r in plan.runs})
    fractions = budget_fractions(records)
    steps_max = steps_exp = 0.0
    secs_max = secs_exp = 0.0
    known = True
    for run in todo:
        done = read_progress(run.out).steps or 0
        s_max = max(0.0, run.max_timesteps - done)
        s_exp = max(0.0, _expected_steps(run, fractions) - done)
        steps_max, steps_exp = steps_max + s_max, steps_exp + s_exp
        rate = rates.get(run.mode)
        if rate is None:
            known = False
            continue
        secs_max += rate.seconds(s_max) * run.cpus
        secs_exp += rate.seconds(s_exp) * run.cpus
    return Estimate(
        runs=len(plan.runs),
        todo=len(todo),
        steps_max=int(steps_max),
        steps_expected=int(steps_exp),
        cpu_hours_max=secs_max / 3600 if known else None,
        cpu_hours_expected=secs_exp / 3600 if known else None,
        rates=rates,
    )
