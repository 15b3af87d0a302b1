"""A client process of ``policylib bench fleet``: the controllers of some robots, on one session.

Each robot's controller acts at ``hz`` in a closed loop with think time: it sends an act, waits
for the reply, then sleeps until its next tick (a late reply moves the next tick, it never
bursts). :mod:`benchmarks.fleet` starts these processes with :class:`ClientProcess`, once
per layout and robot count, and drives them in blocks::

    python -m benchmarks.fleet_client --connect tcp/127.0.0.1:PORT --robot R --task T [...]

The process opens one session to the endpoints and a
:class:`~policylib.serve.client.PolicyClient` per robot, waits until each robot answers
(:meth:`~policylib.serve.client.PolicyClient.wait_ready`), selects its task and writes
``{"ready": PID}``. Then, for each line it reads on stdin, ``{"seconds": S, "hz": F, "phase":
{ROBOT: P}}`` (``P``: the share of a period by which the robot's first tick is delayed), it runs
every robot's controller at once (one thread per robot beyond the first) and writes ``{"rtt":
{ROBOT: [SECONDS, ...]}, "failed": {ROBOT: N}}``: each act's round trip (the first
:data:`WARMUP_ACTS` of each block left out) and the acts that failed. At the end of stdin it
closes its session and exits 0; on an error it writes ``{"error": MESSAGE}`` and exits 1. The
pipes carry JSON lines only; the log goes to stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import select
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import stop_processes
from policylib.errors import PolicylibError
from policylib.spec import OBS_DIM

logger = logging.getLogger(__name__)

#: Acts of each robot left out at the start of each block (session and cache warm-up).
WARMUP_ACTS = 5
#: Seconds a client process waits for its robots to answer.
READY_TIMEOUT = 120.0
#: Seconds a block may run past its length before its client process counts as hung.
BLOCK_MARGIN = 60.0
#: Seconds each act waits for its reply.
ACT_TIMEOUT = 10.0


# --------------------------------------------------------------------------- the client process


def _controller(client: Any, hz: float, seconds: float, phase: float, out: list[float], failed: list[int]) -> None:
    """Act at ``hz`` for ``seconds``: send, wait for the reply, sleep until the next tick."""
    from policylib.errors import ServiceError

    period, clock = 1.0 / hz, time.perf_counter
    obs = np.random.default_rng(int(phase * 1e6)).normal(0.0, 1.0, (64, OBS_DIM)).astype(np.float32)
    start = clock()
    tick, end, k = start + phase * period, start + seconds, 0
    while True:
        now = clock()
        if tick > now:
            time.sleep(tick - now)
        if clock() >= end:
            return
        t0 = clock()
        try:
            client.act(obs[k % len(obs)], seq=k)
        except ServiceError:
            failed[0] += 1
        else:
            if k >= WARMUP_ACTS:
                out.append(clock() - t0)
        k += 1
        tick = max(tick + period, clock())


def _run_block(clients: dict[str, Any], command: dict[str, Any]) -> dict[str, Any]:
    """One block: every robot's controller at once (the first on this thread); the reply line's data."""
    hz, seconds, phase = float(command["hz"]), float(command["seconds"]), command["phase"]
    robots = list(clients)
    rtt: dict[str, list[float]] = {r: [] for r in robots}
    failed = {r: [0] for r in robots}
    jobs = {r: (clients[r], hz, seconds, float(phase[r]), rtt[r], failed[r]) for r in robots}
    threads = [
        threading.Thread(target=_controller, args=jobs[r], name=f"controller-{r}", daemon=True) for r in robots[1:]
    ]
    for t in threads:
        t.start()
    _controller(*jobs[robots[0]])
    for t in threads:
        t.join()
    return {"rtt": rtt, "failed": {r: f[0] for r, f in failed.items()}}


def _connect(endpoints: Sequence[str], robots: Sequence[str], tasks: Sequence[str], timeout: float):
    """One session to ``endpoints``; a client per robot, once it answers, its task selected."""
    from policylib.serve import zconfig
    from policylib.serve.client import PolicyClient

    session = zconfig.open_session(zconfig.client_config(list(endpoints)))
    try:
        clients = {}
        for robot, task in zip(robots, tasks, strict=True):
            c = clients[robot] = PolicyClient(robot, session=session, timeout=ACT_TIMEOUT)
            c.wait_ready(timeout=timeout)
            c.select(task)
    except BaseException:
        session.close()
        raise
    return session, clients


def _say(message: dict[str, Any]) -> None:
    sys.stdout.write(json.dumps(message, separators=(",", ":")) + "\n")
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    """The client process: connect, report ready, run one block per stdin line (see the module docstring).

    :return: the exit code (0 at the end of stdin, 1 after an error).
    """
    p = argparse.ArgumentParser(prog="python -m benchmarks.fleet_client", description=__doc__.splitlines()[0])
    p.add_argument("--connect", action="append", required=True, help="An endpoint of the robots' servers.")
    p.add_argument("--robot", action="append", required=True, help="A robot to drive (repeat).")
    p.add_argument("--task", action="append", required=True, help="The task of each --robot, in order.")
    p.add_argument("--timeout", type=float, default=READY_TIMEOUT, help="Seconds to wait for each robot.")
    args = p.parse_args(argv)
    if len(args.task) != len(args.robot):
        p.error("give one --task per --robot")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    session = None
    try:
        session, clients = _connect(args.connect, args.robot, args.task, args.timeout)
        _say({"ready": os.getpid()})
        for line in sys.stdin:
            if line.strip():
                _say(_run_block(clients, json.loads(line)))
    except (PolicylibError, ValueError, KeyError, TypeError) as e:
        logger.error("fleet client of %s: %s", ", ".join(args.robot), e)
        _say({"error": f"{type(e).__name__}: {e}"})
        return 1
    finally:
        if session is not None:
            with contextlib.suppress(Exception):
                session.close()
    return 0


# --------------------------------------------------------------------------- the benchmark's end


class ClientProcess:
    """A started client process, seen from the benchmark: its pipes and its robots.

    :param robots: the robots it drives.
    :param tasks: each robot's task.
    :param endpoints: the endpoints of those robots' servers.
    :param log: the file its stderr goes to.
    :param timeout: seconds it waits for its robots to answer.
    """

    def __init__(
        self, robots: Sequence[str], tasks: Sequence[str], endpoints: Sequence[str], log: Path, timeout: float
    ) -> None:
        from benchmarks.common import repo_env

        cmd = [sys.executable, "-m", "benchmarks.fleet_client", "--timeout", f"{timeout:g}"]
        cmd += [a for e in endpoints for a in ("--connect", e)]
        cmd += [a for r, t in zip(robots, tasks, strict=True) for a in ("--robot", r, "--task", t)]
        self.robots, self.log, self.timeout = list(robots), log, float(timeout)
        self._buf = b""
        env = repo_env(OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
        with log.open("w") as err:
            self.proc = subprocess.Popen(cmd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err)

    @property
    def pid(self) -> int:
        """Its process id."""
        return self.proc.pid

    def wait_ready(self, check: Callable[[], None] | None = None) -> None:
        """Return once its robots answered and their tasks are selected.

        :param check: called while waiting (about once a second); raise in it to stop waiting.
        :raises PolicylibError: it failed, exited or did not answer.
        """
        self._read(self.timeout + BLOCK_MARGIN, check)

    def send(self, seconds: float, hz: float, phase: dict[str, float]) -> None:
        """Start a block: its robots' controllers act at ``hz`` for ``seconds``, each at its ``phase``."""
        assert self.proc.stdin is not None
        line = json.dumps({"seconds": seconds, "hz": hz, "phase": phase}) + "\n"
        self.proc.stdin.write(line.encode())
        self.proc.stdin.flush()

    def result(self, seconds: float, check: Callable[[], None] | None = None) -> dict[str, Any]:
        """The block's round trips and failures (``{"rtt": ..., "failed": ...}``), once it ends.

        :raises PolicylibError: it failed, exited or did not answer within ``seconds`` and a margin.
        """
        return self._read(seconds + BLOCK_MARGIN, check)

    def _read(self, timeout: float, check: Callable[[], None] | None) -> dict[str, Any]:
        """The next JSON line on its stdout."""
        assert self.proc.stdout is not None
        fd, deadline = self.proc.stdout.fileno(), time.monotonic() + timeout
        who = f"the fleet client process {self.pid} (robots {', '.join(self.robots)})"
        while b"\n" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise PolicylibError(f"{who} did not answer within {timeout:g} s; see {self.log}")
            if select.select([fd], [], [], min(1.0, left))[0]:
                chunk = os.read(fd, 1 << 16)
                if not chunk:
                    raise PolicylibError(f"{who} exited ({self.proc.wait()}); see {self.log}")
                self._buf += chunk
            elif check is not None:
                check()
        line, self._buf = self._buf.split(b"\n", 1)
        message = json.loads(line)
        if "error" in message:
            raise PolicylibError(f"{who} failed: {message['error']}; see {self.log}")
        return message


def stop_clients(clients: Sequence[ClientProcess], timeout: float = 10.0) -> None:
    """End the client processes and wait for them: end of stdin first, then terminate, then kill."""
    for c in clients:
        with contextlib.suppress(OSError):
            if c.proc.stdin is not None:
                c.proc.stdin.close()
    for c in clients:  # end of stdin ends a worker; one that does not end in time is stopped
        try:
            c.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            stop_processes([c.proc], timeout=timeout)
        if c.proc.stdout is not None:
            c.proc.stdout.close()


if __name__ == "__main__":
    sys.exit(main())
