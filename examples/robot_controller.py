"""A robot controller that gets its actions from the policy service over Zenoh, and fails safe.

It runs a real Meta-World environment with :class:`policylib.serve.controller.Controller`
at a fixed rate (``--hz``, 50 by default): each period the observation goes to
``policylib/<robot>/act`` (with the task it is executing, so the server refuses to answer
for another task), and the action is executed only if it came within the deadline
(``--deadline-ms``, one period by default), for this step, this task and this episode's
adapter, and is finite. Otherwise the arm holds (a zero action, ``--fallback``); after
``--miss-limit`` consecutive misses the controller enters SAFE_STOP and resumes after
``--resume-after`` good replies in a row (with ``--reset operator``, never by itself). The
state machine is in docs/controller.md.

Each episode is reported on ``policylib/<robot>/events/controller`` (which ``policylib-supervisor run``
uses); act latency (p50/p99) and the fail-safe's counters are printed. While it waits for an action it polls for the reply
(``--spin-us``, 2000 µs by default), which saves the wake-up (figures in docs/benchmarks.md).

Without ``--task`` it follows whatever task is active: it reads ``status`` before each
episode; an episode interrupted by a switch (the server answers ``task_mismatch``) is
dropped, not reported.

It never stops on a lost server or an active task it cannot run (a task Meta-World does
not know, such as an adapter stored under another name): it logs what went wrong and tries again after a
back-off that doubles from 0.5 s up to 10 s, until ``--retry-for`` seconds pass without a
finished episode (default: keep trying), then exits 1.

::

    policylib serve --task window-open-v3 &
    python examples/robot_controller.py --episodes 3
    python examples/robot_controller.py --task push-v3 --hz 100 --connect tcp/192.168.1.10:7447
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import time
from typing import Any

from policylib.errors import PolicylibError, ServiceTimeout, UnknownTaskError
from policylib.serve import (
    CONTROLLER_SPIN_US,
    DEFAULT_ENDPOINT,
    DEFAULT_ROBOT,
    Controller,
    FailSafe,
    PolicyClient,
    client_config,
)
from policylib.spec import EPISODE_STEPS, METAWORLD_V3_TASKS
from policylib.stats import percentiles


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="robot_controller", description=__doc__.split("\n\n")[0])
    p.add_argument("--robot", default=DEFAULT_ROBOT, help="robot id (default robot0)")
    p.add_argument(
        "--connect",
        "-e",
        action="append",
        metavar="ENDPOINT",
        help=f"zenoh endpoint to connect to (repeatable; default {DEFAULT_ENDPOINT})",
    )
    p.add_argument(
        "--mode",
        choices=["peer", "client"],
        default=None,
        help="zenoh session mode (default: the --zenoh-config file's mode, else peer)",
    )
    p.add_argument("--zenoh-config", metavar="FILE", help="zenoh JSON5 config file")
    p.add_argument(
        "--lowlatency",
        action="store_true",
        help="zenoh's low-latency unicast transport, QoS off (the server must use it too: serve --lowlatency)",
    )
    p.add_argument("--episodes", type=int, default=3, help="episodes to run")
    p.add_argument("--max-steps", type=int, default=EPISODE_STEPS, help="steps per episode")
    p.add_argument("--task", help="task to execute (default: follow the active task)")
    p.add_argument("--seed", type=int, default=1000, help="seed of the evaluation envs")
    p.add_argument(
        "--timeout", type=float, default=30.0, help="seconds to wait for the server, or for --task to become active"
    )
    p.add_argument(
        "--spin-us",
        type=_spin_us,
        default=CONTROLLER_SPIN_US,
        metavar="US",
        help="poll for each action's reply for up to this many µs (yielding the CPU between polls) "
        f"before sleeping; 0 = always sleep (default {CONTROLLER_SPIN_US:g})",
    )
    p.add_argument(
        "--retry-for",
        type=float,
        default=None,
        metavar="S",
        help="give up (exit 1) after this many seconds of failures without a finished episode (default: never)",
    )
    _failsafe_args(p)
    return p.parse_args(argv)


def _failsafe_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--hz", type=float, default=50.0, help="control rate; 0: as fast as the replies come (default 50)")
    p.add_argument("--deadline-ms", type=float, help="how long a step waits for its action (default: one period)")
    p.add_argument(
        "--miss-limit",
        type=int,
        default=FailSafe.miss_limit,
        help=f"consecutive misses that enter SAFE_STOP (default {FailSafe.miss_limit})",
    )
    p.add_argument(
        "--resume-after",
        type=int,
        default=FailSafe.resume_after,
        help=f"good replies in a row that leave SAFE_STOP (default {FailSafe.resume_after})",
    )
    p.add_argument(
        "--reset",
        choices=("auto", "operator"),
        default=FailSafe.reset,
        help="leave SAFE_STOP when replies resume (auto) or never (operator)",
    )
    p.add_argument(
        "--fallback",
        type=_action,
        default=FailSafe.fallback,
        metavar="A,B,C,D",
        help="the action executed on a miss (default: hold)",
    )


def _action(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def _failsafe(args: argparse.Namespace) -> FailSafe:
    """The controller's fail-safe settings from the options.

    :raises ConfigError: a value out of range.
    """
    return FailSafe(
        hz=args.hz or None,
        deadline_s=None if args.deadline_ms is None else args.deadline_ms * 1e-3,
        miss_limit=args.miss_limit,
        resume_after=args.resume_after,
        reset=args.reset,
        fallback=args.fallback,
    )


class Backoff:
    """Delays between retries: ``first``, doubling up to ``cap``; :meth:`reset` after a success."""

    def __init__(self, first: float = 0.5, cap: float = 10.0) -> None:
        self.first, self.cap, self.delay = first, cap, first

    def next(self) -> float:
        d, self.delay = self.delay, min(self.cap, self.delay * 2)
        return d

    def reset(self) -> None:
        self.delay = self.first


def run_episodes(ctl: Controller, episodes: int, retry_for: float | None) -> bool:
    """Run ``episodes`` episodes, retrying (with back-off) after any failure.

    :return: ``True`` when they all ran, ``False`` after ``retry_for`` seconds of failures.
    """
    log = logging.getLogger("robot_controller")
    backoff, failing_since = Backoff(), None
    while ctl.episodes < episodes:
        try:
            ctl.episode()
        except Exception as e:  # a lost server, an active task this robot cannot run, ...
            now = time.monotonic()
            failing_since = now if failing_since is None else failing_since
            if retry_for is not None and now - failing_since >= retry_for:
                log.error("giving up after %.0f s of failures: %s", now - failing_since, e)
                return False
            delay = backoff.next()
            log.warning("%s; retrying in %.1f s", _describe(e), delay)
            log.debug("episode failed", exc_info=True)
            time.sleep(delay)
            continue
        backoff.reset()
        failing_since = None
    return True


def _describe(e: Exception) -> str:
    if isinstance(e, ServiceTimeout):
        return f"lost the policy server ({e.message})"
    if isinstance(e, PolicylibError | ValueError):
        return f"cannot run the active task: {e}"
    return f"{type(e).__name__}: {e}"


def _spin_us(text: str) -> float:
    try:
        us = float(text)
    except ValueError:
        us = -1.0
    if not 0 <= us <= 100_000:
        raise argparse.ArgumentTypeError(f"the poll window must be between 0 and 100000 µs, got {text!r}")
    return us


def _make_env(task: str, seed: int) -> Any:
    """The evaluation env of ``task``; a name Meta-World does not know (an adapter stored
    under another name) is refused with a short message."""
    if task not in METAWORLD_V3_TASKS:
        raise UnknownTaskError(f"the active task {task!r} is not a Meta-World v3 task; select a task by name")
    from policylib import make_env  # the train extra, checked by main()

    return make_env(task, seed, evaluation=True)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:  # Meta-World episodes need the train extra: say so before connecting
        for module in ("gymnasium", "mujoco", "metaworld"):
            importlib.import_module(module)
    except ImportError as e:
        print(
            f"error: {e.name} is not installed: pip install 'policylib[train]' (this example runs Meta-World on the robot)",
            file=sys.stderr,
        )
        return 2
    try:
        failsafe = _failsafe(args)
        conf = client_config(args.connect, mode=args.mode, config_file=args.zenoh_config, lowlatency=args.lowlatency)
        client = PolicyClient(args.robot, conf, spin_us=args.spin_us)
    except Exception as e:  # a malformed endpoint or config file, no router to connect to
        print(f"error: {e}", file=sys.stderr)
        return 2
    with (
        client,
        Controller(
            client,
            lambda task: _make_env(task, args.seed),
            task=args.task,
            max_steps=args.max_steps,
            wait_timeout=args.timeout,
            interval=0.2,
            failsafe=failsafe,
        ) as ctl,
    ):
        try:
            done = run_episodes(ctl, args.episodes, args.retry_for)
        except KeyboardInterrupt:
            done = False
    for task, res in ctl.results.items():
        lat = ctl.latency.get(task, [])
        p = percentiles(lat, 1e3)
        print(
            f"{task}: success {sum(res)}/{len(res)}  act latency p50 {p['p50']:.3f} ms  p99 {p['p99']:.3f} ms  "
            f"({ctl.acts.get(task, 0)} acts)"
        )
    t = ctl.totals
    print(
        f"fail-safe: {t.get('misses', 0)} misses ({t.get('late', 0)} late, {t.get('stale', 0)} stale, "
        f"{t.get('nonfinite', 0)} non-finite, {t.get('timeouts', 0)} timeouts), {t.get('fallbacks', 0)} fallbacks, "
        f"{t.get('safe_stops', 0)} safe stops ({t.get('safe_stop_s', 0.0):.3f} s in SAFE_STOP)"
    )
    if ctl.interrupted:
        print(f"dropped {ctl.interrupted} episode(s) interrupted by a task switch")
    return 0 if done else 1


if __name__ == "__main__":
    sys.exit(main())
