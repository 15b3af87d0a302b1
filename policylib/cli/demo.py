"""``policylib demo``: server, Meta-World controller and supervisor over Zenoh on loopback.

The policy server runs in this process on a scratch copy of a library's store; a
:class:`~policylib.serve.controller.Controller` (in a thread) runs Meta-World episodes with
actions fetched over Zenoh; a supervisor cycles the active task through the library's
tasks. The demo prints per-task success and act latency.
"""

from __future__ import annotations

import logging
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

import typer

from policylib.cli.common import check_task
from policylib.cliopts import LOG_FORMAT_OPTION, ROBOT_OPTION, VERBOSE_OPTION, setup_logging
from policylib.errors import AdapterError
from policylib.exitcodes import EXIT_FAILURE, report_interrupt, require_extra, user_errors
from policylib.library import LIBRARY_DIR, listing_path, open_library, read_listing
from policylib.serve.hostqos import CONTROLLER_SPIN_US
from policylib.spec import EPISODE_STEPS
from policylib.stats import percentiles

#: What the demo's controller imports (Meta-World episodes): the ``train`` extra.
_CONTROLLER_MODULES = ("gymnasium", "mujoco", "metaworld")
_COLUMNS = ("task", "success", "library", "held-out", "act p50 ms", "act p99 ms", "acts", "select ms")


def demo_cmd(
    episodes_per_task: int = typer.Option(3, help="Episodes the supervisor waits for on each task."),
    max_steps: int = typer.Option(EPISODE_STEPS, help="Steps per episode (Meta-World episodes are 500 steps)."),
    tasks: list[str] | None = typer.Option(
        None, "--tasks", help="Tasks to cycle through (comma-separated or repeated; default: all tasks of the library)."
    ),
    placeholder: bool = typer.Option(
        False,
        "--placeholder",
        help="Build and use a PLACEHOLDER library of random, untrained adapters in a temp dir (success ~0).",
    ),
    library: Path | None = typer.Option(None, help="Library directory (default: the shipped policylib/library/data)."),
    robot: str = ROBOT_OPTION,
    port: int | None = typer.Option(None, help="Loopback port (default 7447, or a free one if it is busy)."),
    seed: int = typer.Option(1000, help="Seed of the evaluation envs."),
    step_timeout: float = typer.Option(600.0, help="Seconds the supervisor waits for a task's episodes."),
    log_format: str | None = LOG_FORMAT_OPTION,
    verbose: bool = VERBOSE_OPTION,
) -> None:
    """The embedded demo: server + Meta-World controller + supervisor over Zenoh on loopback.

    Starts the policy server (in-process) on a copy of the library's store, a controller that
    runs Meta-World episodes with actions fetched over Zenoh, and a supervisor that cycles
    the active task; prints per-task success and act latency. Exits 1 if a task's episodes
    did not finish within --step-timeout.
    """
    from rich.console import Console

    setup_logging(verbose, level=logging.WARNING, fmt=log_format)
    require_extra("train", _CONTROLLER_MODULES)  # before anything is served
    console = Console(width=None if sys.stdout.isatty() else 120)  # full table when piped to a log
    done: list[Any] = []
    with (
        report_interrupt(lambda: _partial_demo(done)),
        user_errors(),
        tempfile.TemporaryDirectory(prefix="policylib-demo-") as tmp,
    ):
        lib_dir = _library_dir(console, Path(tmp), placeholder, library)
        lib_tasks, measured, is_placeholder = read_demo_listing(lib_dir)
        chosen = _choose_tasks(tasks, lib_tasks, lib_dir)
        endpoint = _endpoint(port)
        console.print(
            f"library {lib_dir}{' [yellow](placeholder)[/]' if is_placeholder else ''}: "
            f"tasks {', '.join(chosen)}; serving robot {robot} on {endpoint}"
        )

        store = open_library(Path(tmp) / "store", lib_dir)  # a scratch copy: the demo never writes into the library
        results, latency, status = _run(
            console, store, robot, endpoint, chosen, episodes_per_task, step_timeout, max_steps, seed, done
        )
        _print_report(console, robot, results, latency, measured, is_placeholder, status)
    if any(r.outcome == "timeout" for r in results):
        raise typer.Exit(EXIT_FAILURE)


def _partial_demo(done: list[Any]) -> str:
    """What an interrupted demo ran: each finished task's successful episodes."""
    if not done:
        return "no task finished its episodes"
    return f"{len(done)} task(s) done: " + ", ".join(f"{r.task} {r.successes}/{r.episodes}" for r in done)


def read_demo_listing(directory: Path) -> tuple[list[str], dict[str, tuple[float | None, float | None]], bool]:
    """Tasks, measured success per task (early stopping, held-out), and the placeholder flag of a listing.

    :param directory: a library directory (``library.json`` and ``store/``).
    :raises AdapterError: no listing or store there (the message says what to do).
    :return: ``(sorted tasks, {task: (eval_success, heldout.success), None where absent}, placeholder)``.
    """

    directory = Path(directory)
    if not listing_path(directory).is_file() or not (directory / "store" / "store.json").is_file():
        raise AdapterError(
            f"no policy library at {directory} (needs library.json and store/); run "
            "`policylib demo --placeholder` for a placeholder library of random adapters, "
            "or build the real one with `policylib library build`"
        )
    lib = read_listing(directory)
    tasks = lib.get("tasks") or {}

    def number(v: Any) -> float | None:
        return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else None

    success = {
        t: (number(e.get("eval_success")), number((e.get("heldout") or {}).get("success"))) for t, e in tasks.items()
    }
    return sorted(tasks), success, bool(lib.get("placeholder", False))


def _library_dir(console: Any, tmp: Path, placeholder: bool, library: Path | None) -> Path:
    if not placeholder:
        return library or LIBRARY_DIR
    from policylib.library.placeholder import build_placeholder_library

    lib_dir = tmp / "library"
    console.print(
        f"[bold yellow]PLACEHOLDER library[/]: random, untrained adapters (expect ~0 success); building it in {lib_dir} ..."
    )
    build_placeholder_library(lib_dir)
    return lib_dir


def _choose_tasks(tasks: list[str] | None, lib_tasks: list[str], lib_dir: Path) -> list[str]:
    chosen = [t for item in (tasks or []) for t in item.split(",") if t] or lib_tasks
    for t in chosen:
        check_task(t)
    if not chosen:
        raise AdapterError(f"the library at {lib_dir} lists no tasks")
    return chosen


def _endpoint(port: int | None) -> str:
    from policylib.serve import zconfig

    endpoint = zconfig.tcp_endpoint(port or 7447)
    if port is None and zconfig.port_in_use(endpoint):
        endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    return endpoint


class _ControllerThread(threading.Thread):
    """Runs the controller's episodes until stopped; keeps the error that ended it, if any."""

    def __init__(self, controller: Any) -> None:
        super().__init__(name="demo-controller", daemon=True)
        self.controller = controller
        self.stop = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            while not self.stop.is_set():
                self.controller.episode(self.stop)
        except BaseException as e:  # reported by the demo
            self.error = e
        finally:
            self.controller.close()


def _demo_trust(console: Any, store: Any, tasks: list[str]) -> Any:
    """The demo's trust policy: the DEMO key that signs the shipped library, if every task is signed.

    A library whose adapters are not all signed (e.g. one made by ``policylib library build``)
    runs without a trust policy, and the demo says so.
    """
    from policylib.library.signing import DEMO_PUBLIC_KEY
    from policylib.trust import TrustSet

    unsigned = [t for t in tasks if not store.signatures(store.resolve(t))]
    if unsigned:
        console.print(f"[yellow]unsigned tasks ({', '.join(unsigned)}): the demo runs without a trust policy[/]")
        return None
    console.print(f"trusting the DEMO key {DEMO_PUBLIC_KEY.name} (demo only: never trust it on a robot)")
    return TrustSet.from_paths([DEMO_PUBLIC_KEY])


def _run(
    console: Any,
    store: Any,
    robot: str,
    endpoint: str,
    chosen: list[str],
    episodes_per_task: int,
    step_timeout: float,
    max_steps: int,
    seed: int,
    done: list[Any],
) -> tuple[list[Any], dict[str, list[float]], Any]:
    """Serve, control and supervise; return the plan's step results, act latencies and the final status.

    ``done`` gets each step's result as it ends (what an interrupt reports)."""
    from policylib.serve import zconfig
    from policylib.serve.client import PolicyClient
    from policylib.serve.controller import Controller
    from policylib.serve.server import PolicyServer
    from policylib.train.envs import make_env
    from supervisor.api import Plan, PlanStep, Supervisor

    trust = _demo_trust(console, store, chosen)
    server = PolicyServer(store, robot=robot, config=zconfig.server_config(listen=[endpoint]), trust=trust)
    plan = Plan(robot=robot, steps=[PlanStep(task=t, episodes=episodes_per_task, timeout=step_timeout) for t in chosen])

    def on_step(r: Any) -> None:
        done.append(r)
        console.print(
            f"  {r.task}: {r.successes}/{r.episodes} successful episodes "
            f"(select {r.select_ms:.2f} ms{', cached' if r.cached else ''}; {r.outcome})"
        )

    # the controller polls for each action's reply, as examples/robot_controller.py does
    with (
        server,
        PolicyClient(robot, zconfig.client_config([endpoint]), spin_us=CONTROLLER_SPIN_US) as client,
        Supervisor(robot, zconfig.client_config([endpoint])) as sup,
    ):
        client.wait_ready()
        controller = Controller(client, lambda task: make_env(task, seed, evaluation=True), max_steps=max_steps)
        thread = _ControllerThread(controller)
        sup.select(chosen[0])  # before the controller starts, so its first episode is on the plan
        thread.start()
        try:
            results = sup.run(plan, on_step=on_step)
        finally:
            thread.stop.set()
            thread.join(timeout=30)
        if thread.error is not None:
            raise thread.error
        return results, controller.latency, client.status()


def _print_report(
    console: Any,
    robot: str,
    results: list[Any],
    latency: dict[str, list[float]],
    measured: dict[str, tuple[float | None, float | None]],
    is_placeholder: bool,
    st: Any,
) -> None:
    from rich.table import Table

    table = Table(title=f"policylib demo: robot {robot}" + (" (PLACEHOLDER adapters)" if is_placeholder else ""))
    for col in _COLUMNS:
        table.add_column(col, justify="left" if col == "task" else "right", no_wrap=True)
    for r in results:
        lat = percentiles(latency.get(r.task, []), 1e3)
        lib_s, held = measured.get(r.task, (None, None))
        table.add_row(
            r.task,
            f"{r.successes}/{r.episodes}",
            "-" if lib_s is None else f"{lib_s:.0%}",
            "-" if held is None else f"{held:.1%}",
            f"{lat['p50']:.3f}",
            f"{lat['p99']:.3f}",
            str(lat["n"]),
            f"{r.select_ms:.2f}",
        )
    console.print(table)
    console.print(
        "success: episodes of this demo; library: early-stopping success when the library was built; "
        "held-out: `policylib library evaluate` (seeds no training used); "
        "act: round trip over Zenoh as seen by the controller (server in this process)."
    )
    console.print(
        f"server: {st.served} requests served, {st.errors} error replies (task_mismatch when a select "
        f"interrupts an episode), cached tasks {', '.join(st.cached_tasks)}"
    )
