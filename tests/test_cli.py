"""The command lines as a user meets them: version, help, and the documented exit codes
(0 ok, 1 failure, 2 bad usage or input, 3 not reachable) with one ``error:`` line."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import pytest
import typer
from conftest import REPO, run_cli
from typer.testing import CliRunner

from adapters_store import formats
from adapters_store.errors import CorruptObject, InvalidName, LockTimeout, UnknownTask
from policylib import __version__, cliopts, exitcodes
from policylib.cli import common
from policylib.errors import AdapterError, ConfigError, UnknownTaskError
from policylib.exitcodes import EXIT_FAILURE, EXIT_OK, EXIT_UNREACHABLE, EXIT_USAGE
from policylib.files.checks import check_adapter_task
from policylib.serve import protocol, zconfig


def _unused_endpoint() -> str:
    return zconfig.tcp_endpoint(zconfig.free_port())


def _supervisor(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "supervisor.cli", *args], capture_output=True, text=True, timeout=120, cwd=REPO
    )


def _one_error_line(stderr: str, match: str) -> None:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and match in lines[0], stderr
    assert "Traceback" not in stderr


def test_version():
    p = run_cli("--version")
    assert p.returncode == EXIT_OK and p.stdout.strip() == f"policylib {__version__}"


@pytest.mark.parametrize("flag", ["-h", "--help"])
def test_help(flag):
    p = run_cli(flag)
    assert p.returncode == EXIT_OK and "Usage:" in p.stdout
    for command in ("train-base", "finetune", "eval", "serve", "push", "demo", "adapters", "library", "report"):
        assert command in p.stdout
    if importlib.util.find_spec("policylib.cli.sweep") is not None:
        assert "sweep" in p.stdout
    sub = run_cli("adapters", "list", "-h")  # -h on sub-commands too
    assert sub.returncode == EXIT_OK and "--store" in sub.stdout


def test_bad_usage_exits_2(tmp_path):
    p = run_cli("no-such-command", check=False)
    assert p.returncode == EXIT_USAGE and "No such command 'no-such-command'" in p.stderr
    p = run_cli("eval", "--task", "reach-v3", check=False)  # --policy missing
    assert p.returncode == EXIT_USAGE and "Missing option '--policy'" in p.stderr
    p = run_cli("push", str(tmp_path / "a.safetensors"), "--task", "t", "--mode", "mesh", check=False)
    assert p.returncode == EXIT_USAGE
    _one_error_line(p.stderr, "--mode must be peer or client, got 'mesh'")
    p = run_cli(
        "push", str(tmp_path / "a.safetensors"), "--task", "t", "--zenoh-config", str(tmp_path / "z"), check=False
    )
    assert p.returncode == EXIT_USAGE
    _one_error_line(p.stderr, "z: no such file")
    p = _supervisor("select", "reach-v3", "--zenoh-mode", "mesh")
    assert p.returncode == EXIT_USAGE
    _one_error_line(p.stderr, "--mode must be peer or client, got 'mesh'")


def _shipped_adapter(tmp_path, task: str = "drawer-open-v3"):
    """A file holding the shipped library's adapter of ``task`` (a real, verified adapter)."""
    from policylib.library import read_listing
    from policylib.library.seed import read_object

    path = tmp_path / f"{task}.actor.safetensors"
    path.write_bytes(read_object(read_listing()["tasks"][task]["adapter"]))
    return path


def test_an_unreachable_robot_exits_3(tmp_path):
    adapter = _shipped_adapter(tmp_path)
    endpoint = _unused_endpoint()
    p = run_cli(
        "push",
        str(adapter),
        "--task",
        "drawer-open-v3",
        "--robot",
        "nobody",
        "--connect",
        endpoint,
        "--timeout",
        "1",
        check=False,
    )
    assert p.returncode == EXIT_UNREACHABLE
    _one_error_line(p.stderr, "timeout: the server for robot 'nobody' did not answer within 1 s")
    p = _supervisor("status", "--robot", "nobody", "--connect", endpoint, "--timeout", "1")
    assert p.returncode == EXIT_UNREACHABLE
    _one_error_line(p.stderr, "timeout: no reply on policylib/nobody/status within ")  # the time waited:
    _one_error_line(p.stderr, "queries, each ended without a reply)")  # nobody serves it: asked again until the timeout


def test_no_router_exits_3(tmp_path):
    endpoint = _unused_endpoint()
    p = _supervisor("select", "reach-v3", "--mode", "client", "--connect", endpoint, "--timeout", "1")
    assert p.returncode == EXIT_UNREACHABLE
    _one_error_line(p.stderr, f"no zenoh router reachable at {endpoint}: nothing answers there")
    assert ".rs:" not in p.stderr  # zenoh's source location is not part of the message


def test_a_missing_input_file_exits_2(tmp_path):
    missing = tmp_path / "missing.safetensors"
    p = run_cli("push", str(missing), "--task", "drawer-open-v3", check=False)
    assert p.returncode == EXIT_USAGE
    _one_error_line(p.stderr, f"no such file: {missing}")
    p = run_cli("add-adapter", str(missing), "--task", "drawer-open-v3", "--store", str(tmp_path / "s"), check=False)
    assert p.returncode == EXIT_USAGE
    _one_error_line(p.stderr, f"no such file: {missing}")
    p = run_cli("eval", "--policy", str(missing), "--task", "drawer-open-v3", check=False)
    assert p.returncode == EXIT_USAGE
    _one_error_line(p.stderr, f"no such file: {missing}")


def test_fail_prints_one_line_and_exits():
    app = typer.Typer()

    @app.command()
    def boom() -> None:
        exitcodes.fail("two\n  lines", EXIT_UNREACHABLE)

    res = CliRunner().invoke(app, [])
    assert res.exit_code == EXIT_UNREACHABLE and res.stderr == "error: two lines\n"
    with pytest.raises(typer.Exit) as info:
        exitcodes.fail("bad value")
    assert info.value.exit_code == EXIT_USAGE


@pytest.mark.parametrize(
    "exc, code",
    [
        (protocol.ServiceTimeout("no reply"), EXIT_UNREACHABLE),
        (protocol.ServiceError("unknown task", code="unknown_task"), EXIT_USAGE),
        (protocol.ServiceError("not signed", code="untrusted_adapter"), EXIT_FAILURE),
        (protocol.BadReply("not msgpack"), EXIT_FAILURE),
        (UnknownTaskError("unknown task 'x'"), EXIT_USAGE),
        (ConfigError("r must be > 0"), EXIT_USAGE),
        (AdapterError("not a base"), EXIT_USAGE),
        (InvalidName("invalid task name"), EXIT_USAGE),
        (UnknownTask("no task"), EXIT_USAGE),
        (CorruptObject("digest mismatch"), EXIT_FAILURE),
        (LockTimeout("held"), EXIT_FAILURE),
        (FileNotFoundError(2, "No such file or directory", "x"), EXIT_FAILURE),
        (ValueError("bad"), EXIT_USAGE),
        (RuntimeError("a bug"), None),
    ],
)
def test_exit_code_of_each_error(exc, code):
    assert exitcodes.exit_code(exc) == code


def test_user_errors_maps_and_passes_through():
    with pytest.raises(typer.Exit) as info, exitcodes.user_errors():
        raise protocol.ServiceTimeout("no reply on policylib/r/act within 1 s")
    assert info.value.exit_code == EXIT_UNREACHABLE
    with pytest.raises(RuntimeError, match="a bug"), exitcodes.user_errors():
        raise RuntimeError("a bug")
    with pytest.raises(typer.Exit) as info, exitcodes.user_errors(catch_all=True):
        raise RuntimeError("a bug")
    assert info.value.exit_code == EXIT_FAILURE


def test_default_robot_is_the_protocol_default():
    assert cliopts.DEFAULT_ROBOT == protocol.DEFAULT_ROBOT


def test_user_errors_lets_an_exit_through():
    with pytest.raises(typer.Exit) as info, exitcodes.user_errors(catch_all=True):
        raise typer.Exit(EXIT_UNREACHABLE)
    assert info.value.exit_code == EXIT_UNREACHABLE


def test_a_missing_extra_names_the_extra_to_install():
    exc = ModuleNotFoundError("No module named 'torch'", name="torch")
    assert exitcodes.exit_code(exc) == EXIT_USAGE
    assert exitcodes.error_message(exc) == "this command needs the training extra: pip install 'policylib[train]'"
    assert "policylib[sweep]" in exitcodes.error_message(ModuleNotFoundError("x", name="ray.tune"))
    assert exitcodes.exit_code(ModuleNotFoundError("x", name="not_an_extra")) is None


# --------------------------------------------------------------------------- the robot install (no torch)

#: Run before anything else in a child process: imports of the training stack fail as if it
#: were not installed (``pip install policylib`` without ``[train]``).
NO_TRAINING_STACK = r"""
import sys
BLOCKED = {"torch", "stable_baselines3", "gymnasium", "metaworld", "mujoco", "matplotlib", "tqdm", "ray", "psutil",
           "click"}  # typer vendors click: the robot install has no click either
class _NotInstalled:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None
sys.meta_path.insert(0, _NotInstalled())
"""


def _robot(code: str, *args: str) -> subprocess.CompletedProcess:
    """Run ``code`` in a child process that cannot import torch, SB3, gymnasium or Meta-World."""
    return subprocess.run(
        [sys.executable, "-c", NO_TRAINING_STACK + code, *args], capture_output=True, text=True, timeout=300, cwd=REPO
    )


def _robot_cli(module: str, *args: str) -> subprocess.CompletedProcess:
    return _robot(f"sys.argv = ['x', *sys.argv[1:]]\nfrom {module} import main\nmain()", *args)


_SERVE_AND_ACT = r"""
import numpy as np
from policylib.library import open_library
from policylib.serve import zconfig
from policylib.serve.client import PolicyClient
from policylib.serve.server import PolicyServer
from policylib.spec import ACT_DIM, OBS_DIM
endpoint = zconfig.tcp_endpoint(zconfig.free_port())
server = PolicyServer(open_library(), robot="torchless", config=zconfig.server_config(listen=[endpoint]))
with server, PolicyClient("torchless", zconfig.client_config([endpoint]), timeout=30) as client:
    client.wait_ready()
    client.select("drawer-open-v3")
    reply = client.act(np.zeros(OBS_DIM, np.float32), task="drawer-open-v3")
assert reply.action.shape == (ACT_DIM,) and reply.task == "drawer-open-v3"
import policylib.serve.controller, supervisor.api  # noqa: E401,F401  (the robot side of a controller, a supervisor)
assert not [m for m in sys.modules if m.split(".")[0] in BLOCKED]
print("act ok")
"""


def test_the_robot_install_serves_without_torch(tmp_path):
    store = str(tmp_path / "store")
    p = _robot_cli("policylib.cli.app", "serve", "--help")
    assert p.returncode == 0 and "--store" in p.stdout, p.stderr
    p = _robot_cli("policylib.cli.app", "library", "seed", "--store", store)
    assert p.returncode == 0 and "adapters into" in p.stdout, p.stderr
    p = _robot_cli("policylib.cli.app", "adapters", "list", "--store", store)
    assert p.returncode == 0 and "drawer-open-v3" in p.stdout, p.stderr
    p = _robot_cli("policylib.cli.app", "tasks")
    assert p.returncode == 0 and len(p.stdout.split()) == 50, p.stderr
    p = _robot_cli("supervisor.cli", "status", "--connect", _unused_endpoint(), "--timeout", "1")
    assert p.returncode == EXIT_UNREACHABLE, p.stderr
    p = _robot(_SERVE_AND_ACT)
    assert p.returncode == 0 and "act ok" in p.stdout, p.stderr[-3000:]


def test_a_training_command_without_the_extra_says_which_to_install(tmp_path):
    base = tmp_path / "base.safetensors"
    args = ("--task", "drawer-open-v3", "--rank", "8", "--base", str(base), "--out", str(tmp_path / "run"))
    p = _robot_cli("policylib.cli.app", "finetune", *args)
    assert p.returncode == EXIT_USAGE
    _one_error_line(p.stderr, "this command needs the training extra: pip install 'policylib[train]'")
    p = _robot_cli("policylib.cli.app", "train-base", "--out", str(tmp_path / "run"))
    assert p.returncode == EXIT_USAGE
    _one_error_line(p.stderr, "pip install 'policylib[train]'")


# --------------------------------------------------------------------------- task checks


def test_the_static_task_names_are_metaworlds():
    from policylib.spec import METAWORLD_V3_TASKS
    from policylib.train.envs import list_tasks

    assert METAWORLD_V3_TASKS == tuple(list_tasks()) and len(METAWORLD_V3_TASKS) == 50


@pytest.mark.parametrize(
    "args",
    [
        ("train-base", "--out", "OUT"),
        ("finetune", "--rank", "8", "--base", "BASE", "--out", "OUT"),
        ("eval", "--policy", "BASE"),
        ("push", "ADAPTER"),
        ("add-adapter", "ADAPTER", "--store", "OUT"),
    ],
)
def test_a_misspelled_task_gets_a_suggestion(tmp_path, args):
    files = {"OUT": str(tmp_path / "out"), "BASE": str(tmp_path / "b"), "ADAPTER": str(_shipped_adapter(tmp_path))}
    p = run_cli(*[files.get(a, a) for a in args], "--task", "drawr-open-v3", check=False)
    assert p.returncode == EXIT_USAGE
    _one_error_line(p.stderr, "unknown task 'drawr-open-v3': not a Meta-World v3 task; did you mean drawer-open-v3")
    assert "window-open-v3" not in p.stderr  # the closest names, not all 50
    assert ("--force accepts it" in p.stderr) == (args[0] in ("push", "add-adapter"))


def test_an_adapter_of_another_task_is_refused(tmp_path):
    hammer = str(_shipped_adapter(tmp_path, "hammer-v3"))
    endpoint = _unused_endpoint()
    for args in (("push", hammer, "--connect", endpoint), ("eval", "--policy", hammer)):
        p = run_cli(*args, "--task", "drawer-open-v3", check=False)
        assert p.returncode == EXIT_USAGE
        _one_error_line(p.stderr, f"{hammer} is an adapter for hammer-v3, not for --task drawer-open-v3")
    p = run_cli(
        "push", hammer, "--task", "drawer-open-v3", "--force", "--connect", endpoint, "--timeout", "1", check=False
    )
    assert p.returncode == EXIT_UNREACHABLE  # past the check: the push went out
    assert p.stderr.startswith(f"warning: {hammer} is an adapter for hammer-v3; using it for drawer-open-v3 (--force)")
    adapter = formats.parse_object((tmp_path / "hammer-v3.actor.safetensors").read_bytes(), source="a")
    assert check_adapter_task(adapter, "hammer-v3") is None  # what finetune --publish checks before the push
    with pytest.raises(AdapterError, match="a is an adapter for hammer-v3, not for --task reach-v3"):
        check_adapter_task(adapter, "reach-v3")
    assert (
        check_adapter_task(adapter, "reach-v3", force=True)
        == "a is an adapter for hammer-v3; using it for reach-v3 (--force)"
    )
    with pytest.raises(UnknownTaskError, match="did you mean reach-v3"):
        common.check_task("reach-v4")
