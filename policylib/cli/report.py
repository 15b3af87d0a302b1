"""``policylib report``: the paper's accounting (Tables II-IV) and the reproduction report."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import typer

from policylib.cli.common import check_task, progress
from policylib.cli.outputs import DOCS_OPTION, docs_output, out_option
from policylib.cli.sweep import estimate_lines
from policylib.cliopts import setup_logging
from policylib.exitcodes import fail, run
from policylib.report import tables

report_app = typer.Typer(
    invoke_without_command=True,
    help="The paper's accounting, computed from real models; with no subcommand, "
    "regenerate reproduction.md from the run records (in docs/ with --docs, else my-runs/docs/).",
)


@report_app.callback()
def report_main(
    ctx: typer.Context,
    runs: Path = typer.Option(Path("runs"), help="Directory of run records (run.json)."),
    docs: bool = DOCS_OPTION,
    out: Path | None = out_option(
        "", "Docs directory to write reproduction.md and figures/ into (its report/ is read)"
    ),
) -> None:
    """Regenerate reproduction.md and figures/*.png (when no subcommand is given): in docs/ with --docs."""
    if ctx.invoked_subcommand is not None:
        if docs or out is not None:
            fail(f"--docs and --out go after `report {ctx.invoked_subcommand}`")
        return
    from policylib.report.reproduction import build

    typer.echo(str(run(build, runs, docs_output(out, docs), study=run(_study_estimate, runs))))


#: The sweep plan of the paper's whole study, whose cost the reproduction report quotes.
PAPER_STUDY_PLAN = Path(__file__).resolve().parents[2] / "runs" / "plans" / "paper-full.yaml"


def _study_estimate(runs: Path) -> list[str] | None:
    """The ``--dry-run`` estimate of the paper's whole study, or ``None`` if the plan is not in this checkout."""
    if not PAPER_STUDY_PLAN.is_file():
        return None
    from policylib.sweep.plan import load_plan

    return estimate_lines(load_plan(PAPER_STUDY_PLAN, runs), runs, cpus=os.cpu_count() or 1)


@report_app.command("params")
def report_params(
    out: Path | None = out_option("report", "Directory for params.md/.json"), docs: bool = DOCS_OPTION
) -> None:
    """Trainable parameters per configuration (paper Table II)."""

    out = docs_output(out, docs, "report")
    rows = tables.params_table()
    _write(out, "params", tables.render_params(rows), rows)


def _write(out: Path, name: str, md: str, data: Any) -> None:
    """Write ``<name>.md`` and ``<name>.json`` into ``out``, say so on stderr, and print the table."""

    tables.write(out, name, md, data)
    typer.echo(f"wrote {out / name}.md and .json", err=True)
    typer.echo(md)


@report_app.command("storage")
def report_storage(
    base: Path | None = typer.Option(None, help="Trained base file (else fresh files of the same shape)."),
    adapter: Path | None = typer.Option(None, help="Trained rank-8 adapter (full form)."),
    adapter_actor: Path | None = typer.Option(None, help="Trained rank-8 adapter (actor-only form)."),
    full: Path | None = typer.Option(None, help="Trained full fine-tune file."),
    out: Path | None = out_option("report", "Directory for storage.md/.json"),
    docs: bool = DOCS_OPTION,
) -> None:
    """Library storage for N = 2, 5, 10, 50 policies (paper Table III), from real files."""

    out = docs_output(out, docs, "report")
    sizes = run(tables.artifact_sizes, base, adapter, adapter_actor, full)
    rows = tables.storage_table(sizes)
    _write(out, "storage", tables.render_storage(rows, sizes), {"sizes": sizes, "rows": rows})


@report_app.command("flops")
def report_flops(
    task: str = typer.Option("pick-place-v3", help="Meta-World task name (see `policylib tasks`)."),
    config: list[str] | None = typer.Option(None, help="Configurations (lora-1 .. lora-12, full); default all."),
    out: Path | None = out_option("report", "Directory for flops.md/.json"),
    docs: bool = DOCS_OPTION,
) -> None:
    """FLOPs per PPO env step over one real update (paper Table IV), with FlopCounterMode."""

    out = docs_output(out, docs, "report")
    run(check_task, task)
    bad = [c for c in (config or []) if c not in tables.configs()]
    if bad:
        fail(f"unknown configuration(s) {bad}; valid: {', '.join(tables.configs())}")
    setup_logging()
    chosen = config or tables.configs()
    rows = []
    with progress(f"FLOPs of {task}: configurations", len(chosen)) as advance:
        for c in chosen:  # one real rollout and update each
            rows += tables.flops_table(task, [c])
            advance()
    _write(out, "flops", tables.render_flops(rows), rows)
