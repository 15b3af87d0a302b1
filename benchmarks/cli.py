"""``policylib bench``: the benchmarks (they print medians and p99, write JSON records and a benchmarks.md).

The ``policylib`` command line adds this group when the ``benchmarks`` distribution is installed.
Each command writes into ``my-runs/docs/benchmarks.md`` (and its records in
``my-runs/docs/benchmarks/``), into the tracked ``docs/benchmarks.md`` only with ``--docs``, or
into ``--out`` (:mod:`policylib.cli.outputs`).
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from policylib.cli.common import check_task
from policylib.cli.outputs import DOCS_OPTION, docs_output, out_option
from policylib.cliopts import setup_logging
from policylib.exitcodes import EXIT_FAILURE, fail, run

bench_app = typer.Typer(
    no_args_is_help=True,
    help="Benchmarks (print medians and p99; write JSON records and my-runs/docs/benchmarks.md, "
    "docs/benchmarks.md with --docs).",
)


@bench_app.command("train")
def bench_train_cmd(
    task: str = typer.Option("drawer-open-v3", help="Meta-World task name (see `policylib tasks`)."),
    repeats: int = typer.Option(3, help="PPO update repeats per configuration (rollouts: 6 interleaved rounds)."),
    out: Path | None = out_option("benchmarks.md", "Markdown file to update"),
    docs: bool = DOCS_OPTION,
) -> None:
    """Rollout env-steps/s of each rollout backend (LoRA r8, full) vs raw sim, and one PPO update LoRA vs full."""
    out = docs_output(out, docs, "benchmarks.md")
    from benchmarks.train import bench_train

    run(check_task, task)
    if repeats <= 0:
        fail("--repeats must be > 0")
    setup_logging()
    res = bench_train(task, repeats, out_md=out)
    typer.echo(json.dumps(res, indent=1))


@bench_app.command("store")
def bench_store_cmd(
    n: int = typer.Option(2000, help="Iterations for put/get."),
    out: Path | None = out_option("benchmarks.md", "Markdown file to update"),
    docs: bool = DOCS_OPTION,
) -> None:
    """Put / verified get of a rank-8 adapter and store verify throughput vs SB3 PPO.load + VecNormalize.load."""
    out = docs_output(out, docs, "benchmarks.md")
    from benchmarks.store import run_store_bench

    if n <= 0:
        fail("--n must be > 0")
    setup_logging()
    run_store_bench(out_md=out, n=n)


@bench_app.command("serve")
def bench_serve_cmd(
    n: int | None = typer.Option(
        None, help="Requests per act row (default 10000; p50/p99 need >= 10,000); with --only load: per path (3500)."
    ),
    only: str = typer.Option(
        "all", "--only", help="all: every section; load: the Serve under load section alone; rate: the rate section."
    ),
    cpu_latency: bool = typer.Option(
        False, "--cpu-latency", help="With --only rate: repeat the run holding a CPU latency request of 0 µs."
    ),
    contention: bool = typer.Option(
        False, "--contention", help="With --only rate: repeat the run beside two CPU-bound processes of its own."
    ),
    quick: bool = typer.Option(False, "--quick", help="Every row with few requests (a smoke run)."),
    out: Path | None = out_option("benchmarks.md", "Markdown file whose Serve sections are replaced"),
    docs: bool = DOCS_OPTION,
    nice: int | None = typer.Option(
        None, help="Niceness of the wire rows' processes (echo, server, client); negative values need root."
    ),
    note: str | None = typer.Option(None, help="What else ran on the machine (replaces the default remark)."),
    as_json: bool = typer.Option(False, "--json", help="Print the figures as JSON instead of the tables."),
) -> None:
    """Serving benchmark: act over Zenoh (plain and mTLS) vs raw echo vs in-process vs SB3, select, memory, load."""
    out = docs_output(out, docs, "benchmarks.md")
    from benchmarks.serve import QUICK, run_load_bench, run_serve_bench

    if only not in ("all", "load", "rate"):
        fail(f"--only must be all, load or rate, got {only!r}")
    if n is not None and n <= 0:
        fail("--n must be > 0")
    setup_logging()
    kw = dict(QUICK) if quick else {}
    if n is not None:
        kw["n"] = n
    if only == "rate":
        from benchmarks.rate import run_rate_bench

        kw = {"n": n} if n else {}
        res = run(run_rate_bench, out, cpu_latency=cpu_latency, contention=contention, note=note, quick=quick, **kw)
    elif only == "load":
        res = run(run_load_bench, out, kw.get("n", 3500), note=note, show=not as_json)
    else:
        res = run(run_serve_bench, out, nice=nice, note=note, show=not as_json, **kw)
    if as_json:
        typer.echo(json.dumps(res, indent=1, default=str))
    what = {"load": "Serve under load section", "rate": "rate section"}.get(only, "Serve sections")
    typer.echo(f"wrote the {what} of {out}", err=True)


@bench_app.command("soak")
def bench_soak_cmd(
    minutes: float = typer.Option(60.0, min=0.05, help="How long the load runs."),
    hz: float = typer.Option(50.0, min=1.0, help="The controller's rate (its deadline is one period)."),
    switch_every: float = typer.Option(5.0, min=0.1, help="Seconds between the supervisor's task switches."),
    push_every: float = typer.Option(60.0, min=0.1, help="Seconds between the trainer's adapter pushes."),
    malformed_every: float = typer.Option(0.5, min=0.01, help="Seconds between two malformed requests."),
    bucket: float = typer.Option(60.0, min=1.0, help="Seconds per reported bucket."),
    floor_seconds: float = typer.Option(
        20.0,
        "--floor-seconds",
        min=0.0,
        help="Seconds of the floor measured first: a raw zenoh echo at --hz, same payload sizes (0 skips it).",
    ),
    out: Path | None = out_option("benchmarks.md", "Markdown file whose Soak section is replaced"),
    docs: bool = DOCS_OPTION,
) -> None:
    """Soak: server, fail-safe controller on Meta-World, supervisor, trainer and malformed requests at once.

    Before the soak it measures the floor: a raw zenoh-python echo at the controller's rate.
    Exits 1 if any executed action was late, stale or non-finite.
    """
    out = docs_output(out, docs, "benchmarks.md")
    from benchmarks.soak import run_soak

    setup_logging()
    res = run(
        run_soak,
        minutes,
        hz,
        out,
        bucket_s=bucket,
        switch_every_s=switch_every,
        push_every_s=push_every,
        malformed_every_s=malformed_every,
        floor_s=floor_seconds,
    )
    summary = {k: res[k] for k in ("executed", "rss", "targets", "totals", "floor")}
    typer.echo(json.dumps(summary, indent=1, default=str))
    typer.echo(f"wrote the Soak section of {out}")
    if not res["targets"]["no_bad_action_executed"]:
        raise typer.Exit(EXIT_FAILURE)


@bench_app.command("fleet")
def bench_fleet_cmd(
    counts: str = typer.Option("1,4,16,64", help="Robot counts, comma-separated."),
    hz: float = typer.Option(50.0, min=1.0, help="Each robot controller's rate (closed loop with think time)."),
    seconds: float = typer.Option(10.0, min=0.5, help="Length of one measured block."),
    blocks: int = typer.Option(3, min=1, help="Blocks per layout and robot count (the layouts alternate)."),
    max_processes: int = typer.Option(
        16, min=1, help="Most one-robot server processes started at once (a larger count runs one process only)."
    ),
    client_processes: int | None = typer.Option(
        None,
        "--client-processes",
        min=1,
        help="Most client processes per layout, one robot's controller each (more robots: spread round-robin); "
        "default: one per CPU.",
    ),
    quick: bool = typer.Option(False, "--quick", help="Robot counts 1 and 2, one 2 s block each (a smoke run)."),
    note: str | None = typer.Option(None, help="What else ran on the machine."),
    out: Path | None = out_option("benchmarks.md", "Markdown file whose Fleet section is replaced"),
    docs: bool = DOCS_OPTION,
    threads: bool = typer.Option(
        True, "--threads/--no-threads", help="Also run one process with an act thread per robot (serve --no-batch)."
    ),
) -> None:
    """Many robots in one server process vs one process per robot: act p50/p99 per robot, resident memory."""
    out = docs_output(out, docs, "benchmarks.md")
    from benchmarks.fleet import run_fleet_bench

    try:
        ns = tuple(int(c) for c in counts.split(",") if c.strip())
    except ValueError:
        fail(f"--counts must be comma-separated integers, got {counts!r}")
    if not ns or min(ns) < 1:
        fail(f"--counts must name robot counts >= 1, got {counts!r}")
    setup_logging()
    res = run(
        run_fleet_bench,
        out,
        counts=ns,
        hz=hz,
        seconds=seconds,
        blocks=blocks,
        max_processes=max_processes,
        **({} if client_processes is None else {"client_processes": client_processes}),
        quick=quick,
        note=note,
        threads=threads,
    )
    typer.echo(json.dumps(res["targets"], indent=1, default=str))
    typer.echo(f"wrote the Fleet section of {out}")


@bench_app.command("rollout")
def bench_rollout_cmd(
    trials: int = typer.Option(3, min=1, help="Trials per robot count and link condition."),
    counts: str = typer.Option("3,10", help="Robot counts, comma-separated (the largest is started)."),
    note: str | None = typer.Option(None, help="What else ran on the machine."),
    out: Path | None = out_option("benchmarks.md", "Markdown file whose Rollout section is replaced"),
    docs: bool = DOCS_OPTION,
) -> None:
    """One publish reaching 3 and 10 robots in network namespaces, by link condition (root)."""
    out = docs_output(out, docs, "benchmarks.md")
    from benchmarks.rollout import run_rollout_bench

    setup_logging()
    ns = tuple(int(c) for c in counts.split(",") if c.strip().isdigit())
    if not ns or min(ns) < 1:
        fail(f"--counts must name robot counts >= 1, got {counts!r}")
    run(run_rollout_bench, out, counts=ns, trials=trials, note=note)
    typer.echo(f"wrote the Rollout section of {out}")


@bench_app.command("prefetch")
def bench_prefetch_cmd(
    source: list[str] = typer.Option(
        [], "--source", help="local (the robot's store) or registry (serve --registry); repeatable. Default: both."
    ),
    steps: int = typer.Option(20, min=1, help="Cold selects per round (the prefetched plan has one step more)."),
    rounds: int = typer.Option(2, min=1, help="Rounds per source: a cold plan, then a prefetched one."),
    duration: float = typer.Option(0.2, min=0.01, help="Seconds each plan step lasts."),
    note: str | None = typer.Option(None, help="What else ran on the machine."),
    out: Path | None = out_option("benchmarks.md", "Markdown file whose Prefetch section is replaced"),
    docs: bool = DOCS_OPTION,
) -> None:
    """Select p50/p99 inside a plan (the next task prefetched) against cold selects (adapter not cached)."""
    from benchmarks.prefetch import SOURCES, run_prefetch_bench

    out = docs_output(out, docs, "benchmarks.md")
    bad = [s for s in source if s not in SOURCES]
    if bad:
        fail(f"--source must be one of {', '.join(SOURCES)}, got {', '.join(bad)}")
    setup_logging()
    kw = {"sources": tuple(source)} if source else {}
    run(run_prefetch_bench, out, steps=steps, rounds=rounds, duration_s=duration, note=note, **kw)
    typer.echo(f"wrote the Prefetch section of {out}")


@bench_app.command("install")
def bench_install_cmd(
    venv: Path | None = typer.Option(
        None, "--venv", help="Robot virtual environment to install into (created if missing; kept). Default: a new one."
    ),
    keep: bool = typer.Option(False, "--keep", help="Keep the new robot environment (its path is logged)."),
    repeat: int = typer.Option(
        5, "--repeat", min=1, help="Timed `serve` starts per install (robot and full alternate)."
    ),
    out: Path | None = out_option("benchmarks.md", "Markdown file whose Install section is replaced"),
    docs: bool = DOCS_OPTION,
    note: str | None = typer.Option(None, help="What else ran on the machine (replaces the default remark)."),
) -> None:
    """Robot install (`pip install policylib`, no torch) vs the full one: installed size, `serve` start-up time."""
    out = docs_output(out, docs, "benchmarks.md")
    from benchmarks.install import WARMUP, run_install_bench
    from policylib.cli.common import progress

    setup_logging()
    with progress("serve starts", 2 * (WARMUP + repeat)) as advance:
        run(run_install_bench, out, venv=venv, keep=keep, repeat=repeat, on_start=advance, note=note)
    typer.echo(f"wrote the Install section of {out}")


@bench_app.command("render")
def bench_render_cmd(
    out: Path | None = out_option("benchmarks.md", "Markdown file whose sections are rendered"),
    docs: bool = DOCS_OPTION,
) -> None:
    """Render every section of the document from its JSON record (``<doc dir>/benchmarks/<section>.json``)."""
    out = docs_output(out, docs, "benchmarks.md")
    from benchmarks.render import render_all

    done = render_all(out)
    if not done:
        fail(f"no benchmark records beside {out}")
    typer.echo(f"rendered {', '.join(done)} into {out}")


@bench_app.command("network")
def bench_network_cmd(
    hz: float = typer.Option(50.0, min=1.0, help="The controller's rate (its deadline is one period)."),
    short: bool = typer.Option(
        False, "--short", help="A few seconds per condition (2 s partition) instead of the long matrix."
    ),
    only: list[str] = typer.Option(
        [], "--only", help="Run only this condition (repeatable): clean, lan, wifi, loss, partition, router, freeze."
    ),
    out: Path | None = out_option(
        "benchmarks.md", "Markdown file whose Network section is replaced; controller.md beside it gets the bounds"
    ),
    tls: bool = typer.Option(
        False,
        "--tls",
        help="Over the deployment's transport: mutual TLS and the router's ACL, configs of `policylib secure init` "
        "(its own sections: Network over TLS, and the bounds over TLS).",
    ),
    docs: bool = DOCS_OPTION,
) -> None:
    """Network: the fail-safe controller over real links (network namespaces, a fault proxy) with real faults.

    Needs root, iproute2 and a source checkout (the lab lives in tests/netlab).
    Exits 1 if any executed action was late or non-finite.
    """
    out = docs_output(out, docs, "benchmarks.md")
    from benchmarks.network import run_network

    setup_logging()
    rows = run(run_network, out, short=short, hz=hz, only=list(only) or None, tls=tls)
    typer.echo(json.dumps(rows, indent=1, default=str))
    typer.echo(f"wrote the Network{' over TLS' if tls else ''} section of {out}")
    if any(r["audit"]["late_executed"] or r["audit"]["nonfinite_executed"] for r in rows):
        raise typer.Exit(EXIT_FAILURE)
