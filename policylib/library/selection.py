"""How a library entry's file was chosen, recounted from the run records.

Each task of a library ships one adapter, picked from several training runs by
:data:`RULE`. A reader who takes that adapter's figure for what its configuration does on
the task would be misled when it is the best of N, so every task entry states its
``selection``: the configuration of the chosen run, how many finished runs of that task
and configuration the records hold, how many of them reached the bar in training, the
range of their final success, the policylib versions behind them, and the rule. The
counts come from the run records (``runs/**/run.json``) at build time
(:func:`policylib.library.build.build_library`) or on request (:func:`recount_listing`,
``policylib library recount``), never from the runs that happened to be given to a build.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from adapters_store.fsio import atomic_write_text
from policylib.library import LIBRARY_DIR, listing_path, read_listing
from policylib.library.marks import apply_mark
from policylib.library.paths import portable_path
from policylib.lora.config import record_r
from policylib.spec import SUCCESS_THRESHOLD

logger = logging.getLogger(__name__)

#: The rule that picks a task's run among the runs given to ``policylib library build``.
RULE = (
    "among the runs given to the build with an adapter file: first the runs that reached the bar in training "
    "(early stopping), then the highest final-evaluation success, then the fewest steps"
)


def config_name(record: dict[str, Any]) -> str:
    """The configuration of a run record: ``lora-<r>`` (:func:`~policylib.lora.config.record_r`), ``full``, ``scratch`` or
    ``base``, with ``+<preset>`` for a run of a named recipe (``lora-8+lora-hi-lr``)."""
    name = f"lora-{record_r(record)}" if record["mode"] == "lora" else record["mode"]
    preset = record.get("preset") or (record.get("config") or {}).get("preset")
    return f"{name}+{preset}" if preset else name


def load_run_records(root: Path) -> list[dict[str, Any]]:
    """Every readable ``run.json`` under ``root`` (sorted by path), each with its path under ``_path``.

    Unreadable records are skipped with a warning.
    """
    recs = []
    for p in sorted(Path(root).rglob("run.json")):
        try:
            r = json.loads(p.read_text())
        except (OSError, ValueError) as e:
            logger.warning("skipping unreadable run record %s: %s", p, e)
            continue
        if isinstance(r, dict) and "mode" in r and "task" in r:
            r["_path"] = str(p)
            recs.append(r)
    return recs


def _run_of(record: dict[str, Any]) -> str:
    """The run directory of a loaded record, portable (``runs/lora8/basketball-v3-s1``)."""
    return portable_path(Path(record["_path"]).parent) or ""


def selection_of(
    task: str,
    chosen: dict[str, Any],
    records: list[dict[str, Any]],
    candidates: int | None,
    records_root: Path | None,
    bar: float = SUCCESS_THRESHOLD,
) -> dict[str, Any]:
    """The ``selection`` of a task entry: how its run was chosen, with the runs it was chosen among.

    :param task: the task.
    :param chosen: the run record of the shipped adapter.
    :param records: run records (:func:`load_run_records`) to recount from.
    :param candidates: how many runs of the task were given to the build (``None``: unknown).
    :param records_root: where ``records`` were read (stated in the entry).
    :param bar: the success bar.
    :return: ``{config, runs_considered, runs_reached_bar, runs_in_progress, candidates,
        final_success_range, policylib_versions, rule, statement, records}``.
    """
    config = config_name(chosen)
    same = [r for r in records if r["task"] == task and r["mode"] != "base" and config_name(r) == config]
    finished = [r for r in same if r.get("status") != "interrupted"]
    solved = [r for r in finished if r.get("timesteps_to_success") is not None]
    finals = [float((r.get("final_eval") or {}).get("success_rate")) for r in finished if r.get("final_eval")]
    versions = sorted({str(r.get("policylib_version", "unknown")) for r in finished})
    n, k = len(finished), len(solved)
    if not n:
        statement = f"no finished {config} record of {task} under {records_root}: the counts are unknown"
    elif n == 1:
        statement = f"the only finished {config} run of {task}"
    else:
        reached = k if chosen.get("timesteps_to_success") is not None else "none"
        statement = (
            f"best of {n}: {reached} of the {n} finished {config} runs of {task} reached the {bar:.0%} bar in training"
        )
    if candidates is not None and n and candidates != n:
        statement += f"; the build chose among {candidates} of them"
    return {
        "config": config,
        "runs_considered": n,
        "runs_reached_bar": k,
        "runs_in_progress": len(same) - n,
        "candidates": candidates,
        "final_success_range": [min(finals), max(finals)] if finals else None,
        "policylib_versions": versions,
        "rule": RULE,
        "statement": statement,
        "records": portable_path(records_root),
    }


def _chosen_record(entry: dict[str, Any], task: str, records: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The record of an entry's run: by its run directory, else by task, rank and seed."""
    run = str(entry.get("run") or "")
    for r in records:
        if run and _run_of(r) == run:
            return r
    for r in records:
        if (r["task"], r["mode"], record_r(r), r.get("seed")) == (task, "lora", entry.get("r"), entry.get("seed")):
            return r
    return None


def recount_listing(library: Path = LIBRARY_DIR, records_root: Path = Path("runs")) -> dict[str, Any]:
    """Restate every task entry's selection and mark from the run records, and write the listing.

    The adapters and the held-out figures are kept; ``selection``, ``runs_considered``,
    ``runs_reached_bar``, ``reached_bar`` and ``bar_verdict`` are recomputed.

    :param library: library directory (default: the shipped one).
    :param records_root: the directory of run records.
    :raises AdapterError: no library listing there.
    :return: the listing written.
    """

    listing = read_listing(library)
    bar = float(listing.get("success_bar", SUCCESS_THRESHOLD))
    records = load_run_records(records_root)
    for task, entry in (listing.get("tasks") or {}).items():
        rec = _chosen_record(entry, task, records)
        if rec is None:
            logger.warning("no run record under %s for the %s adapter's run %s", records_root, task, entry.get("run"))
        else:
            # a listing written before selections were recorded counted the build's runs as runs_considered
            candidates = (entry.get("selection") or {}).get("candidates", entry.get("runs_considered"))
            sel = selection_of(task, rec, records, candidates, records_root, bar)
            entry.update(
                selection=sel, runs_considered=sel["runs_considered"], runs_reached_bar=sel["runs_reached_bar"]
            )
            entry["early_stop_reached_bar"] = rec.get("timesteps_to_success") is not None
        apply_mark(entry, bar)
    apply_mark(listing["base"], bar)
    atomic_write_text(listing_path(library), json.dumps(listing, indent=1) + "\n")
    return listing
