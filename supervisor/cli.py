"""``policylib-supervisor``: select tasks, prefetch adapters, read status, run plans on a robot over Zenoh.

Exit codes and the error line are those of :mod:`policylib.exitcodes`, the options those of
:mod:`policylib.cliopts` (the same as ``policylib``'s): an error reply or a plan step that
timed out exits 1, a bad option, plan or select target 2, no reply within ``--timeout`` (or
no router to connect to) 3; every error prints one ``error: ...`` line on stderr. ``--json``
prints the reply (``select``, ``status``) or the step results (``run``) as JSON.
``status --watch`` refreshes a live view of one robot or, with ``--robot '*'``, of every
serving robot (:mod:`supervisor.watch`) until Ctrl-C.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import typer

from policylib.cliopts import (
    CONNECT_OPTION,
    DEFAULT_ROBOT,
    JSON_OPTION,
    LOWLATENCY_OPTION,
    ROBOT_HELP,
    ROBOT_OPTION,
    ZENOH_CONFIG_OPTION,
    ZENOH_MODE_OPTION,
    check_zenoh_options,
    setup_logging,
)
from policylib.exitcodes import EXIT_FAILURE, OneLineErrors, fail, report_interrupt, run_app, user_errors

app = typer.Typer(
    add_completion=True,
    cls=OneLineErrors,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
    help="Supervise a policylib robot over Zenoh: select tasks, read status, run task plans.",
)

_TIMEOUT: Any = typer.Option(10.0, "--timeout", help="Seconds to wait for the robot's reply.")


def _version(value: bool) -> None:
    if value:
        from policylib import __version__

        typer.echo(f"policylib-supervisor {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """Supervise a policylib robot over Zenoh: select tasks, read status, run task plans."""


def _config(connect: list[str] | None, mode: str | None, zenoh_config: Path | None, lowlatency: bool) -> Any:
    check_zenoh_options(mode, zenoh_config, mode_flag="--mode")
    from policylib.serve import zconfig

    with user_errors():
        return zconfig.client_config(connect or None, mode=mode, config_file=zenoh_config, lowlatency=lowlatency)


def _emit_json(obj: Any) -> None:
    typer.echo(json.dumps(obj, indent=1, sort_keys=True, default=str))


@app.command()
def select(
    task: str = typer.Argument(
        ...,
        metavar="TASK-or-DIGEST",
        help="Task name, adapter digest (sha256:<64 hex>), or an unambiguous digest prefix (4+ hex digits, "
        "with or without sha256:) to make active.",
    ),
    robot: str = ROBOT_OPTION,
    connect: list[str] | None = CONNECT_OPTION,
    mode: str | None = ZENOH_MODE_OPTION,
    zenoh_config: Path | None = ZENOH_CONFIG_OPTION,
    lowlatency: bool = LOWLATENCY_OPTION,
    timeout: float = _TIMEOUT,
    as_json: bool = JSON_OPTION,
    robots: str | None = typer.Option(None, "--robots", help="Select on these robots at once (r1,r2,...)."),
    every: bool = typer.Option(False, "--all", help="Select on every serving robot (their liveliness tokens)."),
    canary: int | None = typer.Option(
        None,
        "--canary",
        min=1,
        help="With --robots/--all: select on the first K robots first; go on only if they pass.",
    ),
    until_success: int = typer.Option(
        0, "--until-success", min=0, help="--canary: successful episodes each canary must report."
    ),
    window: float = typer.Option(120.0, "--window", min=0.1, help="--canary: seconds the canaries have to pass."),
    max_errors: int | None = typer.Option(
        None, "--max-errors", min=0, help="--canary: most new error replies a canary may send over --window."
    ),
) -> None:
    """Select the robot's active task; print the adapter digest and the select time.

    With ``--robots r1,r2`` or ``--all``, on many robots at once: one line per robot (digest, select
    time, fetched/cached/loaded). With ``--canary K`` the first K go first; a canary that fails
    (an error, too few successes, too many errors) is put back on its previous adapter and the
    others are never touched (exit 1).
    """
    from supervisor.api import Supervisor

    conf = _config(connect, mode, zenoh_config, lowlatency)
    if robots is not None or every:
        _fleet_select(task, conf, robots, every, timeout, as_json, canary, until_success, window, max_errors)
        return
    with user_errors(), Supervisor(robot, conf, timeout=timeout) as sup:
        ack = sup.select(task)
    if as_json:
        _emit_json(ack.model_dump())
        return
    typer.echo(f"{ack.task} {ack.adapter} select {ack.select_ms:.3f} ms{' (cached)' if ack.cached else ''}")
    if ack.warning:
        typer.echo(f"warning: selected {ack.warning}", err=True)


def _fleet_select(
    task: str, conf: Any, robots: str | None, every: bool, timeout: float, as_json: bool, *canary: Any
) -> None:
    """``select --robots/--all [--canary K ...]``: print one line per robot; exit 1 on any failure."""
    from supervisor.rollout import FleetSupervisor, RolloutReport, parse_robots

    if robots is not None and every:
        fail("give --robots or --all, not both", 2)
    k, until_success, window, max_errors = canary
    with user_errors(), FleetSupervisor(conf, timeout=max(timeout, 60.0)) as fleet:
        ids = parse_robots(robots) if robots is not None else fleet.serving()
        if not ids:
            fail("no robot is serving", 3)
        if k is None:
            report = RolloutReport(task, [], ids, fleet.select(task, ids))
        else:
            report = fleet.rollout(
                task, ids, canaries=k, until_success=until_success, window_s=window, max_errors=max_errors
            )
    if as_json:
        _emit_json(report.to_json())
    else:
        for a in report.acks:
            line = f"{a.adapter} select {a.select_ms:.3f} ms {a.source}" if a.ok else f"error {a.error}"
            typer.echo(f"{a.robot:<12} {'canary ' if a.robot in report.canaries else ''}{line}")
        for a in report.restored:
            typer.echo(f"{a.robot:<12} restored {a.adapter if a.ok else 'FAILED: ' + str(a.error)}")
        if report.failure:
            typer.echo(f"canary failed: {report.failure}; untouched: {', '.join(report.rest) or '-'}")
    if not report.ok:
        fail(report.failure or f"{sum(not a.ok for a in report.acks)} robot(s) failed", EXIT_FAILURE)


@app.command()
def prefetch(
    tasks: list[str] = typer.Argument(..., metavar="TASK...", help="Tasks (or adapter digests) to prefetch."),
    robot: str = ROBOT_OPTION,
    connect: list[str] | None = CONNECT_OPTION,
    mode: str | None = ZENOH_MODE_OPTION,
    zenoh_config: Path | None = ZENOH_CONFIG_OPTION,
    lowlatency: bool = LOWLATENCY_OPTION,
    timeout: float = typer.Option(60.0, "--timeout", help="Seconds to wait for each robot's reply (fetches included)."),
    as_json: bool = JSON_OPTION,
    robots: str | None = typer.Option(None, "--robots", help="Prefetch on these robots at once (r1,r2,...)."),
    every: bool = typer.Option(False, "--all", help="Prefetch on every serving robot (their liveliness tokens)."),
) -> None:
    """Load and verify tasks' adapters into the robots' caches (fetched from the registry by a
    ``serve --registry`` robot that lacks them); the active task never changes.

    One line per robot and task: the digest and ``cached``/``loaded``/``fetched``, or the error's
    code. Exit 1 if any task failed on any robot.
    """
    from supervisor.api import Supervisor
    from supervisor.rollout import FleetSupervisor, RobotPrefetch, parse_robots

    if robots is not None and every:
        fail("give --robots or --all, not both", 2)
    conf = _config(connect, mode, zenoh_config, lowlatency)
    with user_errors():
        if robots is None and not every:  # one robot: its errors exit as `select`'s do
            with Supervisor(robot, conf, timeout=timeout) as sup:
                reply = sup.prefetch(tasks)
            answers = [RobotPrefetch(robot, list(reply.results), reply.active_task, reply.adapter)]
        else:
            with FleetSupervisor(conf, timeout=timeout) as fleet:
                ids = parse_robots(robots) if robots is not None else fleet.serving()
                if not ids:
                    fail("no robot is serving", 3)
                answers = fleet.prefetch(tasks, ids)
    for a in answers:
        if as_json:
            typer.echo(json.dumps(a.to_json(), sort_keys=True))
            continue
        if a.error is not None:
            typer.echo(f"{a.robot:<12} error {a.error}")
        for r in a.results:
            line = f"{r.adapter} {r.source}" if r.ok else f"error {r.error}: {r.message}"
            typer.echo(f"{a.robot:<12} {r.task:<24} {line}")
    failed = sum(not a.ok for a in answers)
    if failed:
        fail(f"the prefetch failed on {failed} robot(s)", EXIT_FAILURE)


def _by_code(codes: dict[str, int]) -> str:
    """`` (bad_obs 2, unknown_task 1)`` for the error counts by code (empty without errors)."""
    return f" ({', '.join(f'{c} {n}' for c, n in sorted(codes.items()))})" if codes else ""


def _trust_line(st: Any) -> str:
    """The trust policy and the active adapter's signer (of a ``StatusReply``), as ``status`` prints them."""
    if not st.trust_policy:
        return "off (adapters are not verified)"
    return f"on, active adapter signed by {st.signer}" if st.signer else "on"


def _watch(robot: str, conf: Any, timeout: float, interval: float, count: int | None, as_json: bool) -> None:
    """``status --watch``: the live view of ``robot`` (``*``: every serving robot) until Ctrl-C."""
    from policylib.serve import protocol, zconfig
    from supervisor.watch import Watch, run_watch

    with user_errors():
        if robot != "*":
            protocol.validate_robot(robot)
        with zconfig.open_session(conf) as session:
            run_watch(Watch(session, robot, timeout), interval=interval, count=count, as_json=as_json, echo=typer.echo)


@app.command()
def status(
    robot: str = typer.Option(DEFAULT_ROBOT, "--robot", "-r", help=ROBOT_HELP + " With --watch, * for every robot."),
    connect: list[str] | None = CONNECT_OPTION,
    mode: str | None = ZENOH_MODE_OPTION,
    zenoh_config: Path | None = ZENOH_CONFIG_OPTION,
    lowlatency: bool = LOWLATENCY_OPTION,
    timeout: float = _TIMEOUT,
    as_json: bool = JSON_OPTION,
    watch: bool = typer.Option(
        False,
        "--watch",
        "-w",
        help="Refresh a live view until Ctrl-C: active task, adapter, act rate, server-side act p50/p99, "
        "errors by code (--json: one JSON object per robot and refresh).",
    ),
    interval: float = typer.Option(1.0, "--interval", min=0.1, help="Seconds between two refreshes (--watch)."),
    count: int | None = typer.Option(None, "--count", min=1, help="Stop after this many refreshes (--watch)."),
    every: bool = typer.Option(
        False,
        "--all",
        help="Every serving robot, one line each (the view of --watch --robot '*'; once without --watch).",
    ),
) -> None:
    """Print the robot's status: active task, adapter, base, cached tasks, counters (--watch: a live view)."""
    from supervisor.api import Supervisor

    conf = _config(connect, mode, zenoh_config, lowlatency)
    if every:
        robot, count, watch = "*", count if watch else 1, True
    if watch:
        _watch(robot, conf, timeout, interval, count, as_json)
        return
    if robot == "*":
        fail("--robot * (every robot) needs --watch; `policylib robots` lists the serving robots")
    with user_errors(), Supervisor(robot, conf, timeout=timeout) as sup:
        st = sup.status()
    if as_json:
        _emit_json(st.model_dump())
        return
    typer.echo(
        f"robot        {st.robot}\nactive task  {st.active_task}\nadapter      {st.adapter}\n"
        f"base         {st.base}\ncached       {', '.join(st.cached_tasks) or '-'}\n"
        f"tasks        {', '.join(st.tasks) or '-'}\nserved       {st.served}\nacts         {st.acts}\n"
        f"errors       {st.errors}{_by_code(st.errors_by_code)}\n"
        f"uptime       {st.uptime_s:.1f} s\n"
        + (
            f"act (server) p50 {st.act_us['p50']:.0f} µs, p99 {st.act_us['p99']:.0f} µs (last {st.act_us['n']:.0f})\n"
            if st.act_us
            else ""
        )
        + f"act polling  {f'{st.act_poll_us:g} µs window' if st.act_poll_us else 'off'}\n"
        + f"network      {', '.join(st.listeners) or 'no listeners'}; {st.routers} router(s), {st.peers} peer(s)\n"
        + f"trust        {_trust_line(st)}\n"
        + "".join(f"below bar    {t}: {text}\n" for t, text in sorted(st.below_bar.items()))
        + f"version      {st.version} (protocol {st.protocol})"
    )


@app.command()
def run(
    plan: Path = typer.Argument(..., help="Plan YAML (see examples/plan.yaml)."),
    robot: str | None = typer.Option(None, "--robot", "-r", help=ROBOT_HELP + " Default: the plan's, else robot0."),
    connect: list[str] | None = CONNECT_OPTION,
    mode: str | None = ZENOH_MODE_OPTION,
    zenoh_config: Path | None = ZENOH_CONFIG_OPTION,
    lowlatency: bool = LOWLATENCY_OPTION,
    timeout: float = _TIMEOUT,
    wait: float = typer.Option(10.0, help="Seconds to wait for the robot to answer before starting."),
    as_json: bool = typer.Option(
        False, "--json", help="Print one JSON object per step (task, outcome, episodes, ...) instead of a line."
    ),
    prefetch: bool = typer.Option(
        True,
        "--prefetch/--no-prefetch",
        help="Prefetch the next step's task while a step runs; --no-prefetch: never, whatever the plan says.",
    ),
) -> None:
    """Run a task plan: each step selects a task, then waits for a duration, a success or N episodes."""
    from supervisor.api import Supervisor, load_plan

    conf = _config(connect, mode, zenoh_config, lowlatency)
    done: list[Any] = []
    p: Any = None  # the plan, once loaded
    with report_interrupt(lambda: _partial_run(done, p)), user_errors():
        p = load_plan(plan)
        if not prefetch:
            p = p.model_copy(update={"prefetch": False})
        with Supervisor(robot or p.robot or DEFAULT_ROBOT, conf, timeout=timeout) as sup:
            sup.wait_ready(timeout=wait)

            def on_step(r: Any) -> None:
                done.append(r)
                if as_json:
                    typer.echo(json.dumps(r.to_json(), sort_keys=True))
                    return
                typer.echo(
                    f"{r.task:<24} {r.outcome:<9} {r.elapsed_s:7.1f} s  {r.successes}/{r.episodes} success  "
                    f"select {r.select_ms:.3f} ms{' (cached)' if r.cached else ''}  {r.adapter}"
                )

            results = sup.run(p, on_step=on_step)
    if not all(r.ok for r in results):
        fail(f"{sum(not r.ok for r in results)} step(s) timed out", EXIT_FAILURE)


def _partial_run(done: list[Any], plan: Any) -> str:
    """What an interrupted ``run`` did: the steps finished, their outcomes, the step cut short."""
    total = len(plan.steps) * plan.repeat if plan is not None else "?"
    finished = ", ".join(f"{r.task} {r.outcome} {r.successes}/{r.episodes}" for r in done)
    return f"{len(done)} of {total} plan step(s) done" + (f": {finished}" if finished else "")


def main() -> None:
    """Console-script entry point (``policylib-supervisor``)."""
    setup_logging(level=logging.WARNING)
    run_app(app)


if __name__ == "__main__":
    main()
