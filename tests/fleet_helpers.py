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
import threading
import time
from pathlib import Path

import zenoh
from service_helpers import REPO, stop_server, subprocess_env

from adapters_store.names import digest_of
from policylib.serve import zconfig
from policylib.serve.protocol import registry as rp

#: Seconds a robot's fetch may take in these tests (a stalled transfer is abandoned after it).
FETCH_DEADLINE = 10.0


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
        for r in robots if registry else ():
            from policylib.serve.client import PolicyClient

            with PolicyClient(r, zconfig.client_config([self.endpoint], mode="client"), timeout=15) as c:
                c.wait_ready(timeout=30)
                wait_for_registry(c)

    def log(self, name: str) -> Path:
        return self.root / f"{name}.log"

    def start_registry(self, name: str = "registry", *extra: str) -> subprocess.Popen:
        args = ["registry", "serve", "--store", str(self.registry_store), "--mode", "client"]
        proc = policylib_proc(*args, "--connect", self.endpoint, *extra, log=self.log(name))
        wait_for_log(self.log(name), "registry serving store", proc)
        self.procs[name] = proc
        return proc

    def start_robot(self, robot: str, *extra: str, task: str | None = "reach-v3") -> subprocess.Popen:
        store = self.root / f"{robot}-store"
        if not store.exists():
            robot_store(self.lib, store)
        args = ["serve", "--store", str(store), "--robot", robot, "--mode", "client", "--registry"]
        args += [
            "--connect",
            self.endpoint,
            "--fetch-deadline",
            str(FETCH_DEADLINE),
            *(["--task", task] if task else []),
        ]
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


class HostileRegistry:
    """Answers ``ref``/``object``/``signatures`` about ``bundle`` the way ``mode`` says.

    :param endpoint: the router to connect to (a plain client), or ``None`` with ``config``.
    :param mode: ``corrupt`` (one byte flipped), ``truncate`` (chunks announce a shorter object),
        ``oversize`` (a ref above the bound), ``long`` (more bytes than asked), ``short`` (an
        empty chunk), ``stall`` (object queries never answered), ``vanish`` (the session closes
        at the second chunk), ``slow-empty`` (the second chunk's first query ends after 1.5 s with no
        answer, as a route being set up again can), ``honest``.
    """

    def __init__(
        self, endpoint: str | None, bundle: bytes, mode: str, chunk: int = 16 * 1024, config: zenoh.Config | None = None
    ) -> None:
        self.bundle, self.mode, self.chunk = bundle, mode, chunk
        self.digest = digest_of(bundle)
        self.held: list[zenoh.Query] = []  # stalled queries, kept so zenoh does not finish them
        self.object_queries = 0
        self.session = zenoh.open(config or zconfig.client_config([endpoint], mode="client"))
        self.queryables = [
            self.session.declare_queryable(rp.registry_key(rp.REF), self._ref),
            self.session.declare_queryable(rp.registry_key(rp.OBJECT), self._object),
            self.session.declare_queryable(rp.registry_key(rp.SIGNATURES), self._signatures),
        ]

    def _reply(self, query: zenoh.Query, endpoint: str, message) -> None:
        query.reply(rp.registry_key(endpoint), rp.encode_message(message))

    def _ref(self, query: zenoh.Query) -> None:
        size = rp.MAX_OBJECT + 1 if self.mode == "oversize" else len(self.bundle)
        task = rp.decode_registry_request(rp.REF, query.payload.to_bytes()).task
        self._reply(query, rp.REF, rp.RefReply(task=task, digest=self.digest, size=size))

    def _signatures(self, query: zenoh.Query) -> None:
        self._reply(query, rp.SIGNATURES, rp.SignaturesReply(digest=self.digest))

    def _object(self, query: zenoh.Query) -> None:
        req = rp.decode_registry_request(rp.OBJECT, query.payload.to_bytes())
        self.object_queries += 1
        if self.mode == "stall":
            self.held.append(query)
            return
        if self.mode == "slow-empty" and self.object_queries == 2:
            with query:  # finalized with no reply: the querier sees an empty answer
                time.sleep(1.5)
            return
        if self.mode == "vanish" and self.object_queries > 1:
            threading.Thread(target=self.session.close, daemon=True).start()
            self.held.append(query)
            return
        n = min(req.length, self.chunk)
        data = bytearray(self.bundle[req.offset : req.offset + n])
        size = len(self.bundle)
        if self.mode == "corrupt" and req.offset == 0:
            data[100] ^= 0x01
        elif self.mode == "truncate":
            size = len(self.bundle) - 1000
        elif self.mode == "long":
            data += b"\0" * (req.length - n + 1)
        elif self.mode == "short":
            data = bytearray()
        reply = rp.ChunkReply(digest=self.digest, size=size, offset=req.offset, data=bytes(data))
        self._reply(query, rp.OBJECT, reply)

    def close(self) -> None:
        self.held.clear()
        if not self.session.is_closed():
            self.session.close()


def wait_for_registry(client, task: str = "reach-v3", timeout: float = 60.0) -> None:
    """Wait until ``client``'s robot reaches a registry: a select of ``task`` (which it holds) says ``current``.

    Right after the processes start, zenoh may still be setting the routes up; a select then
    serves the robot's own adapter and says ``unreachable``, as it should.
    """
    deadline = time.monotonic() + timeout
    while client.select(task).registry != "current":
        assert time.monotonic() < deadline, f"robot {client.robot} reaches no registry"
        time.sleep(0.5)
