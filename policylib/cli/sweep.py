"""``policylib sweep PLAN.yaml``: train every run of a plan on Ray, with a live table.

On a terminal the table updates in place. Written to a file or a pipe (``nohup``, a batch
job, systemd), progress is log lines instead (:class:`ProgressLines`): one when a run
starts, one when it ends, and every :data:`LINE_EVERY_S` seconds a line per running run and
the plan's summary; the final table comes at the end.

Mounted by :mod:`policylib.cli.app` as ``app.command("sweep")(sweep_cmd)``. The plan
format is :mod:`policylib.sweep.plan`; what happens to each run is
:mod:`policylib.sweep.driver`. On error the command prints one line ``error: ...`` on
stderr and exits 2 (bad plan or options) or 1 (Ray could not start or connect); after a
sweep it exits 1 if a run failed, else 0.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import typer
from rich.console import Console
from rich.live import Live
from rich.table import Table

from policylib.exitcodes import EXIT_UNREACHABLE, fail, run

logger = logging.getLogger(__name__)

#: Seconds between two progress reports when the output is not a terminal.
LINE_EVERY_S = 300.0

#: A plan with more runs shows only the active ones, the latest finished and the next queued.
_FULL_TABLE_ROWS = 40
_STATE_STYLE = {"running": "cyan", "finished": "green", "skipped": "dim", "busy": "yellow", "failed": "red"}


def _fmt_int(n: int | None) -> str:
    return "" if n is None else f"{n:,}"


def _fmt_pct(x: float | None) -> str:
    return "" if x is None else f"{100 * x:.0f}%"


def _hours(h: float) -> str:
    return f"{h:,.0f}" if h >= 10 else f"{h:.2f}"


def _rows(views: list) -> list:
    if len(views) <= _FULL_TABLE_ROWS:
        return views
    active = [v for v in views if v.state in ("running", "busy", "failed")]
    done = [v for v in views if v.state == "finished"][-10:]
    queued = [v for v in views if v.state == "queued"][:5]
    return [v for v in views if v in active or v in done or v in queued]


def progress_table(views: list, title: str) -> Table:
    """The live table: one row per run (or, for a large plan, the active, latest and next ones)."""
    from policylib.sweep.driver import SweepResult

    table = Table(title=title, caption=SweepResult(views).summary(), expand=False)
    for col in ("run", "state", "steps", "fps", "success", "sessions", "note"):
        table.add_column(col, justify="left" if col in ("run", "state", "note") else "right")
    for v in _rows(views):
        p = v.progress
        note = v.detail or (p.status or "" if v.state in ("finished", "skipped") else "")
        table.add_row(
            v.run.name,
            f"[{_STATE_STYLE[v.state]}]{v.state}[/]" if v.state in _STATE_STYLE else v.state,
            _fmt_int(p.steps),
            "" if v.fps is None else f"{v.fps:,.0f}",
            _fmt_pct(p.success),
            _fmt_int(p.sessions),
            note,
        )
    return table


def run_line(view) -> str:
    """One running run as a log line: steps, env-steps/s, latest success and training sessions so far."""
    p = view.progress
    parts = [f"{_fmt_int(p.steps)} steps" if p.steps is not None else "starting"]
    if view.fps is not None:
        parts.append(f"{view.fps:,.0f} env-steps/s")
    if p.success is not None:
        parts.append(f"success {_fmt_pct(p.success)}")
    if p.sessions is not None:
        parts.append(f"{p.sessions} training session" + ("" if p.sessions == 1 else "s"))
    return f"{view.run.name} running: " + ", ".join(parts)


class ProgressLines:
    """The sweep's progress as log lines, for output that is not a terminal.

    Called with the views after every refresh (``run_sweep``'s ``on_update``), it logs a
    line when a run starts running, and every ``every`` seconds a line per running run and
    the summary. A run's end is logged by the driver.

    :param every: seconds between two reports (the first call reports).
    :param clock: the time source, in seconds.
    """

    def __init__(self, every: float = LINE_EVERY_S, clock: Callable[[], float] = time.monotonic) -> None:
        self.every, self.clock = every, clock
        self._running: set[str] = set()
        self._last: float | None = None

    def __call__(self, views: list) -> None:
        from policylib.sweep.driver import SweepResult

        now = self.clock()
        running = [v for v in views if v.state == "running"]
        started = [v for v in running if v.run.name not in self._running]
        self._running = {v.run.name for v in running}
        if self._last is not None and now - self._last < self.every:
            for v in started:
                logger.info("%s", run_line(v))
            return
        self._last = now
        for v in running:
            logger.info("%s", run_line(v))
        logger.info("%s", SweepResult(views).summary())


def estimate_lines(plan, runs: Path, cpus: int) -> list[str]:
    """The cost of a plan's unfinished runs, as lines of text (what ``--dry-run`` ends with).

    :param plan: a loaded plan (:func:`policylib.sweep.plan.load_plan`).
    :param runs: the runs directory whose finished records give the measured rates.
    :param cpus: CPUs of the machine the sweep would run on (for the wall-hours figure).
    """
    from policylib.sweep.estimate import estimate

    est = estimate(plan, runs)
    out = [f"{est.runs} runs in the plan, {est.todo} to train."]
    for mode, rate in est.rates.items():
        if rate is None:
            out.append(f"{mode}: no finished run record under {runs} gives a rate")
            continue
        src = (
            f"median of {rate.records} {mode} records"
            if rate.source == mode
            else f"no record of this mode: median of all {rate.records} records"
        )
        out.append(
            f"{mode}: {rate.steps_per_second:,.0f} env-steps/s ({src} under {runs}); "
            f"evaluations add {100 * (rate.eval_factor - 1):.0f}%"
        )
    if est.cpu_hours_max is None or est.cpu_hours_expected is None:
        return [*out, "CPU-hours: unknown (no measured rate)"]
    exp, most = est.cpu_hours_expected, est.cpu_hours_max
    out.append(
        f"CPU-hours: {_hours(exp)} expected ({est.steps_expected:,} steps: runs stopping as early as the finished "
        f"records of their task and configuration), at most {_hours(most)} ({est.steps_max:,} steps: every run "
        f"using its whole budget); on {cpus} CPUs: {_hours(exp / cpus)} to {_hours(most / cpus)} hours"
    )
    return out


def _print_dry_run(plan, runs: Path, cpus: int) -> None:
    from policylib.sweep.driver import scan

    for v in scan(plan):
        r, p = v.run, v.progress
        state = v.state if v.state != "queued" else (f"resume at {p.steps:,}" if p.steps else "new")
        typer.echo(f"{r.name:48s} {state:18s} budget {r.max_timesteps:>10,}  cpus {r.cpus:g}")
    typer.echo("\n" + "\n".join(estimate_lines(plan, runs, cpus)))


def _check_options(max_parallel: int | None, num_cpus: int | None, refresh: float, address: str | None) -> None:
    if max_parallel is not None and max_parallel <= 0:
        fail(f"--max-parallel must be > 0, got {max_parallel}")
    if num_cpus is not None and num_cpus <= 0:
        fail(f"--num-cpus must be > 0, got {num_cpus}")
    if num_cpus is not None and address is not None:
        fail("--num-cpus sizes the embedded Ray; a cluster (--address) has its own CPUs")
    if refresh <= 0:
        fail(f"--refresh must be > 0, got {refresh}")
    if address is not None and not (address == "auto" or address.startswith("ray://") or ":" in address):
        fail(f"--address must be auto, ray://HOST:PORT or HOST:PORT, got {address!r}")


def sweep_cmd(
    plan: Path = typer.Argument(..., help="Sweep plan (YAML): runs and/or grids of task x mode x r x seed."),
    address: str | None = typer.Option(
        None, help="Ray cluster to run on: auto or ray://HOST:PORT (default: Ray embedded on this machine)."
    ),
    max_parallel: int | None = typer.Option(
        None, help="At most N runs at once (default: the plan's max_parallel, else as many as Ray's CPUs allow)."
    ),
    dry_run: bool = typer.Option(
        False, "--dry-run", help="Print the runs and an estimate of CPU-hours; start nothing."
    ),
    runs: Path = typer.Option(
        Path("runs"), help="Runs directory (on a cluster: shared storage, at the same path on every node)."
    ),
    num_cpus: int | None = typer.Option(None, help="CPUs of the embedded Ray (default: all of this machine's)."),
    refresh: float = typer.Option(3.0, help="Seconds between two updates of the progress table."),
    verbose: bool = typer.Option(False, "--verbose", "-v"),
) -> None:
    """Train every run of a sweep plan on Ray: finished runs are skipped, interrupted ones resume."""
    from rich.logging import RichHandler

    from policylib.sweep.plan import load_plan

    _check_options(max_parallel, num_cpus, refresh, address)
    console = Console(width=None if sys.stdout.isatty() else 160)
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(message)s",
        handlers=[RichHandler(console=console, show_path=False)],
    )
    checked = run(load_plan, plan, runs)
    if dry_run:
        _print_dry_run(checked, runs, num_cpus or os.cpu_count() or 1)
        return
    result = _run(console, checked, address, num_cpus, max_parallel, refresh)
    console.print(result.summary(), highlight=False, soft_wrap=True)
    if result.count("failed"):
        raise typer.Exit(1)


def _run(console: Console, checked, address, num_cpus, max_parallel, refresh):
    from policylib.sweep.driver import run_sweep

    title = f"sweep {checked.path}" + (f" on {address}" if address else "")
    with contextlib.ExitStack() as stack:
        if console.is_terminal:
            live = stack.enter_context(Live(console=console, refresh_per_second=1, transient=False))

            def update(views) -> None:
                live.update(progress_table(views, title))
        else:
            update = ProgressLines()
        try:
            result = run_sweep(
                checked,
                address=address,
                num_cpus=num_cpus,
                max_parallel=max_parallel,
                refresh=refresh,
                on_update=update,
            )
        except ConnectionError as e:
            fail(f"cannot reach Ray at {address}: {e}", EXIT_UNREACHABLE)
    if not console.is_terminal:
        console.print(progress_table(result.views, title))
    return result
