"""The act path under load: ``policylib serve`` beside the usual ways to serve a policy, and its levers.

Every row of :data:`LOAD_ROWS` has its own server subprocess holding the project's
:class:`~policylib.serve.runtime.Runtime` on one store, serving one task (:data:`TASK`):

- the peers: ``policylib serve`` as shipped (``act``), the same act computed inside a zenoh
  callback (``act_callback``), a websocket server with msgpack as openpi serves
  (``websocket``), gRPC as LeRobot's asynchronous inference serves (``grpc``), and the raw
  zenoh-python echo (``echo``, the floor); :mod:`benchmarks.peers` has their servers
  and clients;
- the levers: ``policylib serve`` with one thing changed (:class:`LoadRow` says what).

The rows run interleaved in blocks, in rotating order, first on the machine as it is
(``idle``), then beside :class:`~benchmarks.load.CpuLoad` (``loaded``: one busy loop per
CPU), with the same servers and the same clients. Before timing, the first action of every
path is checked against the in-process ``Runtime``'s action for the same observation.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import repo_env, stop_processes
from benchmarks.load import CpuLoad
from benchmarks.serve_roles import ECHO_KEY
from benchmarks.serve_wire import ROBOT, Call
from policylib.errors import ServiceTimeout, ServingError
from policylib.stats import percentiles

logger = logging.getLogger(__name__)

#: The task every path serves.
TASK = "reach-v3"
#: The conditions, in the order they run.
CONDITIONS = ("idle", "loaded")
#: ``ZENOH_RUNTIME`` of the thread-count lever (one worker thread for Zenoh's app and rx pools).
ZENOH_RUNTIME = "(app: (worker_threads: 1), rx: (worker_threads: 1))"
#: ``ZENOH_RUNTIME`` of zenoh's own defaults (each role on threads of its own), against policylib's
#: one runtime thread (:data:`policylib.serve.zconfig.ONE_THREAD_RUNTIME`).
ZENOH_DEFAULT_RUNTIME = "()"
#: ``sys.setswitchinterval`` of the switch-interval lever, seconds (Python's default: 5 ms).
SWITCH_INTERVAL_S = 0.0005
#: The niceness of the niceness lever (negative: needs root or CAP_SYS_NICE).
NICE = -10
#: The ``SCHED_FIFO`` priority of the real-time lever (needs root or CAP_SYS_NICE).
FIFO_PRIORITY = 1
#: The zenoh configuration file of the low-latency lever for the servers without ``--lowlatency``
#: (the callback and the bench's own ``serve`` role): :data:`policylib.serve.zconfig.LOWLATENCY`.
LOWLATENCY = {"transport": {"unicast": {"lowlatency": True, "qos": {"enabled": False}}}}
#: The poll window of the spin rows, µs (:data:`policylib.serve.hostqos.SERVE_POLL_US`).
SPIN_US = "1000"
#: Untimed requests per row and condition before the timed blocks (at most).
WARMUP = 500
#: Targets of the section: act p50 <= the websocket p50 and act p99 <= 1.2x the echo p99 under
#: each condition; the idle act p99 <= 1 ms.
LOAD_TARGETS = {"act_vs_websocket_p50": 1.0, "act_vs_echo_p99": 1.2, "idle_act_p99_ms": 1.0}


@dataclass(frozen=True)
class LoadRow:
    """One path of the section: its server and what it changes against the shipped act.

    :param name: the row's key in the figures.
    :param kind: ``serve`` (``policylib serve``), ``callback``, ``websocket``, ``grpc``, ``echo``
        or ``websocket_echo``.
    :param poll_us: ``policylib serve --poll-us`` (``None``: its default).
    :param backoff: ``False``: the act thread's spin without its back-off under contention
        (:class:`~policylib.serve.hostqos.SpinBackoff`); ``None``: the server's default.
    :param lowlatency: zenoh's low-latency unicast transport with QoS off, on the server
        (``--lowlatency``) and the client.
    :param zenoh_runtime: the server's ``ZENOH_RUNTIME``.
    :param switch_s: the server's ``sys.setswitchinterval``.
    :param nice: the server's niceness.
    :param fifo: run the server under ``SCHED_FIFO`` (:data:`FIFO_PRIORITY`).
    :param warm_ahead_us: ``policylib serve --warm-ahead-us`` (``None``: off).
    """

    name: str
    kind: str
    poll_us: str | None = None
    backoff: bool | None = None
    lowlatency: bool = False
    zenoh_runtime: str | None = None
    switch_s: float | None = None
    nice: int | None = None
    fifo: bool = False
    warm_ahead_us: str | None = None


#: The peers, then the levers (each the shipped act with one change), then two of them combined.
LOAD_ROWS = (
    LoadRow("act", "serve"),
    LoadRow("act_callback", "callback"),
    LoadRow("websocket", "websocket"),
    LoadRow("grpc", "grpc"),
    LoadRow("echo", "echo"),
    LoadRow("websocket_echo", "websocket_echo"),
    LoadRow("act_block", "serve", poll_us="0"),
    LoadRow("act_lowlatency", "serve", lowlatency=True),
    LoadRow("act_zenoh_runtime", "serve", zenoh_runtime=ZENOH_RUNTIME),
    LoadRow("act_zenoh_default_runtime", "serve", zenoh_runtime=ZENOH_DEFAULT_RUNTIME),
    LoadRow("act_switch", "serve", switch_s=SWITCH_INTERVAL_S),
    LoadRow("act_nice", "serve", nice=NICE),
    LoadRow("act_fifo", "serve", fifo=True),
    LoadRow("act_block_lowlatency", "serve", poll_us="0", lowlatency=True),
    LoadRow("act_callback_lowlatency", "callback", lowlatency=True),
    LoadRow("act_spin", "serve", poll_us=SPIN_US, backoff=False),
    LoadRow("act_backoff", "serve", poll_us=SPIN_US, backoff=True),
    LoadRow("act_backoff_lowlatency", "serve", poll_us=SPIN_US, backoff=True, lowlatency=True),
)
PEER_ROWS = ("act", "act_callback", "websocket", "grpc", "echo", "websocket_echo")
#: The floors: ready-made replies of an act reply's size, no act (their replies are not actions).
ECHO_ROWS = ("echo", "websocket_echo")
#: Rows whose servers listen on a TCP port of their own (not Zenoh).
TCP_KINDS = ("websocket", "websocket_echo", "grpc")
LEVER_ROWS = tuple(r.name for r in LOAD_ROWS if r.name not in PEER_ROWS)


def _robot(row: LoadRow) -> str:
    return f"{ROBOT}-load-{row.name}"


def _preexec(row: LoadRow) -> Callable[[], None] | None:
    """What the server's process does before it starts: its niceness, its scheduling policy."""
    if row.nice is None and not row.fifo:
        return None

    def pre() -> None:
        if row.nice is not None:
            os.setpriority(os.PRIO_PROCESS, 0, row.nice)
        if row.fifo:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))

    return pre


def _server_cmd(row: LoadRow, store_dir: Path, address: str, ll_file: Path, reply_size: int) -> list[str]:
    """The server's command line (``address``: a Zenoh endpoint, or a TCP port for websocket and gRPC)."""
    common = ["--store", str(store_dir), "--task", TASK]
    if row.kind == "echo":
        key = ["--key", f"{ECHO_KEY}/load-{row.name}", "--reply-size", str(reply_size)]
        return ["-m", "benchmarks.serve_roles", "echo", *key, "--listen", address]
    if row.kind == "websocket_echo":
        return ["-m", "benchmarks.peers", "websocket", *common, "--port", address, "--echo"]
    if row.kind in TCP_KINDS:
        return ["-m", "benchmarks.peers", row.kind, *common, "--port", address]
    args = [*common, "--robot", _robot(row), "--listen", address]
    ll_args = ["--zenoh-config", str(ll_file)] if row.lowlatency else []
    if row.kind == "callback":
        return ["-m", "benchmarks.peers", "callback", *args, *ll_args]
    args += ["--poll-us", row.poll_us] if row.poll_us is not None else []
    args += ["--warm-ahead-us", row.warm_ahead_us] if row.warm_ahead_us is not None else []
    if row.switch_s is not None or row.backoff is False:  # a process-wide setting: the bench's serve role
        role = ["-m", "benchmarks.serve_roles", "serve", *args, *ll_args]
        role += ["--switch-interval", str(row.switch_s)] if row.switch_s is not None else []
        return role + (["--no-spin-backoff"] if row.backoff is False else [])
    return ["-m", "policylib", "serve", *args, *(["--lowlatency"] if row.lowlatency else [])]


@dataclass
class _Servers:
    """The running servers by row, their addresses, their logs, and the rows that could not start."""

    procs: dict[str, subprocess.Popen]
    addresses: dict[str, str]
    logs: dict[str, Path]
    unavailable: dict[str, str]

    def stop(self) -> None:
        stop_processes(self.procs.values(), timeout=20)

    def log_tail(self, row: str) -> str:
        with contextlib.suppress(OSError):
            return self.logs[row].read_text(errors="replace")[-2000:]
        return ""


def _start(servers: _Servers, rows: tuple[LoadRow, ...], store_dir: Path, workdir: Path, reply_size: int) -> None:
    """One server subprocess per row into ``servers``; a row whose process cannot start as asked is left out
    (``servers.unavailable`` says why)."""
    from policylib.serve.zconfig import free_port, tcp_endpoint

    ll_file = workdir / "lowlatency.json5"
    ll_file.write_text(json.dumps(LOWLATENCY))
    for row in rows:
        port = free_port()
        address = str(port) if row.kind in TCP_KINDS else tcp_endpoint(port)
        env = repo_env(OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
        if row.zenoh_runtime:
            env["ZENOH_RUNTIME"] = row.zenoh_runtime
        log = servers.logs[row.name] = workdir / f"server-{row.name}.log"
        try:
            with log.open("w") as err:
                servers.procs[row.name] = subprocess.Popen(
                    [sys.executable, *_server_cmd(row, store_dir, address, ll_file, reply_size)],
                    env=env,
                    stdout=subprocess.DEVNULL if row.kind == "serve" else subprocess.PIPE,
                    stderr=err,
                    text=True,
                    preexec_fn=_preexec(row),
                )
        except (OSError, subprocess.SubprocessError) as e:  # a niceness or a policy this user may not set
            servers.unavailable[row.name] = f"the server could not start ({type(e).__name__}: {e})"
            logger.warning("load row %s not measured: %s", row.name, servers.unavailable[row.name])
            continue
        servers.addresses[row.name] = address


def _wait(first: Callable[[], Any], what: str, timeout: float = 60.0) -> Any:
    """Call ``first`` until it returns (a server still starting raises), within ``timeout`` seconds.

    :raises ServiceTimeout: it kept failing.
    """
    deadline = time.monotonic() + timeout
    while True:
        try:
            return first()
        except Exception as e:
            if time.monotonic() >= deadline:
                raise ServiceTimeout(f"{what} did not answer within {timeout:g} s ({type(e).__name__}: {e})") from None
            time.sleep(0.1)


def _zenoh_client(
    row: LoadRow, session: Any, address: str, obs: np.ndarray, payloads: list[bytes]
) -> tuple[Call, Callable[[], Any]]:
    """The timed call of a Zenoh row, and what its server last reports (``None`` for the echo)."""
    from policylib.serve.client import PolicyClient

    if row.kind == "echo":
        key = f"{ECHO_KEY}/load-{row.name}"
        querier = session.declare_querier(key, timeout=5.0)
        _wait(lambda: querier.get(payload=payloads[0]).recv().ok.payload.to_bytes(), f"the echo server on {key}")
        return (lambda i: querier.get(payload=payloads[i]).recv().ok.payload.to_bytes()), lambda: None
    client = PolicyClient(_robot(row), session=session)
    if row.kind == "serve":
        client.wait_ready(timeout=60)
        return (lambda i: client.act(obs[i]).action), client.status
    _wait(lambda: client.act(obs[0]), f"the callback server {_robot(row)}")
    return (lambda i: client.act(obs[i]).action), lambda: None


def _clients(
    stack: contextlib.ExitStack, servers: _Servers, rows: tuple[LoadRow, ...], obs: np.ndarray
) -> tuple[dict[str, Call], dict[str, Callable[[], Any]]]:
    """The timed call of every started row (``call(i)`` sends observation ``i``), and the status getters."""

    from benchmarks.peers import GrpcPeer, WebsocketPeer, packb
    from policylib.serve import protocol
    from policylib.serve.zconfig import build_config, open_session

    payloads = [protocol.encode_act(o) for o in obs]
    ws_payloads = [packb({"obs": o}) for o in obs]
    started = [r for r in rows if r.name in servers.addresses]
    sessions: dict[bool, Any] = {}
    for ll in (False, True):
        eps = [
            servers.addresses[r.name] for r in started if r.kind in ("serve", "callback", "echo") and r.lowlatency == ll
        ]
        if eps:
            sessions[ll] = stack.enter_context(open_session(build_config("peer", connect=eps, lowlatency=ll)))
    calls: dict[str, Call] = {}
    status: dict[str, Callable[[], Any]] = {}
    for row in started:
        address = servers.addresses[row.name]
        if row.kind == "websocket_echo":
            ws = WebsocketPeer(int(address))
            stack.callback(ws.close)
            calls[row.name], status[row.name] = (lambda i, echo=ws.echo: echo(ws_payloads[i])), lambda: None
        elif row.kind in TCP_KINDS:
            peer = (WebsocketPeer if row.kind == "websocket" else GrpcPeer)(int(address))
            stack.callback(peer.close)
            calls[row.name], status[row.name] = (lambda i, act=peer.act: act(obs[i])), lambda: None
        else:
            calls[row.name], status[row.name] = _zenoh_client(row, sessions[row.lowlatency], address, obs, payloads)
    return calls, status


def _check_actions(calls: dict[str, Call], reference: np.ndarray) -> None:
    """Every path's action for observation 0 is the in-process runtime's.

    :raises ServingError: a path computed another action.
    """
    for row, call in calls.items():
        if row in ECHO_ROWS:
            continue
        got = np.asarray(call(0), np.float32)
        if got.shape != reference.shape or not np.allclose(got, reference, rtol=1e-5, atol=1e-5):
            raise ServingError(f"the {row} path returned {got.tolist()}, the in-process runtime {reference.tolist()}")


def interleaved(
    calls: dict[str, Call], n: int, block: int, n_obs: int, warmup: int = WARMUP
) -> tuple[dict[str, list[float]], dict[str, int]]:
    """``n`` timed calls per row, in blocks of ``block``, the order of the rows rotating per block.

    :param calls: ``call(i)`` sends observation ``i`` on one path.
    :param n: timed calls per row (the last block may be shorter).
    :param block: calls per block.
    :param n_obs: the observations cycled through.
    :param warmup: untimed calls per row first (at most ``n``).
    :return: seconds per successful call by row, and the failed calls by row.
    """
    errors = dict.fromkeys(calls, 0)
    for i in range(min(warmup, n)):
        for row, call in calls.items():
            try:
                call(i % n_obs)
            except Exception:
                errors[row] += 1
    lat: dict[str, list[float]] = {row: [] for row in calls}
    block = max(1, min(block, n))
    sizes = [block] * (n // block) + ([n % block] if n % block else [])
    rows = list(calls)
    clock = time.perf_counter
    for b, size in enumerate(sizes):
        for row in rows[b % len(rows) :] + rows[: b % len(rows)]:
            call, out = calls[row], lat[row]
            for i in range(size):
                j = (b * block + i) % n_obs
                t0 = clock()
                try:
                    call(j)
                except Exception:
                    errors[row] += 1
                    continue
                out.append(clock() - t0)
    return lat, errors


def _server_reports(servers: _Servers) -> dict[str, dict[str, Any]]:
    """What the echo and peer servers printed when they stopped (``{}`` for the others)."""
    out: dict[str, dict[str, Any]] = {}
    for row, p in servers.procs.items():
        text = p.stdout.read() if p.stdout else ""
        try:
            out[row] = json.loads(text.strip().splitlines()[-1]) if text.strip() else {}
        except ValueError:
            out[row] = {}
    return out


def _reference(store_dir: Path, obs: np.ndarray) -> np.ndarray:
    """The in-process runtime's action for observation 0 (merged, as every server)."""
    from adapters_store import Store
    from policylib.serve.runtime import Runtime, find_base

    store = Store(store_dir)
    rt = Runtime(store, find_base(store), merge=True)
    rt.select(TASK, must_persist=False)
    rt.settle()
    try:
        return rt.act(obs[0]).action.copy()
    finally:
        rt.close()


def _condition(
    calls: dict[str, Call], status: dict[str, Callable[[], Any]], n: int, block: int, n_obs: int
) -> dict[str, Any]:
    lat, errors = interleaved(calls, n, block, n_obs)
    res: dict[str, Any] = {row: percentiles(v, 1e6) if v else {"n": 0} for row, v in lat.items()}
    res["client_errors"] = errors
    res["server_us"] = {}
    for row, get in status.items():
        st = get()
        if st is not None:
            res["server_us"][row] = st.act_us
    return res


def measure_load(
    store_dir: Path, obs: np.ndarray, n: int, block: int = 500, rows: tuple[LoadRow, ...] = LOAD_ROWS
) -> dict[str, Any]:
    """Every row of ``rows``, idle and beside a CPU load (one busy loop per CPU), interleaved.

    The load starts after the idle rows and is stopped (terminated and joined) before this
    returns, also on an error.

    :param store_dir: the store every server serves (task :data:`TASK`).
    :param obs: observations, cycled through.
    :param n: timed requests per row and condition.
    :param block: requests per interleaved block.
    :param rows: the rows to measure.
    :raises ServingError: a path computed another action than the in-process runtime.
    :return: per condition the percentiles (µs) by row, ``client_errors`` and ``server_us`` (the
        serve rows' own act times); ``server_errors`` by row; ``unavailable`` (rows whose server
        could not start, and why); ``load_pids`` and ``load_running`` (pids still alive: none);
        ``n``, ``block``, ``cpus``, ``rows``.
    """
    import tempfile

    from policylib.serve import protocol
    from policylib.spec import ACT_DIM

    reference = _reference(store_dir, obs)
    reply_size = len(protocol.ActReplyEncoder(TASK, "sha256:" + "0" * 64)(np.zeros(ACT_DIM, np.float32)))
    res: dict[str, Any] = {"n": n, "block": max(1, min(block, n)), "rows": [r.name for r in rows]}
    load = CpuLoad()
    res["cpus"] = load.cpus
    with tempfile.TemporaryDirectory(prefix="policylib-bench-load-") as tmp:
        servers = _Servers({}, {}, {}, {})
        try:
            _start(servers, rows, store_dir, Path(tmp), reply_size)
            with contextlib.ExitStack() as stack:
                try:
                    calls, status = _clients(stack, servers, rows, obs)
                except ServiceTimeout as e:
                    dead = {r: servers.log_tail(r) for r, p in servers.procs.items() if p.poll() is not None}
                    raise ServiceTimeout(f"{e}; servers that exited: {dead or 'none'}") from None
                _check_actions(calls, reference)
                res["idle"] = _condition(calls, status, n, block, len(obs))
                logger.info("load section: idle rows done")
                with load:
                    res["loaded"] = _condition(calls, status, n, block, len(obs))
                logger.info("load section: loaded rows done")
                finals = {row: get() for row, get in status.items()}
        finally:
            load.stop()
            servers.stop()
        reports = _server_reports(servers)
    res["server_errors"] = {
        row: (finals[row].errors if finals.get(row) is not None else reports.get(row, {}).get("errors", 0))
        for row in calls
    }
    res["unavailable"] = servers.unavailable
    res["load_pids"], res["load_running"] = load.pids, load.running()
    res["targets"] = load_targets(res)
    return res


def load_targets(res: dict[str, Any]) -> dict[str, Any]:
    """The verdicts on :data:`LOAD_TARGETS` and the ratios behind them (per condition)."""
    t: dict[str, Any] = {}
    for cond in CONDITIONS:
        m = res.get(cond) or {}
        act, ws, echo = m.get("act"), m.get("websocket"), m.get("echo")
        if not (act and ws and echo and act.get("n") and ws.get("n") and echo.get("n")):
            continue
        t[f"{cond}_act_vs_websocket_p50"] = act["p50"] / ws["p50"]
        t[f"{cond}_act_vs_websocket_p50_ok"] = act["p50"] <= LOAD_TARGETS["act_vs_websocket_p50"] * ws["p50"]
        t[f"{cond}_act_vs_echo_p99"] = act["p99"] / echo["p99"]
        t[f"{cond}_act_vs_echo_p99_ok"] = act["p99"] <= LOAD_TARGETS["act_vs_echo_p99"] * echo["p99"]
        ws_echo = m.get("websocket_echo") or {}
        if ws_echo.get("n"):  # the two transports' floors, side by side (no target)
            t[f"{cond}_echo_vs_websocket_echo_p50"] = echo["p50"] / ws_echo["p50"]
    idle_act = (res.get("idle") or {}).get("act") or {}
    if idle_act.get("n"):
        t["idle_act_p99_ok"] = idle_act["p99"] <= LOAD_TARGETS["idle_act_p99_ms"] * 1e3
    return t
