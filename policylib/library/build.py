"""Build a policy library from training run directories (``policylib library build``).

Per task the best LoRA run is chosen (:data:`policylib.library.selection.RULE`); its
actor-only adapter goes into the library's store and the task ref points at it. The listing
(``library.json``) records every task's early-stopping success, how its run was chosen
(``selection``, recounted from the run records) and its mark against the success bar
(:mod:`policylib.library.marks`: from the held-out evaluations, which a rebuild keeps for an
unchanged adapter). Paths in the listing are portable
(:func:`policylib.library.paths.portable_path`). Everything is validated before anything is
written.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from adapters_store import Store, formats
from adapters_store.names import digest_of
from policylib.errors import AdapterError
from policylib.library import LIBRARY_DIR, listing_path, read_listing
from policylib.library.marks import HELDOUT_KEYS, apply_mark
from policylib.library.paths import portable_path
from policylib.library.selection import load_run_records, selection_of
from policylib.lora.config import record_r
from policylib.spec import SUCCESS_THRESHOLD

logger = logging.getLogger(__name__)

#: Success rate an adapter must reach to count as at the bar in the listing.
SUCCESS_BAR = SUCCESS_THRESHOLD
_RECORD_KEYS = {"task", "mode", "status", "base_digest", "timesteps", "seed"}


def _read_record(run: Path) -> dict[str, Any]:
    p = Path(run) / "run.json"
    try:
        rec = json.loads(p.read_text())
    except OSError as e:
        raise AdapterError(f"{run} is not a run directory: cannot read {p}: {e.strerror or e}") from None
    except ValueError as e:
        raise AdapterError(f"unreadable run record {p}: {e}") from None
    missing = _RECORD_KEYS - set(rec)
    if rec.get("mode") == "base":
        missing -= {"base_digest"}
    if missing:
        raise AdapterError(f"run record {p} lacks {', '.join(sorted(missing))}")
    return rec


def _read_bytes(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except OSError as e:
        raise AdapterError(f"cannot read {what}{path}: {e.strerror or e}") from None


def _best_run(records: list[tuple[Path, dict]]) -> tuple[Path, dict]:
    """Reached the bar first, then highest final success, then fewest steps."""

    def key(item: tuple[Path, dict]) -> tuple[bool, float, int]:
        rec = item[1]
        fe = rec.get("final_eval") or {}
        tts = rec.get("timesteps_to_success")
        return (tts is not None, fe.get("success_rate") or 0.0, -(tts or 10**12))

    return max(records, key=key)


@dataclass
class _Plan:
    """What a build writes: the base, and per task the chosen run and its adapter bytes."""

    base_file: Path
    base_rec: dict[str, Any]
    by_task: dict[str, list[tuple[Path, dict]]]
    best: dict[str, tuple[Path, dict]]
    adapters: dict[str, bytes]


def _plan(base_run: Path, adapter_runs: list[Path]) -> _Plan:
    """Validate the base, the run records and the best adapters against the base."""
    base_file = base_run / "base.safetensors"
    base_rec = _read_record(base_run)
    base_bytes = _read_bytes(base_file, "the base ")
    formats.validate_base(base_bytes, source=str(base_file))
    base_digest = str(digest_of(base_bytes))
    by_task: dict[str, list[tuple[Path, dict]]] = {}
    for run in map(Path, adapter_runs):
        rec = _read_record(run)
        if rec["mode"] != "lora" or rec["status"] == "interrupted":
            logger.info("skipping %s (%s, %s)", run, rec["mode"], rec["status"])
            continue
        if rec["base_digest"] != base_digest:
            raise AdapterError(f"{run} was trained on base {rec['base_digest']}, not {base_digest}")
        by_task.setdefault(rec["task"], []).append((run, rec))
    best = {task: _best_run(runs) for task, runs in sorted(by_task.items())}
    adapters: dict[str, bytes] = {}
    for task, (run, _rec) in best.items():
        f = run / "adapter.actor.safetensors"
        adapters[task] = formats.upgrade_adapter(_read_bytes(f, ""), source=str(f))  # the library ships version 2
        formats.validate_adapter(adapters[task], base_bytes, source=str(f))
    return _Plan(base_file, base_rec, by_task, best, adapters)


def _task_entry(run: Path, rec: dict[str, Any], data: bytes, selection: dict[str, Any]) -> dict[str, Any]:
    fe = rec.get("final_eval") or {}
    return {
        "adapter": str(digest_of(data)),
        "r": record_r(rec),
        "size_bytes": len(data),
        "eval_success": fe.get("success_rate"),
        "eval_episodes": fe.get("episodes"),
        "wilson95": fe.get("wilson95"),
        "reached_bar": None,
        "early_stop_reached_bar": rec.get("timesteps_to_success") is not None,
        "timesteps_to_success": rec.get("timesteps_to_success"),
        "timesteps": rec["timesteps"],
        "seed": rec["seed"],
        "run": portable_path(run),
        "runs_considered": selection["runs_considered"],
        "runs_reached_bar": selection["runs_reached_bar"],
        "selection": selection,
    }


def _kept_heldout(old: dict[str, Any] | None, digest: str) -> dict[str, Any]:
    """The held-out sets of an earlier listing's entry, if it lists the same object."""
    if not isinstance(old, dict) or old.get("adapter", old.get("digest")) != digest:
        return {}
    return {k: old[k] for k in HELDOUT_KEYS if isinstance(old.get(k), dict)}


def _previous(out: Path) -> dict[str, Any]:
    """The listing a build replaces (empty when there is none or it is unreadable)."""
    try:
        return read_listing(out)
    except AdapterError:
        return {}


def build_library(
    base_run: Path, adapter_runs: list[Path], out: Path = LIBRARY_DIR, records: Path | None = None
) -> dict[str, Any]:
    """Build a library from a base run directory and LoRA run directories.

    Per task the best run is chosen (:data:`~policylib.library.selection.RULE`). Its
    actor-only adapter goes into ``out/store`` and the task ref points at it; every task is
    listed with its early-stopping success, its ``selection`` (recounted from the run records
    under ``records``) and its mark (``reached_bar``, ``bar_verdict``: from held-out
    evaluations, kept from the previous listing for an unchanged adapter, else not measured
    until ``policylib library evaluate``). A rebuild that changes nothing adds no history line.

    :param base_run: run directory of the base (``base.safetensors``, ``run.json``).
    :param adapter_runs: LoRA run directories (``adapter.actor.safetensors``, ``run.json``).
    :param out: library directory to write (default: the shipped one).
    :param records: the directory of run records the selection is recounted from (default:
        the records of ``adapter_runs`` alone).
    :raises AdapterError: a missing or unreadable record or file, or an adapter of another base.
    :return: the listing written to ``out/library.json``.
    """

    base_run = Path(base_run)
    plan = _plan(base_run, adapter_runs)
    out = Path(out)
    previous = _previous(out)
    given = [dict(r, _path=str(p / "run.json")) for runs in plan.by_task.values() for p, r in runs]
    recs = load_run_records(records) if records is not None else given
    store = Store(out / "store")
    base = store.add_base(plan.base_file)
    tasks: dict[str, Any] = {}
    for task, runs in sorted(plan.by_task.items()):
        run, rec = plan.best[task]
        data = plan.adapters[task]
        digest = str(digest_of(data))
        if store.ref(task) != digest:
            store.add_adapter(data, task, source=str(run / "adapter.actor.safetensors"))
        selection = selection_of(task, rec, recs, len(runs), records, SUCCESS_BAR)
        tasks[task] = _task_entry(run, rec, data, selection)
        tasks[task].update(_kept_heldout((previous.get("tasks") or {}).get(task), digest))
        apply_mark(tasks[task], SUCCESS_BAR)
    fe = plan.base_rec.get("final_eval") or {}
    base_entry = {
        "digest": base.digest,
        "task": plan.base_rec["task"],
        "size_bytes": base.size,
        "eval_success": fe.get("success_rate"),
        "wilson95": fe.get("wilson95"),
        "timesteps": plan.base_rec["timesteps"],
        "run": portable_path(base_run),
        **_kept_heldout(previous.get("base"), base.digest),
    }
    apply_mark(base_entry, SUCCESS_BAR)
    listing = {"base": base_entry, "success_bar": SUCCESS_BAR, "tasks": tasks}
    listing_path(out).write_text(json.dumps(listing, indent=1) + "\n")
    return listing
