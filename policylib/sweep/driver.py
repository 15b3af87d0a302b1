"""The sweep driver: every run of a plan as a Ray task, with a progress view; :func:`run_sweep`.

1. Scan the run directories: a finished run (``run.json`` solved / budget exhausted) is
   ``skipped``; a run whose directory another training holds (its lock) is ``busy`` and
   not started. Nothing else is touched, and with nothing left to run Ray never starts.
2. Start Ray: embedded on this machine (``ray.init(address="local", num_cpus=...)``,
   dashboard and usage statistics off, bound to 127.0.0.1), or join a cluster with
   ``address`` (``auto``, ``ray://HOST:PORT``; the runs directory must then be shared
   storage that every node sees at the same path).
3. Submit the remaining runs in plan order, at most ``max_parallel`` at a time, each a
   task :func:`~policylib.sweep.task.train_run` requesting the plan's CPUs. A task whose
   worker dies, or whose training is killed, is retried by Ray (``retries`` per run) and
   resumes from the run's last checkpoint.
4. Every ``refresh`` seconds, read each submitted run's directory (lock, checkpoint,
   record) and hand the views to ``on_update``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace

from policylib.sweep.plan import Plan, SweepRun
from policylib.sweep.progress import Progress, read_progress
from policylib.train.rundir import RunDir

logger = logging.getLogger(__name__)

#: Run states, in the order a summary lists them.
STATES = ("queued", "running", "finished", "skipped", "busy", "failed")
#: Environment of an embedded Ray: no usage statistics, nothing sent anywhere.
_RAY_ENV = {"RAY_USAGE_STATS_ENABLED": "0", "RAY_DISABLE_DOCKER_CPU_WARNING": "1"}


@dataclass
class RunView:
    """What the driver knows about one run.

    :param state: one of :data:`STATES`.
    :param fps: env-steps/s: the record's for a finished run, else measured between the
        checkpoints written while it runs (evaluations included). A checkpoint older than
        the current attempt (a resumed run's starting point) is not a measuring point: the
        time since it was written includes the time the run was stopped.
    :param progress: what the run directory shows; until a resumed run writes its first
        checkpoint, its training sessions count the current attempt too.
    :param detail: why a run is ``busy`` or ``failed``.
    """

    run: SweepRun
    state: str = "queued"
    progress: Progress = field(default_factory=Progress)
    fps: float | None = None
    detail: str = ""
    _first: tuple[float, int] | None = field(default=None, repr=False)
    _since: float | None = field(default=None, repr=False)

    def refresh(self, running: bool | None = None) -> None:
        """Re-read the run directory; ``running`` (if given) is whether a training holds it.

        A submitted run shows ``queued`` until its training first holds the directory, then
        ``running`` until its task ends.
        """
        self.progress = read_progress(self.run.out)
        if self.progress.fps is not None:
            self.fps = self.progress.fps
        if running is None:
            return
        p = self.progress
        if not running:  # not yet started, or between two attempts, or writing its record
            self._first = self._since = None
            return
        self.state = "running"
        if self._since is None:  # the attempt's start: when its training took the lock (seen now at the latest)
            self._since = RunDir(self.run.out).locked_at() or time.time()
        if p.mtime is None or p.steps is None:
            return
        if p.mtime < self._since and p.sessions is not None:  # the attempt resuming from it is one more
            self.progress = replace(p, sessions=p.sessions + 1)
        if self._first is None:
            if p.mtime >= self._since:
                self._first = (p.mtime, p.steps)
        elif p.mtime > self._first[0] and p.steps > self._first[1]:
            self.fps = (p.steps - self._first[1]) / (p.mtime - self._first[0])


@dataclass
class SweepResult:
    """The views of every run of the plan, in plan order."""

    views: list[RunView]

    def count(self, state: str) -> int:
        return sum(v.state == state for v in self.views)

    def summary(self) -> str:
        """One line: how many runs ended in each state (and how finished runs ended)."""
        solved = sum(v.state == "finished" and v.progress.status == "solved" for v in self.views)
        counts = {s: self.count(s) for s in STATES}
        shown = [f"{n} {s}" + (f" ({solved} solved)" if s == "finished" else "") for s, n in counts.items() if n]
        return f"{len(self.views)} runs: {', '.join(shown)}".rstrip()


def scan(plan: Plan) -> list[RunView]:
    """The views of a plan's runs before anything starts: finished ones ``skipped``, held ones ``busy``."""
    views = []
    for run in plan.runs:
        v, rd = RunView(run), RunDir(run.out)
        v.refresh()
        if rd.is_finished():
            v.state = "skipped"
        elif rd.is_busy():
            v.state, v.detail = "busy", f"{run.out} is held by another training"
        views.append(v)
    return views


@contextlib.contextmanager
def ray_session(address: str | None = None, num_cpus: int | None = None) -> Iterator[None]:
    """Connect to Ray for the duration: a new embedded instance, or the cluster at ``address``.

    :param address: ``None`` (embedded), ``auto`` or ``ray://HOST:PORT``.
    :param num_cpus: CPUs of the embedded instance (default: all of this machine's).
    """
    for k, v in _RAY_ENV.items():
        os.environ.setdefault(k, v)
    import ray

    if address is None:
        ray.init(
            address="local",
            num_cpus=num_cpus or os.cpu_count() or 1,
            include_dashboard=False,
            log_to_driver=False,
            logging_level=logging.WARNING,
            _node_ip_address="127.0.0.1",
        )
    elif address.startswith("ray://"):
        ray.init(address=address, logging_level=logging.WARNING)
    else:
        ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
    try:
        yield
    finally:
        ray.shutdown()


def _outcome(ref, view: RunView) -> None:
    """Set ``view``'s state from its finished task ``ref``."""
    import ray
    from ray.exceptions import RayError, RayTaskError

    try:
        outcome = ray.get(ref)
    except RayTaskError as e:
        cause = e.cause if e.cause is not None else e
        view.state, view.detail = "failed", str(cause).strip().splitlines()[-1]
    except RayError as e:  # the worker died more often than the run's retries allow
        view.state, view.detail = "failed", f"{type(e).__name__}: {str(e).strip().splitlines()[0]}"
    else:
        view.state, view.detail = outcome.state, outcome.detail
    view.refresh()
    log = logger.warning if view.state in ("failed", "busy") else logger.info
    log("%s %s%s", view.run.name, view.state, f": {view.detail}" if view.detail else "")


def run_sweep(
    plan: Plan,
    *,
    address: str | None = None,
    num_cpus: int | None = None,
    max_parallel: int | None = None,
    refresh: float = 3.0,
    lock_wait: float = 600.0,
    on_update: Callable[[list[RunView]], None] | None = None,
) -> SweepResult:
    """Run every unfinished run of ``plan`` on Ray; see the module docstring.

    :param plan: a checked plan (:func:`~policylib.sweep.plan.load_plan`).
    :param address: Ray cluster address; ``None`` starts Ray embedded on this machine.
    :param num_cpus: CPUs of the embedded Ray (default: all).
    :param max_parallel: at most this many runs at once (default: the plan's, else as many
        as Ray's CPUs allow).
    :param refresh: seconds between two progress updates.
    :param lock_wait: seconds a retried run waits for its previous training to release the
        run directory (:func:`~policylib.sweep.task.train_run`).
    :param on_update: called with the views after every refresh and at the end.
    :return: the views of all runs.
    """
    views = scan(plan)
    pending = [v for v in views if v.state == "queued"]
    limit = max_parallel or plan.max_parallel or len(pending) or 1
    if pending:
        if on_update:
            on_update(views)
        with ray_session(address, num_cpus):
            _drive(pending, limit, refresh, lock_wait, lambda: on_update(views) if on_update else None)
    if on_update:
        on_update(views)
    return SweepResult(views)


def _drive(pending: list[RunView], limit: int, refresh: float, lock_wait: float, update: Callable[[], None]) -> None:
    import ray

    from policylib.sweep.task import RunInterrupted, train_run

    remote = ray.remote(train_run)
    queue = list(pending)
    in_flight: dict = {}
    try:
        while queue or in_flight:
            while queue and len(in_flight) < limit:
                v = queue.pop(0)
                opts = {"num_cpus": v.run.cpus, "max_retries": v.run.retries, "retry_exceptions": [RunInterrupted]}
                in_flight[remote.options(name=f"train {v.run.name}", **opts).remote(v.run, lock_wait)] = v
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=refresh)
            for ref in ready:
                _outcome(ref, in_flight.pop(ref))
            for v in in_flight.values():
                v.refresh(running=RunDir(v.run.out).is_busy())
            update()
    except BaseException:
        for ref in in_flight:  # the workers die, and their trainings checkpoint and stop
            ray.cancel(ref, force=True)
        raise
