"""A bounded CPU load of the benchmark's own: one busy-loop process per CPU, stopped at the end.

A robot's computer is never idle (perception, planners and loggers share its cores), so the
serving benchmark measures its rows again beside :class:`CpuLoad`: one process per CPU of
this process's affinity, each spinning in pure Python, pinned to its CPU
(``os.sched_setaffinity``, optional). Every loop is bounded three ways: :meth:`CpuLoad.stop`
terminates and joins it (the ``with`` block does so even on an error), it exits by itself
after ``max_s`` seconds, and it exits when its parent process is gone.

::

    with CpuLoad() as load:      # two busy loops on a 2-CPU machine
        measure()
    assert not load.running()

A loop runs as ``python -m benchmarks.load --seconds S [--cpu N]`` and prints one line
once it spins.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import subprocess
import sys
import time

from benchmarks.common import stop_processes
from policylib.errors import PolicylibError

logger = logging.getLogger(__name__)

#: The longest a busy loop runs when nobody stops it, in seconds.
LOAD_MAX_S = 3600.0
#: The line a loop prints once it spins.
READY = "spinning"


def busy(seconds: float, cpu: int | None = None) -> None:
    """Spin in pure Python for ``seconds`` (or until the parent process exits).

    :param seconds: the bound on the loop's run time.
    :param cpu: pin this process to that CPU first; ``None``: run anywhere.
    """
    if cpu is not None:
        with contextlib.suppress(OSError):  # optional: an unavailable CPU leaves the loop unpinned
            os.sched_setaffinity(0, {cpu})
    parent = os.getppid()
    print(READY, flush=True)
    clock, end = time.monotonic, time.monotonic() + seconds
    x = 0
    while clock() < end:
        for i in range(20000):
            x ^= i
        if os.getppid() != parent:
            return


class CpuLoad:
    """One bounded busy-loop process per CPU, started by :meth:`start`, stopped by :meth:`stop`.

    :param cpus: the CPUs to load (default: those this process may use).
    :param pin: pin each loop to its CPU (``os.sched_setaffinity``); without, the loops run
        wherever the scheduler puts them.
    :param max_s: the bound on each loop's run time when :meth:`stop` never comes.
    """

    def __init__(self, cpus: list[int] | None = None, *, pin: bool = True, max_s: float = LOAD_MAX_S) -> None:
        self.cpus = sorted(os.sched_getaffinity(0)) if cpus is None else list(cpus)
        self.pin = pin
        self.max_s = float(max_s)
        self.procs: list[subprocess.Popen] = []

    @property
    def pids(self) -> list[int]:
        """The process ids of the loops (started or stopped)."""
        return [p.pid for p in self.procs]

    def start(self) -> CpuLoad:
        """Start the loops and return once every one spins.

        :raises PolicylibError: a loop did not start (the others are stopped).
        """
        from benchmarks.common import repo_env

        try:
            for cpu in self.cpus:
                cmd = [sys.executable, "-m", "benchmarks.load", "--seconds", f"{self.max_s:g}"]
                if self.pin:
                    cmd += ["--cpu", str(cpu)]
                self.procs.append(
                    subprocess.Popen(cmd, env=repo_env(), stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
                )
            for p in self.procs:
                line = p.stdout.readline().strip() if p.stdout else ""
                if line != READY:
                    raise PolicylibError(f"the busy loop {p.pid} did not start (exit code {p.poll()})")
        except BaseException:
            self.stop()
            raise
        logger.info("CPU load: %d busy loop(s) on CPUs %s (pids %s)", len(self.procs), self.cpus, self.pids)
        return self

    def stop(self) -> None:
        """Terminate the loops and join them (killed if one does not end within 10 s)."""
        stop_processes(self.procs, timeout=10)
        for p in self.procs:
            if p.stdout:
                p.stdout.close()

    def running(self) -> list[int]:
        """The pids of loops that still run."""
        return [p.pid for p in self.procs if p.poll() is None]

    def __enter__(self) -> CpuLoad:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> None:
    """``python -m benchmarks.load --seconds S [--cpu N]``: one busy loop (started by :class:`CpuLoad`)."""
    p = argparse.ArgumentParser(prog="python -m benchmarks.load", description="one bounded busy loop")
    p.add_argument("--seconds", type=float, default=LOAD_MAX_S, help="the bound on the loop's run time")
    p.add_argument("--cpu", type=int, default=None, help="pin the loop to this CPU")
    args = p.parse_args(argv)
    busy(args.seconds, args.cpu)


if __name__ == "__main__":
    main()
