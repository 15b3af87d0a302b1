"""A first run as a new user meets it: usage errors as one line, flags without a value type,
the supervisor's completion, the exit code of an unknown task, Ctrl-C that says what was done,
and the robot install's missing extras said before anything starts."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import typer
from service_helpers import REPO, stop_server, subprocess_env
from typer.testing import CliRunner

from policylib.cli.app import app as policylib_app
from policylib.exitcodes import EXIT_INTERRUPTED, EXIT_USAGE, missing_extra
from policylib.serve.zconfig import free_port, tcp_endpoint
from supervisor.cli import app as supervisor_app

#: Modules of the train extra made missing (what a robot install lacks).
TRAIN_MODULES = ("gymnasium", "metaworld", "mujoco", "torch")
SHIPPED_TASKS = ("window-open-v3", "hammer-v3", "drawer-open-v3")


def _env(**extra: str) -> dict[str, str]:
    return subprocess_env(PYTHONUNBUFFERED="1", **extra)


def _run(*args: str, module: str = "policylib", env: dict | None = None) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", module, *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=REPO, env=env or _env())


def _popen(args: list[str], env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, *args], cwd=REPO, env=env or _env(), text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )


def _one_error_line(stderr: str, *needles: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    for needle in needles:
        assert needle in lines[0], stderr
    return lines[0]


def _robot_install(tmp_path: Path) -> dict[str, str]:
    """An environment in which the train extra's modules do not import (as on a robot install)."""
    block = tmp_path / "no-train-extra"
    block.mkdir(exist_ok=True)
    for name in TRAIN_MODULES:
        (block / f"{name}.py").write_text(
            f"raise ModuleNotFoundError({f'No module named {name!r}'!r}, name={name!r})\n"
        )
    return _env(PYTHONPATH=os.pathsep.join([str(block), str(REPO), os.environ.get("PYTHONPATH", "")]))


# --------------------------------------------------------------------------- usage errors and help


@pytest.mark.parametrize(
    "module, args, needle",
    [
        ("policylib", ["--bogus"], "No such option: --bogus (see 'python -m policylib --help')"),
        (
            "policylib",
            ["eval", "--task", "reach-v3"],
            "Missing option '--policy' (see 'python -m policylib eval --help')",
        ),
        ("policylib", ["adapters", "list", "--bogus"], "(see 'python -m policylib adapters list --help')"),
        ("policylib", ["eval", "--policy", "p", "--task", "t", "--episodes", "many"], "Invalid value for '--episodes'"),
        ("policylib", ["no-such-command"], "No such command 'no-such-command'"),
        ("supervisor", ["--bogus"], "No such option: --bogus (see 'python -m supervisor --help')"),
        ("supervisor", ["select"], "Missing argument 'TASK-or-DIGEST' (see 'python -m supervisor select --help')"),
        ("supervisor", ["status", "--interval", "0"], "Invalid value for '--interval'"),
    ],
)
def test_a_usage_error_is_one_error_line_with_exit_2(module, args, needle):
    p = _run(*args, module=module)
    assert p.returncode == EXIT_USAGE
    _one_error_line(p.stderr, needle)
    assert "╭" not in p.stderr and "Usage:" not in p.stderr


def test_a_group_without_a_command_still_prints_its_help():
    res = CliRunner().invoke(policylib_app, ["adapters"])
    assert "Usage:" in res.output and "error:" not in res.output


def _commands(group: typer.core.TyperGroup, path: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out = [path]
    for name, cmd in group.commands.items():
        out += _commands(cmd, (*path, name)) if hasattr(cmd, "commands") else [(*path, name)]
    return out


@pytest.mark.parametrize("app", [policylib_app, supervisor_app], ids=["policylib", "policylib-supervisor"])
def test_no_flag_shows_a_value_type_in_help(app):
    """A flag takes no value (``--json``, not ``--json true``): help shows no ``<bool>`` anywhere."""
    commands = _commands(typer.main.get_command(app))
    assert len(commands) > 3
    for path in commands:
        res = CliRunner().invoke(app, [*path, "--help"], terminal_width=200)
        assert res.exit_code == 0, (path, res.output)
        assert "<bool>" not in res.output, (path, res.output)
    res = CliRunner().invoke(policylib_app, ["eval", "--json", "true", "--policy", "p", "--task", "t"])
    assert res.exit_code == EXIT_USAGE and "unexpected extra argument(s) (true)" in res.stderr


def test_the_supervisor_completes_commands_and_options():
    script = "from supervisor.cli import app; app(prog_name='policylib-supervisor')"
    env = _env(_POLICYLIB_SUPERVISOR_COMPLETE="complete_bash", COMP_WORDS="policylib-supervisor st", COMP_CWORD="1")
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode == 0 and p.stdout.split() == ["status"], p.stderr
    env.update(COMP_WORDS="policylib-supervisor status --wa", COMP_CWORD="2")
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode == 0 and p.stdout.split() == ["--watch"], p.stderr
    help_text = CliRunner().invoke(supervisor_app, ["--help"]).output
    assert "--install-completion" in help_text and "--show-completion" in help_text


def test_the_bench_extra_covers_what_the_benchmarks_import():
    for name in ("psutil", "websockets", "grpc"):
        assert missing_extra(ModuleNotFoundError(f"No module named {name!r}", name=name)) == "bench"


# --------------------------------------------------------------------------- a served robot


@pytest.fixture(scope="module")
def robot(tmp_path_factory):
    """``policylib serve`` on the shipped library, on loopback."""
    from policylib.library import open_library

    d = tmp_path_factory.mktemp("first-run")
    open_library(d / "store")
    endpoint = tcp_endpoint(free_port())
    cmd = [sys.executable, "-m", "policylib", "serve", "--store", str(d / "store"), "--listen", endpoint]
    cmd += ["--task", SHIPPED_TASKS[0]]
    log = open(d / "serve.log", "wb")
    proc = subprocess.Popen(cmd, cwd=REPO, env=_env(), stdout=log, stderr=subprocess.STDOUT)
    try:
        p = _run("status", "-e", endpoint, "--timeout", "60", module="supervisor")
        assert p.returncode == 0, (d / "serve.log").read_text()[-2000:]
        yield endpoint
    finally:
        stop_server(proc)
        log.close()


def test_selecting_a_task_the_robot_lacks_exits_2(robot):
    p = _run("select", "reach-v3", "-e", robot, module="supervisor")
    assert p.returncode == EXIT_USAGE
    _one_error_line(p.stderr, "unknown_task")


def test_ctrl_c_during_a_plan_says_which_steps_were_done(robot, tmp_path):
    plan = tmp_path / "plan.yaml"
    steps = [{"task": SHIPPED_TASKS[1], "duration": 0.5}, {"task": SHIPPED_TASKS[0], "duration": 600}]
    plan.write_text(json.dumps({"robot": "robot0", "steps": steps}))  # JSON is YAML
    proc = _popen(["-m", "supervisor", "run", str(plan), "-e", robot])
    try:
        first = proc.stdout.readline()  # the first step's line: it ended
        assert first.startswith(SHIPPED_TASKS[1]), first + proc.stderr.read()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        stop_server(proc)
    assert proc.returncode == EXIT_INTERRUPTED
    assert err.strip().splitlines()[-1].startswith(f"interrupted: 1 of 2 plan step(s) done: {SHIPPED_TASKS[1]} "), err


# --------------------------------------------------------------------------- Ctrl-C in eval and demo


def test_ctrl_c_during_eval_prints_the_episodes_done(tmp_path):
    from policylib.library import open_library

    st = open_library(tmp_path / "store")
    base = tmp_path / "base.safetensors"
    base.write_bytes(st.get(st.list_objects("base")[0]))
    proc = _popen(["-m", "policylib", "eval", "--policy", str(base), "--task", "reach-v3", "--episodes", "500"])
    try:
        started = proc.stderr.readline()
        assert started.startswith("evaluating ") and "on reach-v3: 500 episodes" in started, started
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        stop_server(proc)
    assert proc.returncode == EXIT_INTERRUPTED and out == ""
    line = err.strip().splitlines()[-1]
    assert re.fullmatch(
        r"interrupted: reach-v3: (no episode finished of 500|\d+ of 500 episodes done, success \S+% \(\d+/\d+\), "
        r"95% Wilson \[\S+%, \S+%\])",
        line,
    ), err


def test_ctrl_c_during_the_demo_prints_the_tasks_done():
    args = ["-m", "policylib", "demo", "--tasks", ",".join(SHIPPED_TASKS), "--episodes-per-task", "2"]
    proc = _popen([*args, "--port", str(free_port())])
    try:
        for line in proc.stdout:  # the library line, the trust line, then one line per task done
            if "successful episodes" in line:
                break
        else:
            raise AssertionError(proc.stderr.read())
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        stop_server(proc)
    assert proc.returncode == EXIT_INTERRUPTED, err
    assert re.search(rf"^interrupted: [12] task\(s\) done: {SHIPPED_TASKS[0]} \d/2", err, re.M), err


# --------------------------------------------------------------------------- the robot install


def test_demo_says_it_needs_the_train_extra_before_serving(tmp_path):
    p = _run("demo", "--port", str(free_port()), env=_robot_install(tmp_path))
    assert p.returncode == EXIT_USAGE and "serving" not in p.stdout, p.stdout
    _one_error_line(p.stderr, "pip install 'policylib[train]'")


def test_the_robot_controller_example_names_the_train_extra(tmp_path):
    example = str(REPO / "examples" / "robot_controller.py")
    p = subprocess.run(
        [sys.executable, example, "--connect", tcp_endpoint(free_port())],
        capture_output=True, text=True, timeout=120, env=_robot_install(tmp_path), cwd=REPO,
    )  # fmt: skip
    assert p.returncode == EXIT_USAGE and "Traceback" not in p.stderr
    _one_error_line(p.stderr, "pip install 'policylib[train]'", "runs Meta-World")


def test_events_says_when_it_reaches_nothing():
    endpoint = tcp_endpoint(free_port())
    proc = _popen(["-m", "policylib", "events", "-e", endpoint])
    try:
        assert proc.stderr.readline().startswith(f"following policylib/*/events/** (peer, connecting to {endpoint})")
        warning = proc.stderr.readline()
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=60)
    finally:
        stop_server(proc)
    assert warning.startswith("warning: nothing reachable after 3 s") and endpoint in warning, warning
    assert "is a robot or a router running there?" in warning


def test_an_import_failed_by_a_ctrl_c_is_reported_as_the_interrupt_and_other_import_errors_pass():

    from policylib.exitcodes import report_interrupt

    def failed_by_ctrl_c():
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise ImportError("initialization failed") from None  # as MuJoCo's import does

    with pytest.raises(typer.Exit) as info:
        with report_interrupt(lambda: "nothing done"):
            failed_by_ctrl_c()
    assert info.value.exit_code == EXIT_INTERRUPTED
    signal.signal(signal.SIGINT, signal.default_int_handler)  # the handler ignores later ones
    with pytest.raises(ImportError, match="no module named x"):
        with report_interrupt(lambda: "nothing done"):
            raise ImportError("no module named x")
