"""``policylib report``: regenerate docs/reproduction.md and its figures from run records.

Inputs are only committed, real things: the run records ``runs/**/run.json`` written by
``train-base``/``finetune`` (:mod:`policylib.report.records`), the tables of ``policylib report
params|storage|flops`` in ``docs/report/*.json``, and the shipped library's files. Every table and
figure states how many runs it stands on and puts the paper's numbers beside ours.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

from policylib.errors import AdapterError
from policylib.library import LIBRARY_DIR, read_listing
from policylib.library.marks import HELDOUT_KEYS, mark_of
from policylib.library.selection import load_run_records
from policylib.report import figures
from policylib.report import tables as rpt
from policylib.report.findings import paper_findings, previous_verdicts, render_findings
from policylib.report.flops import flops_discussion
from policylib.report.library_section import heldout_lines
from policylib.report.recipes import recipe_lines
from policylib.report.records import BUDGET, PAPER_RUNS_PER_CONFIG, Summary, summarize, wilson95
from policylib.report.versions import version_lines, version_text, versions_by_config
from policylib.spec import EVAL_EPISODES, SUCCESS_THRESHOLD
from policylib.stats import wilson_interval

logger = logging.getLogger(__name__)


def _load_tables(rep: Path) -> dict[str, Any]:
    """The tables of ``policylib report params|storage|flops`` in ``rep`` (``None`` where missing)."""
    paths = {name: rep / f"{name}.json" for name in ("params", "storage", "flops")}
    return {name: json.loads(p.read_text()) if p.exists() else None for name, p in paths.items()}


def _base_heldout(record: dict[str, Any], library: Path) -> str:
    """`` Held-out: ...`` for the base run whose file the library ships (empty otherwise)."""

    try:
        base = read_listing(library)["base"]
    except (AdapterError, KeyError):
        return ""
    if base.get("digest") not in (record.get("artifacts") or {}).values():
        return ""
    sets = [
        f"{h['successes']}/{h['episodes']} = {h['success']:.1%} [{h['wilson95'][0]:.1%}, {h['wilson95'][1]:.1%}] "
        f"(seeds {str(h.get('seeds', '')).split(',')[0]})"
        for h in (base.get(k) for k in HELDOUT_KEYS)
        if h
    ]
    if not sets:
        return ""
    return (
        f" The shipped base on held-out seeds: {'; '.join(sets)}; mark **{mark_of(base).verdict}**. The final eval "
        "above is its early-stopping figure, selected for being high."
    )


def _base_lines(records: list[dict[str, Any]], library: Path = LIBRARY_DIR) -> list[str]:
    """The ``Base policy`` section: one line per base run record."""
    lines = ["## Base policy", ""]
    bases = [r for r in records if r["mode"] == "base"]
    if not bases:
        lines += ["No base run record yet.", ""]
    for r in bases:
        fe = r.get("final_eval") or {}
        lo, hi = wilson95(fe)
        curve = ", ".join(f"{p['timesteps'] / 1e6:.2f}M: {p['success_rate']:.0%}" for p in r["eval_curve"])
        lines.append(
            f"- `{r['task']}` seed {r['seed']}: status **{r['status']}**, {r['timesteps']:,} steps, "
            f"final eval {fe.get('success_rate', float('nan')):.0%} ({fe.get('successes')}/{fe.get('episodes')}; "
            f"95% Wilson [{(lo or 0):.0%}, {(hi or 0):.0%}]), wall {r['wall_seconds'] / 3600:.2f} h, "
            f"{r['env_steps_per_second']} env-steps/s (training only). Curve: {curve}.{_base_heldout(r, library)}"
        )
    return lines


def _finetune_lines(summary: Summary, versions: dict[tuple[str, str], Any] | None = None) -> list[str]:
    """The fine-tune table: per task and configuration, runs, outcomes, timesteps to success, versions."""
    versions = versions or {}
    lines = [
        f"## Fine-tunes: timesteps to >= {SUCCESS_THRESHOLD:.0%} success (paper Fig. 4)",
        "",
        f"The paper ran {PAPER_RUNS_PER_CONFIG} runs per configuration; the column `runs` says how many we ran.",
        "`solved [95%]` is the solved fraction with its 95% Wilson interval. `in progress` counts runs interrupted "
        "before they finished (they resume with `--resume`).",
        "",
        f"| task | config | runs | solved | solved [95%] | failed (budget {BUDGET / 1e6:g}M) | in progress "
        "| median timesteps to success | final eval success (mean) | policylib |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (t, c), s in sorted(summary.items()):
        med = f"{int(np.median(s['tts'])):,}" if s["tts"] else "—"
        fin = f"{np.mean(s['final']):.0%}" if s["final"] else "—"
        lo, hi = wilson_interval(s["solved"], s["runs"])
        ci = f"[{lo:.0%}, {hi:.0%}]" if s["runs"] else "—"
        lines.append(
            f"| {t} | {c} | {s['runs']} | {s['solved']} | {ci} | {s['failed']} | {s['in_progress']} | {med} | {fin} "
            f"| {version_text(versions[(t, c)]) if (t, c) in versions else '—'} |"
        )
    if not summary:
        lines.append("| (no fine-tune records yet) | | | | | | | | | |")
    return lines


def _evaluation_note() -> str:
    return (
        f"Evaluations use {EVAL_EPISODES} episodes. An evaluation during training may stop after at least 10 "
        f"episodes once {SUCCESS_THRESHOLD:.0%} over {EVAL_EPISODES} is out of reach (marked `aborted` in the run "
        "record), so a curve point below the bar may rest on 10+ episodes of the first goals; whether and when a "
        f"run reached the bar does not depend on it, and the final evaluation of every run covers all "
        f"{EVAL_EPISODES} episodes."
    )


def _table_lines(tables: dict[str, Any]) -> list[str]:
    """The sections of the params, storage and FLOPs tables that exist."""

    lines: list[str] = []
    if tables["params"]:
        lines += [rpt.render_params(tables["params"]), ""]
    if tables["storage"]:
        storage = rpt.render_storage(tables["storage"]["rows"], tables["storage"]["sizes"])
        lines += [storage, "![storage](figures/storage.png)", ""]
    if tables["flops"]:
        lines += [rpt.render_flops(tables["flops"]), flops_discussion(tables["flops"]), ""]
    return lines


def build(
    runs: Path = Path("runs"),
    docs: Path = Path("docs"),
    library: Path = LIBRARY_DIR,
    study: list[str] | None = None,
) -> Path:
    """Write ``docs/reproduction.md`` and ``docs/figures/*.png`` from the run records, report tables and library.

    :param runs: the directory of run records (``**/run.json``).
    :param docs: the docs directory (``report/*.json`` is read, ``figures/`` and ``reproduction.md`` written).
    :param library: the library whose held-out figures are tabled (default: the shipped one).
    :param study: lines describing the cost of the paper's whole study as a sweep plan (the
        ``policylib sweep --dry-run`` estimate), quoted in its own section when given.
    :return: the path of the markdown file.
    """
    records = load_run_records(runs)
    summary = summarize(records)
    md = docs / "reproduction.md"
    previous = previous_verdicts(md.read_text()) if md.is_file() else None
    figs = docs / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    figures.timesteps_boxplot(summary, figs / "timesteps_to_success.png")
    figures.success_curves(records, figs / "success_curves.png")
    tables = _load_tables(docs / "report")
    if tables["storage"]:
        figures.storage_plot(tables["storage"]["rows"], figs / "storage.png")
    lines = [
        "# Reproduction report",
        "",
        "Generated by `policylib report --docs` from the committed run records (`runs/**/run.json`) and the tables",
        "of `policylib report params|storage|flops --docs` (`docs/report/`), and the shipped library's `library.json`."
        " Re-run it after new runs land.",
        "",
        *_base_lines(records, library),
        "",
        *heldout_lines(library),
        "",
        *_finetune_lines(summary, versions_by_config(records)),
        "",
        *_comparisons(records),
        "",
        *render_findings(paper_findings(summary), summary, previous),
        "",
        *version_lines(records),
        "",
        *_optional(recipe_lines(records)),
        *_study_lines(study),
        "![timesteps to success](figures/timesteps_to_success.png)",
        "",
        "![success curves](figures/success_curves.png)",
        "",
        _evaluation_note(),
        "",
        *_table_lines(tables),
    ]
    md.write_text("\n".join(lines) + "\n")
    return md


def _optional(section: list[str]) -> list[str]:
    """A section followed by a blank line, or nothing for an empty one."""
    return [*section, ""] if section else []


def _study_lines(study: list[str] | None) -> list[str]:
    """The section quoting the cost of the paper's whole study (``runs/plans/paper-full.yaml``)."""
    if not study:
        return []
    return [
        "## The paper's whole study as one sweep",
        "",
        "`runs/plans/paper-full.yaml` is the paper's study as one `policylib sweep` plan (6 tasks x 6 configurations"
        " x 100 seeds). Its `--dry-run` estimate, from the env-steps/s of the finished run records:",
        "",
        *[f"- {line}" for line in study],
        "",
    ]


def _comparisons(records: list[dict[str, Any]]) -> list[str]:
    """Statements computed from the records: the resolution of timesteps to success."""
    out = []
    fts = [r for r in records if r["mode"] != "base"]
    if fts:
        ev = sorted({r["config"]["eval_every"] for r in fts})
        roll = sorted({r["rollout_size"] for r in fts})
        out.append(
            f"Resolution: evaluations ran every >= {', '.join(f'{e:,}' for e in ev)} steps at rollout "
            f"boundaries ({', '.join(f'{x:,}' for x in roll)} steps), so timesteps-to-success are multiples of "
            "the evaluation interval (the paper does not state its interval)."
        )
        ends = sorted({(b, -(-b // x) * x) for b, x in ((r["config"]["timesteps"], r["rollout_size"]) for r in fts)})
        over = [f"{b:,} steps trains to {e:,}" for b, e in ends if e != b]
        if over:
            out.append(
                "A budget ends at the first rollout boundary at or past it, as SB3's `learn(total_timesteps)` does: "
                f"a budget of {'; '.join(over)}, where its last evaluation runs."
            )
    return out
