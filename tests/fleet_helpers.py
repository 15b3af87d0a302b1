"""Helpers of the fleet tests: a zenoh router, a registry and robot servers as real processes.

A fleet here is what a deployment runs: a zenoh router (a Python session in router mode, a real
router), ``policylib registry serve`` and one ``policylib serve --registry`` process per robot,
every one of them a client of the router, each robot with a store of its own that holds the base
and :data:`service_helpers.TASKS` but not :data:`service_helpers.EXTRA_TASK`.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path

import zenoh
from service_helpers import REPO, stop_server, subprocess_env

from policylib.serve import zconfig

#: Seconds a robot's fetch may take in these tests (a stalled transfer is abandoned after it).
FETCH_DEADLINE = 4.0


def policylib_proc(*args: str, log: Path) -> subprocess.Popen:
    """``python -m policylib ARGS`` in the background, output to ``log``."""
    out = open(log, "ab")
    return subprocess.Popen(
        [sys.executable, "-m", "policylib", *args], cwd=REPO, env=subprocess_env(), stdout=out, stderr=subprocess.STDOUT
    )


def policylib_run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """``python -m policylib ARGS``, as a user runs it."""
    return subprocess.run(
        [sys.executable, "-m", "policylib", *args],
        cwd=REPO,
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def supervisor_run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """``python -m supervisor.cli ARGS`` (``policylib-supervisor``)."""
    return subprocess.run(
        [sys.executable, "-c", "from supervisor.cli import main; main()", *args],
        cwd=REPO,
        env=subprocess_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def wait_for_log(log: Path, text: str, proc: subprocess.Popen, timeout: float = 60.0) -> None:
    """Wait until ``text`` is in ``log``; fail with the log's tail if the process ends first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if log.exists() and text in log.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            break
        time.sleep(0.1)
    raise AssertionError(f"{text!r} not in {log}:\n{log.read_text(errors='replace')[-3000:]}")


def open_router(port: int, config_file: Path | None = None) -> zenoh.Session:
    """A zenoh router listening on ``tcp/127.0.0.1:PORT`` (or as ``config_file`` says)."""
    if config_file is not None:
        return zconfig.open_session(zconfig.build_config(None, config_file=config_file))
    return zconfig.open_session(zconfig.build_config("router", listen=[zconfig.tcp_endpoint(port)]))


def robot_store(lib, dest: Path) -> Path:
    """A copy of the library's store (base and TASKS) for one robot, without its runtime state."""
    shutil.copytree(lib.store_dir, dest)
    shutil.rmtree(dest / "runtime", ignore_errors=True)
    return dest


class Fleet:
    """A router, optionally a registry, and robots ``r1..rN``: each a process, each a client of the router.

    :param root: a directory of its own.
    :param lib: the :class:`service_helpers.Library`.
    :param robots: the robot ids.
    :param connect: ``serve --connect`` endpoint (default: the router's); a fault proxy's, say.
    """

    def __init__(self, root: Path, lib, robots: tuple[str, ...], *, registry: bool = True) -> None:
        self.root, self.lib, self.robots = root, lib, robots
        self.port = zconfig.free_port()
        self.endpoint = zconfig.tcp_endpoint(self.port)
        self.router = open_router(self.port)
        self.registry_store = robot_store(lib, root / "registry-store")
        self.procs: dict[str, subprocess.Popen] = {}
        if registry:
            self.start_registry()
        for r in robots:
            self.start_robot(r)

    def log(self, name: str) -> Path:
        return self.root / f"{name}.log"

    def start_registry(self, name: str = "registry", *extra: str) -> subprocess.Popen:
        args = ["registry", "serve", "--store", str(self.registry_store), "--mode", "client"]
        proc = policylib_proc(*args, "--connect", self.endpoint, *extra, log=self.log(name))
        wait_for_log(self.log(name), "registry serving store", proc)
        self.procs[name] = proc
        return proc

    def start_robot(self, robot: str, connect: str | None = None, *extra: str) -> subprocess.Popen:
        store = self.root / f"{robot}-store"
        if not store.exists():
            robot_store(self.lib, store)
        args = ["serve", "--store", str(store), "--robot", robot, "--mode", "client", "--registry"]
        args += ["--connect", connect or self.endpoint, "--task", "reach-v3", "--fetch-deadline", str(FETCH_DEADLINE)]
        proc = policylib_proc(*args, *extra, log=self.log(robot))
        wait_for_log(self.log(robot), f"serving robot {robot}", proc)
        self.procs[robot] = proc
        return proc

    def stop(self, name: str) -> None:
        proc = self.procs.pop(name, None)
        if proc is not None:
            stop_server(proc)

    def close(self) -> None:
        for name in list(self.procs):
            self.stop(name)
        self.router.close()
