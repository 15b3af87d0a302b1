"""The Zenoh rows of ``policylib bench serve``: act over the wire against the raw echo, interleaved.

Each row of :data:`WIRE_ROWS` has its own server subprocess: an echo server
(:func:`benchmarks.serve_roles.echo_server`, on ``ECHO_KEY/<row>``) or ``policylib serve``
(as robot ``bench-<row>``), all on one store. The rows of :data:`CLIENT_POLL_ROWS` send to the
server of an existing row with a client that polls for each reply. The :data:`MTLS_ROW` is the
``act`` row over mutual TLS with access control: ``policylib serve`` with the server config of a
PKI that :func:`policylib.serve.secure.init_secure` writes for the run, the client a Zenoh client
with the controller's certificate. All rows run interleaved in blocks, in rotating order, so they
see the same machine load.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import repo_env, stop_processes
from benchmarks.serve_roles import ECHO_KEY
from policylib.errors import ServiceTimeout, ServingError
from policylib.serve.hostqos import CONTROLLER_SPIN_US, poll_recv
from policylib.spec import ACT_DIM
from policylib.stats import percentiles

#: Robot name prefix of the benchmark's policy servers.
ROBOT = "bench"
#: The wire rows: (row, server, ``--poll-us``). ``act`` is ``policylib serve`` as shipped (its
#: default window); ``echo`` is the raw zenoh-python echo, the floor; the other two swap the
#: polling, for like-for-like ratios (``auto``: the echo picks its window as ``serve`` does).
WIRE_ROWS = (("echo", "echo", "0"), ("echo_poll", "echo", "auto"), ("act", "serve", None), ("act_block", "serve", "0"))
#: Rows whose client polls for each reply (``try_recv`` + ``sched_yield``, as ``PolicyClient(spin_us=...)`` and
#: ``examples/robot_controller.py`` do), each sent to the server of an existing row: (row, server row).
CLIENT_POLL_ROWS = (("echo_cpoll", "echo"), ("act_cpoll", "act"))
#: The act over mutual TLS with access control (robot ``bench-act_mtls``): ``policylib serve`` with the
#: ``act`` row's polling and pinning, listening on TLS only; its client has the controller role
#: (act and status, no select).
MTLS_ROW = "act_mtls"
#: Untimed requests per row before the timed blocks.
WARMUP = 500

Call = Callable[[int], Any]


def set_nice(value: int) -> None:
    """Set this process's niceness (negative values need root)."""
    os.setpriority(os.PRIO_PROCESS, 0, value)


def _server_cmd(row: str, kind: str, store_dir: Path, reply_size: int) -> list[str]:
    if kind == "echo":
        role = ["-m", "benchmarks.serve_roles", "echo", "--key", f"{ECHO_KEY}/{row}"]
        return [*role, "--reply-size", str(reply_size)]
    return ["-m", "policylib", "serve", "--store", str(store_dir), "--robot", f"{ROBOT}-{row}", "--task", "reach-v3"]


def _start_servers(
    store_dir: Path, reply_size: int, nice: int | None, pin: tuple[int, int] | None, mtls_config: Path
) -> tuple[dict[str, subprocess.Popen], dict[str, str]]:
    """One server subprocess per wire row and one for :data:`MTLS_ROW` (its Zenoh config ``mtls_config``).

    :return: the processes by row, and the endpoints of the :data:`WIRE_ROWS` servers by row.
    """
    from policylib.serve.zconfig import free_port, tcp_endpoint

    env = repo_env(OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    # With ``nice``, every server and this client run at that priority (as a robot would run
    # its control stack), so the comparison stays fair.
    pre = (lambda: set_nice(nice)) if nice is not None else None
    srv_pin = ["--cpus", str(pin[0])] if pin else []
    endpoints = {row: tcp_endpoint(free_port()) for row, _, _ in WIRE_ROWS}
    procs: dict[str, subprocess.Popen] = {}
    for row, kind, poll in WIRE_ROWS:
        poll_arg = [] if poll is None else ["--poll-us", poll]
        cmd = _server_cmd(row, kind, store_dir, reply_size)
        procs[row] = subprocess.Popen(
            [sys.executable, *cmd, "--listen", endpoints[row], *poll_arg, *srv_pin],
            env=env,
            stdout=subprocess.PIPE if kind == "echo" else subprocess.DEVNULL,
            text=True,
            stderr=subprocess.DEVNULL,
            preexec_fn=pre,
        )
    cmd = _server_cmd(MTLS_ROW, "serve", store_dir, reply_size)
    act_poll = next(poll for row, _, poll in WIRE_ROWS if row == "act")  # the act row's polling
    poll_arg = [] if act_poll is None else ["--poll-us", act_poll]
    procs[MTLS_ROW] = subprocess.Popen(
        [sys.executable, *cmd, "--zenoh-config", str(mtls_config), *poll_arg, *srv_pin],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        preexec_fn=pre,
    )
    return procs, endpoints


def wait_echo(session: Any, key: str, timeout: float = 60.0) -> None:
    """Block until the echo server on ``key`` answers.

    :raises ServiceTimeout: no answer within ``timeout`` seconds.
    """
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            session.get(key, payload=b"x", timeout=1.0).recv()
            return
        except Exception:  # zenoh raises several types while the server starts
            time.sleep(0.1)
    raise ServiceTimeout(f"the echo server on {key} did not answer within {timeout:g} s")


def _open_client(config_path: Path, timeout: float = 60.0) -> Any:
    """A Zenoh session of the role config ``config_path`` (a client: it retries until the server listens).

    :raises ServiceTimeout: no connection within ``timeout`` seconds.
    """
    import zenoh

    from policylib.errors import NetworkError
    from policylib.serve.zconfig import open_session

    deadline = time.monotonic() + timeout
    while True:
        try:
            return open_session(zenoh.Config.from_file(str(config_path)))
        except NetworkError as e:
            if time.monotonic() >= deadline:
                raise ServiceTimeout(f"no server took the connection of {config_path} within {timeout:g} s") from e
            time.sleep(0.1)


def _row_calls(
    session: Any, mtls_session: Any, obs: np.ndarray, payloads: list[bytes]
) -> tuple[dict[str, Call], dict[str, Any]]:
    """One callable per row (``call(i)`` sends request ``i``), and the policy clients of the serve rows.

    :param session: the session of the :data:`WIRE_ROWS` servers.
    :param mtls_session: the controller's session to the :data:`MTLS_ROW` server.
    """
    from policylib.serve.client import PolicyClient

    calls: dict[str, Call] = {}
    clients: dict[str, PolicyClient] = {}
    for row, kind, _ in WIRE_ROWS:
        if kind == "echo":
            wait_echo(session, f"{ECHO_KEY}/{row}")
            querier = session.declare_querier(f"{ECHO_KEY}/{row}", timeout=5.0)
            # the floor sends ready-made payloads: its time is the transport's alone
            calls[row] = lambda i, q=querier: q.get(payload=payloads[i]).recv().ok.payload.to_bytes()
        else:
            c = clients[row] = PolicyClient(f"{ROBOT}-{row}", session=session)
            c.wait_ready(timeout=60)
            c.select("reach-v3")
            calls[row] = lambda i, act=c.act: act(obs[i])
    c = clients[MTLS_ROW] = PolicyClient(f"{ROBOT}-{MTLS_ROW}", session=mtls_session)
    c.wait_ready(timeout=60)  # the server selected reach-v3 at start (the controller may not select)
    calls[MTLS_ROW] = lambda i, act=c.act: act(obs[i])
    spin_s = CONTROLLER_SPIN_US * 1e-6
    for row, server in CLIENT_POLL_ROWS:
        if server == "echo":
            querier = session.declare_querier(f"{ECHO_KEY}/{server}", timeout=5.0)
            calls[row] = lambda i, q=querier: poll_recv(q.get(payload=payloads[i]), spin_s).ok.payload.to_bytes()
        else:
            c = PolicyClient(f"{ROBOT}-{server}", session=session, spin_us=CONTROLLER_SPIN_US)
            calls[row] = lambda i, act=c.act: act(obs[i])
    return calls, clients


def _interleaved(calls: dict[str, Call], n: int, block: int, n_obs: int) -> dict[str, list[float]]:
    """Seconds per call of every row: a warm-up, then blocks of ``block`` calls, the order rotating per block."""
    for i in range(WARMUP):
        for call in calls.values():
            call(i % n_obs)
    lat: dict[str, list[float]] = {row: [] for row in calls}
    block = max(1, min(block, n))
    rows = list(calls)
    for b in range(max(1, n // block)):
        for row in rows[b % len(rows) :] + rows[: b % len(rows)]:
            call, out = calls[row], lat[row]
            for i in range(block):
                j = i % n_obs
                t0 = time.perf_counter()
                call(j)
                out.append(time.perf_counter() - t0)
    return lat


def _cached_selects(client: Any, n_select: int) -> tuple[list[float], list[float]]:
    """Alternating selects of two cached adapters: server-side swap seconds and client round trips.

    :raises ServingError: a select from the third on was not served from the cache.
    """
    swaps, rtts = [], []
    for i in range(n_select):
        t0 = time.perf_counter()
        ack = client.select("push-v3" if i % 2 == 0 else "reach-v3")
        rtts.append(time.perf_counter() - t0)
        if i >= 2:  # both adapters are cached from the third select on
            if not ack.cached:
                raise ServingError("a select of an adapter selected before was not served from the cache")
            swaps.append(ack.select_ms / 1e3)
    return swaps, rtts


def _server_figures(procs: dict[str, subprocess.Popen], statuses: dict[str, Any]) -> dict[str, Any]:
    """What each server itself spent per request (µs), its errors, and its poll window."""
    res: dict[str, Any] = {}
    for row, kind, _ in (*WIRE_ROWS, (MTLS_ROW, "serve", None)):
        if kind == "echo":
            text = procs[row].stdout.read() if procs[row].stdout else ""
            try:
                echo = json.loads(text or "{}")
            except ValueError:
                echo = {}
            res[f"server_{row}_us"], res[f"{row}_poll_us"] = echo.get("times", {}), echo.get("poll_us")
        else:
            res[f"server_{row}_us"] = statuses[row].act_us
            res[f"server_{row}_errors"] = statuses[row].errors
            res[f"{row}_poll_us"] = statuses[row].act_poll_us
    return res


def wire(
    store_dir: Path,
    obs: np.ndarray,
    n: int,
    n_select: int,
    block: int = 1000,
    nice: int | None = None,
    pin: tuple[int, int] | None = None,
) -> dict[str, Any]:
    """The Zenoh rows of :data:`WIRE_ROWS`, :data:`CLIENT_POLL_ROWS` and :data:`MTLS_ROW`, and cached selects.

    :param store_dir: the store every policy server serves (tasks ``reach-v3`` and ``push-v3``).
    :param obs: observations, cycled through.
    :param n: requests per row.
    :param n_select: cached selects over the wire, sent to the ``act`` server.
    :param block: requests per interleaved block.
    :param nice: niceness of every server and of this client.
    :param pin: ``(server_cpu, client_cpu)``: every server runs with ``--cpus server_cpu``
        (``policylib serve --cpus``), this client's session on ``client_cpu``.
    :return: per row its percentiles (µs), ``server_<row>_us``, ``<row>_poll_us``,
        ``server_<row>_errors`` (serve rows and :data:`MTLS_ROW`), ``select_cached`` and ``select_cached_rtt`` (ms),
        ``request_bytes``, ``reply_bytes`` and ``pin``.
    """

    from policylib.serve import protocol
    from policylib.serve.secure import SERVER, init_secure
    from policylib.serve.zconfig import build_config, free_port, open_session

    payloads = [protocol.encode_act(o) for o in obs]
    sample_rep = protocol.ActReplyEncoder("reach-v3", "sha256:" + "0" * 64)(np.zeros(ACT_DIM, np.float32))
    if nice is not None:
        set_nice(nice)
    with tempfile.TemporaryDirectory(prefix="policylib-bench-pki-") as pki_dir:
        pki = init_secure(pki_dir, f"{ROBOT}-{MTLS_ROW}", roles=("controller",), port=free_port())
        procs, endpoints = _start_servers(store_dir, len(sample_rep), nice, pin, pki.configs[SERVER])
        allowed = os.sched_getaffinity(0)
        try:
            if pin:  # the client's session threads inherit this at zenoh.open; restored below
                os.sched_setaffinity(0, {pin[1]})
            with (
                open_session(build_config("peer", connect=list(endpoints.values()))) as session,
                _open_client(pki.configs["controller"]) as mtls_session,
            ):
                calls, clients = _row_calls(session, mtls_session, obs, payloads)
                lat = _interleaved(calls, n, block, len(obs))
                swaps, rtts = _cached_selects(clients["act"], n_select)
                statuses = {row: c.status() for row, c in clients.items()}
        finally:
            os.sched_setaffinity(0, allowed)
            stop_processes(procs.values(), timeout=20)
    res: dict[str, Any] = {row: percentiles(v, 1e6) for row, v in lat.items()}
    res.update(_server_figures(procs, statuses))
    res.update(
        {
            "select_cached": percentiles(swaps, 1e3),
            "select_cached_rtt": percentiles(rtts, 1e3),
            "request_bytes": len(payloads[0]),
            "reply_bytes": len(sample_rep),
            **({"pin": list(pin)} if pin else {}),
        }
    )
    return res
