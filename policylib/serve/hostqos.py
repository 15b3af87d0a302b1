"""Host latency controls of the serving process: CPU latency requests, CPU pinning, busy-polling.

On a small VM much of a request's latency can be waking up: an idle vCPU halts, and
whatever runs right after a wake-up (Zenoh's receive path, the interpreter, the actor
weights) runs slower than in a busy loop (docs/benchmarks.md). Linux lets a process hold
a CPU latency request through ``/dev/cpu_dma_latency``: while the file stays open with
``0`` written to it, the cpuidle governor only picks the polling idle state, so wake-ups
are immediate. The price: idle CPUs spin instead of halting (power, and on a VM the
host's CPU time). It is the knob tuned's ``latency-performance`` profile sets
system-wide; policylib makes it opt-in per server (``policylib serve --cpu-latency-us 0``).

Writing the file needs root (or a udev rule granting the serving user write access); in a
container, the device must be passed in (``--device /dev/cpu_dma_latency``).

The other controls: :func:`pin_cpus` (``--cpus``), and the busy-poll windows of the act
thread and of a client waiting for its reply (:func:`poll`, :func:`poll_recv`,
:func:`auto_poll_us`), with the back-off that stops a spin while the CPU is contended
(:class:`SpinBackoff`).
"""

from __future__ import annotations

import contextlib
import logging
import os
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from policylib.errors import ConfigError

logger = logging.getLogger(__name__)

DEVICE = "/dev/cpu_dma_latency"
#: ``policylib serve``'s busy-poll window of the act thread, µs (see :class:`policylib.serve.server.QueryPoller`)
SERVE_POLL_US = 1000.0
#: the reply-poll window of the robot controller example and the demo's controller, µs (``PolicyClient(spin_us=...)``)
CONTROLLER_SPIN_US = 2000.0
#: the largest busy-poll window accepted, µs
MAX_POLL_US = 100_000.0
#: an iteration of a spin (``try_recv`` + ``sched_yield``) longer than this, in s, means the
#: spinning thread lost its CPU to another runnable thread (a stall; docs/performance-notes.md)
STALL_S = 200e-6
#: consecutive spins with a stall before a spin backs off
STALL_STREAK = 4
#: the first back-off, in s; it doubles at every further stalled spin, up to :data:`BACKOFF_MAX_S`
BACKOFF_MIN_S = 0.01
#: the longest back-off, in s
BACKOFF_MAX_S = 1.0


class SpinBackoff:
    """When a busy-poll spin should not spin: the back-off state of one spinning thread.

    A spin that loses its CPU is worse than no spin: the spinning thread looks CPU-bound to
    the scheduler, so when the next request comes it waits behind the other runnable threads
    for its turn, while a thread asleep in ``recv()`` is woken at once (docs/performance-notes.md,
    "The act path under load"). The signal is the spin's own clock: an iteration of
    ``try_recv`` + ``sched_yield`` takes well under :data:`STALL_S` while the thread keeps its
    CPU, and a scheduler time slice of another thread when it does not (a *stall*).

    After ``streak`` consecutive spins with a stall, :meth:`allows` refuses to spin for
    ``min_s``; each further stalled spin doubles the back-off (up to ``max_s``), and one spin
    without a stall (contention over) resets it. The state changes only through
    :meth:`stalled` and :meth:`calm`, given the time: the logic is deterministic under an
    injected clock.

    :param stall_s: the iteration time that counts as a stall, in s.
    :param streak: consecutive stalled spins before the first back-off.
    :param min_s: the first back-off, in s.
    :param max_s: the longest back-off, in s.
    :raises ConfigError: a non-positive time or streak, or ``min_s > max_s``.
    """

    __slots__ = ("stall_s", "streak", "min_s", "max_s", "period_s", "until", "stalled_spins", "stalls")

    def __init__(
        self,
        stall_s: float = STALL_S,
        streak: int = STALL_STREAK,
        min_s: float = BACKOFF_MIN_S,
        max_s: float = BACKOFF_MAX_S,
    ) -> None:
        if not (stall_s > 0 and min_s > 0 and max_s >= min_s and int(streak) >= 1):
            raise ConfigError(
                f"a spin back-off needs stall_s > 0, streak >= 1 and 0 < min_s <= max_s, got "
                f"stall_s={stall_s!r}, streak={streak!r}, min_s={min_s!r}, max_s={max_s!r}"
            )
        self.stall_s, self.streak, self.min_s, self.max_s = float(stall_s), int(streak), float(min_s), float(max_s)
        self.period_s = self.min_s  # the next back-off
        self.until = float("-inf")  # no spin before this time
        self.stalled_spins = 0  # consecutive spins with a stall
        self.stalls = 0  # stalls seen in all (for tests and diagnostics)

    def allows(self, now: float) -> bool:
        """Whether a spin may start at ``now`` (not backing off)."""
        return now >= self.until

    def stalled(self, now: float) -> None:
        """A spin lost its CPU at ``now``: after ``streak`` in a row, back off (and double the next back-off)."""
        self.stalls += 1
        self.stalled_spins += 1
        if self.stalled_spins >= self.streak:
            self.until = now + self.period_s
            self.period_s = min(2.0 * self.period_s, self.max_s)

    def calm(self) -> None:
        """A spin ended without a stall: contention is over, the back-off starts from ``min_s`` again."""
        self.stalled_spins = 0
        self.period_s = self.min_s


def poll(channel, window_s: float, backoff: SpinBackoff | None = None, clock: Callable[[], float] = time.perf_counter):
    """Poll a zenoh channel handler (a queryable's queries, or a query's replies) with
    ``try_recv()`` for up to ``window_s`` seconds; the item, or None when none came.

    Between polls it calls ``sched_yield()``: a thread woken on this core (Zenoh's I/O
    threads) runs at once, and the call releases the GIL for the server's other threads.

    With a ``backoff``, it does not spin at all while the back-off lasts, and it ends the spin
    at the first stall (an iteration longer than ``backoff.stall_s``: the thread lost its CPU),
    after one more ``try_recv()``; a spin that ends without a stall calls ``backoff.calm()``.

    :param channel: the channel handler.
    :param window_s: the longest spin, in s.
    :param backoff: the spinning thread's :class:`SpinBackoff` (``None``: spin the whole window).
    :param clock: the clock of the window and of the stall test, in s.
    :return: the item, or None (the caller then waits in ``recv()``).
    """
    try_recv, yield_cpu = channel.try_recv, os.sched_yield
    now = clock()
    end = now + window_s
    if backoff is None:
        while (item := try_recv()) is None and clock() < end:
            yield_cpu()
        return item
    if not backoff.allows(now):
        return None
    stall = backoff.stall_s
    while (item := try_recv()) is None:
        yield_cpu()
        t = clock()
        if t - now > stall:
            backoff.stalled(t)
            return try_recv()
        if t >= end:
            break
        now = t
    backoff.calm()
    return item


def poll_recv(channel, window_s: float, backoff: SpinBackoff | None = None):
    """The next item of a channel handler: :func:`poll` for ``window_s`` (0: not at all),
    then wait in ``recv()``.

    :param backoff: passed to :func:`poll`.
    :raises zenoh.ZError: from ``recv()``, once the channel is closed and empty.
    """
    item = poll(channel, window_s, backoff) if window_s else None
    return item if item is not None else channel.recv()


@contextlib.contextmanager
def cpu_latency_request(max_us: int = 0, device: str = DEVICE) -> Iterator[None]:
    """Hold a PM QoS CPU latency request of ``max_us`` microseconds for the ``with`` block.

    :raises ConfigError: ``max_us`` out of range, the device is missing, or not writable.
    """
    if not 0 <= int(max_us) <= 2_000_000_000:
        raise ConfigError(f"the CPU latency request must be 0..2e9 µs, got {max_us}")
    try:
        fd = os.open(device, os.O_WRONLY)
    except FileNotFoundError:
        raise ConfigError(f"{device} does not exist: CPU latency requests need Linux with PM QoS") from None
    except PermissionError:
        raise ConfigError(
            f"no permission to write {device}: run as root, grant the serving user write "
            "access (udev rule), or pass the device into the container"
        ) from None
    except OSError as e:
        raise ConfigError(f"cannot open {device} for a CPU latency request: {e.strerror or e}") from None
    try:
        os.write(fd, struct.pack("i", int(max_us)))
        logger.info("holding a CPU latency request of %d µs (%s): idle CPUs poll instead of sleeping", max_us, device)
        yield
    finally:
        os.close(fd)  # the request ends with the file


def current_cpu_latency_us(device: str = DEVICE) -> int | None:
    """The CPU latency limit in force now (the strictest request held by anyone), in µs.

    ``None`` if it cannot be read (reading the device usually needs root as well).
    """
    try:
        with open(device, "rb") as f:
            data = f.read(4)
    except OSError:
        return None
    return struct.unpack("i", data)[0] if len(data) == 4 else None


def cgroup_cpu_quota(root: str = "/sys/fs/cgroup") -> float | None:
    """This process's cgroup CPU quota in CPUs (``docker run --cpus``), or None if unlimited/unknown.

    Reads cgroup v2 ``cpu.max`` or v1 ``cpu/cpu.cfs_quota_us`` + ``cpu.cfs_period_us``.
    """
    base = Path(root)
    try:
        quota, period = (base / "cpu.max").read_text().split()[:2]
        return None if quota == "max" else int(quota) / int(period)
    except (OSError, ValueError):
        pass
    for sub in ("cpu", "cpu,cpuacct"):
        try:
            quota = int((base / sub / "cpu.cfs_quota_us").read_text())
            period = int((base / sub / "cpu.cfs_period_us").read_text())
        except (OSError, ValueError):
            continue
        return None if quota <= 0 or period <= 0 else quota / period
    return None


def auto_poll_us(
    cpu_latency_us: int | None = None, device: str = DEVICE, cgroup_root: str = "/sys/fs/cgroup"
) -> tuple[float, str]:
    """The act thread's poll window when none is given, and why.

    :data:`SERVE_POLL_US` (a spin that backs off under contention, :class:`SpinBackoff`),
    except 0 where busy-polling measured slower (docs/benchmarks.md):

    - this process may use one CPU only (``--cpus 1``): the spinning thread would compete
      with the server's own Zenoh threads (measured). A container CPU quota under 2 CPUs
      is treated the same way (by analogy: not measured in a container);
    - idle CPUs already poll: a CPU latency request of 0 µs, held by this server
      (``cpu_latency_us``) or, when the device is readable, by anyone.

    Call it after pinning and after taking the latency request.
    """
    if len(os.sched_getaffinity(0)) < 2:
        return 0.0, "this process may use one CPU only"
    quota = cgroup_cpu_quota(cgroup_root)
    if quota is not None and quota < 2:
        return 0.0, f"its cgroup CPU quota is under 2 CPUs ({quota:g})"
    if cpu_latency_us == 0 or current_cpu_latency_us(device) == 0:
        return 0.0, "a CPU latency request of 0 µs keeps idle CPUs polling already"
    return SERVE_POLL_US, "default"


def check_us(value: float, what: str, limit: float = MAX_POLL_US) -> float:
    """A duration setting in µs (``what``: its name in the error) as a float.

    :raises ConfigError: outside ``[0, limit]``, NaN, or not a number.
    """
    try:
        us = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{what} must be a number of µs, got {value!r}") from None
    if not 0.0 <= us <= limit:  # NaN fails both comparisons
        raise ConfigError(f"{what} must be between 0 and {limit:g} µs, got {value!r}")
    return us


def check_poll_us(poll_us: float) -> float:
    """A busy-poll window (µs) as a float.

    :raises ConfigError: outside ``[0, MAX_POLL_US]``, NaN, or not a number.
    """
    return check_us(poll_us, "the poll window")


def parse_cpu_list(spec: str) -> set[int]:
    """Parse a CPU list as ``taskset -c`` takes it: ``"1"``, ``"0,2"``, ``"2-3"``, ``"0,2-3"``.

    :raises ConfigError: not a CPU list.
    """
    cpus: set[int] = set()
    for part in str(spec).split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise ConfigError(f"not a CPU list: {spec!r} (expected e.g. 1, 0,2 or 2-3)")
        a, b = int(lo), int(hi) if sep else int(lo)
        if b < a:
            raise ConfigError(f"not a CPU list: {spec!r} (range {part} runs backwards)")
        cpus.update(range(a, b + 1))
    return cpus


def pin_cpus(spec: str) -> set[int]:
    """Restrict this process to the CPUs in ``spec`` (``sched_setaffinity``); returns them.

    Call it before opening the Zenoh session: threads started afterwards (Zenoh's runtime,
    the serving threads) inherit the mask. Keeping the server on its own CPU, away from the
    controller, keeps its caches warm and avoids cross-CPU wake-ups (measured in
    ``docs/benchmarks.md``).

    :raises ConfigError: not a CPU list, or none of its CPUs is available to this process.
    """
    cpus = parse_cpu_list(spec)
    allowed = os.sched_getaffinity(0)
    if not cpus & allowed:
        raise ConfigError(
            f"--cpus {spec}: none of these CPUs is available (this process may use "
            f"{','.join(map(str, sorted(allowed)))})"
        )
    try:
        os.sched_setaffinity(0, cpus & allowed)
    except OSError as e:
        raise ConfigError(f"cannot pin to CPUs {spec}: {e.strerror or e}") from None
    logger.info("pinned to CPUs %s", ",".join(map(str, sorted(cpus & allowed))))
    return cpus & allowed
