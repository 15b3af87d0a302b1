"""The floor of ``policylib bench soak``: a raw zenoh-python echo at the soak's rate, on the same machine.

Before the soak's clock starts, an echo server (:func:`benchmarks.serve_roles.echo_server`
with ``--poll-us 0``: a plain zenoh-python queryable, no policy, no policylib serving code)
runs in its own process and answers every query with as many bytes as an ``act`` reply; a
client configured as the controller's sends requests of an ``act`` request's size at the
controller's rate (sleeping until the next period, as the control loop does) and polls for
each reply as the controller's client does (:data:`~policylib.serve.hostqos.CONTROLLER_SPIN_US`,
with its back-off). Its round trip is what the machine itself costs at that rate: at a low
rate a CPU idle between requests can be slow to wake, whatever runs on it, and the soak's act
p99 is read against this figure.
"""

from __future__ import annotations

import logging
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from benchmarks.common import repo_env, stop_processes
from benchmarks.serve_roles import ECHO_KEY
from benchmarks.serve_wire import wait_echo
from policylib.errors import ConfigError, ServingError
from policylib.spec import ACT_DIM, OBS_DIM
from policylib.stats import percentiles

logger = logging.getLogger(__name__)

#: The key expression of the soak's echo server.
FLOOR_KEY = f"{ECHO_KEY}/soak-floor"
#: Seconds the client waits for one echo reply (a reply later than a period still counts, as its round trip).
REPLY_TIMEOUT_S = 5.0
#: Untimed requests before the timed ones (the querier's first routes).
WARMUP = 5


def payload_sizes(task: str) -> tuple[int, int]:
    """The sizes of the controller's ``act`` request and of the server's reply for ``task``, in bytes."""
    from policylib.serve import protocol

    request = protocol.encode_act(np.zeros(OBS_DIM, np.float32), seq=1, task=task)
    reply = protocol.ActReplyEncoder(task, "sha256:" + "0" * 64)(np.zeros(ACT_DIM, np.float32), 1)
    return len(request), len(reply)


def fixed_rate(send: Callable[[], Any], hz: float, seconds: float) -> list[float]:
    """Call ``send`` once per period of ``1 / hz`` s for ``seconds`` s, sleeping until each period
    (after an overrun, the next period starts at once, as in the control loop).

    :param send: one request and its reply.
    :param hz: the rate.
    :param seconds: how long.
    :return: the seconds of every call.
    """
    period, clock, rtts = 1.0 / hz, time.perf_counter, []
    next_t = clock()
    end = next_t + seconds
    while next_t < end:
        now = clock()
        if next_t > now:
            time.sleep(next_t - now)
        elif now - next_t >= period:
            next_t = now
        start = next_t
        t0 = clock()
        send()
        rtts.append(clock() - t0)
        next_t = start + period
    return rtts


def _echo_call(querier: Any, payload: bytes, spin_s: float) -> Callable[[], bytes]:
    """One request on ``querier`` and its reply, polled for as the controller's client polls.

    :raises ServingError: the echo answered with an error (it did not answer in time).
    """
    from policylib.serve.hostqos import SpinBackoff, poll_recv

    backoff = SpinBackoff() if spin_s else None

    def call() -> bytes:
        reply = poll_recv(querier.get(payload=payload), spin_s, backoff)
        if reply.ok is None:
            raise ServingError(
                f"the echo server on {FLOOR_KEY} answered with an error: {reply.err.payload.to_bytes()!r}"
            )
        return reply.ok.payload.to_bytes()

    return call


def measure_floor(hz: float, seconds: float, task: str) -> dict[str, Any]:
    """The raw echo's round trip at ``hz`` for ``seconds`` (see the module docstring).

    The echo server runs in its own process for the measurement and is stopped after it.

    :param hz: the controller's rate.
    :param seconds: how long to measure.
    :param task: the active task (the payloads carry its name, as the controller's do).
    :raises ConfigError: ``hz`` or ``seconds`` not positive.
    :raises ServiceTimeout: the echo server did not answer within a minute of its start.
    :return: ``hz``, ``seconds``, ``p50_ms``, ``p99_ms``, ``max_ms``, ``n``, ``request_bytes``,
        ``reply_bytes`` and ``spin_us`` (the client's polling window).
    """
    from policylib.serve import zconfig
    from policylib.serve.hostqos import CONTROLLER_SPIN_US

    if not (hz > 0 and seconds > 0):
        raise ConfigError(f"the floor needs a positive rate and duration, got {hz!r} Hz for {seconds!r} s")
    request_bytes, reply_bytes = payload_sizes(task)
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    cmd = [sys.executable, "-m", "benchmarks.serve_roles", "echo", "--listen", endpoint]
    cmd += ["--reply-size", str(reply_bytes), "--poll-us", "0", "--key", FLOOR_KEY]
    proc = subprocess.Popen(cmd, env=repo_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        with zconfig.open_session(zconfig.client_config([endpoint])) as session:
            wait_echo(session, FLOOR_KEY)
            querier = session.declare_querier(FLOOR_KEY, timeout=REPLY_TIMEOUT_S)
            call = _echo_call(querier, b"\x00" * request_bytes, CONTROLLER_SPIN_US * 1e-6)
            for _ in range(WARMUP):
                call()
            rtts = fixed_rate(call, hz, seconds)
    finally:
        stop_processes([proc], timeout=20)
    p = percentiles(rtts, 1e3)
    res = {
        "hz": hz,
        "seconds": seconds,
        "p50_ms": p["p50"],
        "p99_ms": p["p99"],
        "max_ms": max(rtts, default=float("nan")) * 1e3,
        "n": p["n"],
        "request_bytes": request_bytes,
        "reply_bytes": reply_bytes,
        "spin_us": CONTROLLER_SPIN_US,
    }
    logger.info("floor: raw echo at %g Hz, p50 %.3f ms, p99 %.3f ms (n %d)", hz, res["p50_ms"], res["p99_ms"], p["n"])
    return res
