"""At the robot's own rate: ``policylib bench serve --only rate``.

A robot does not send acts back to back: it sends one observation per control period and
waits, and between acts the caches go cold and the cores go idle. This section measures each
path at a rate, with think time: every request is sent at its tick (``1/hz`` after the
previous tick, or at once when the reply came late) and timed from send to reply, after
back-to-back requests (rate ``0``) as the reference. The paths, each with its own server
subprocess on the store's task (:mod:`benchmarks.serve_load` starts them):

- ``act``: ``policylib serve`` as shipped, through :class:`~policylib.serve.client.PolicyClient`
  as the controller example configures it (a reply-poll window of
  :data:`~policylib.serve.hostqos.CONTROLLER_SPIN_US`);
- ``echo``: the raw zenoh-python query/reply echo with an act reply's size (the floor);
- ``websocket`` and ``grpc``: the peers of :mod:`benchmarks.peers` (openpi's and LeRobot's way);
- the levers, each the shipped act with one change: ``act_client_block`` (the same server, a
  client that sleeps in ``recv()`` instead of polling for its reply), ``act_block`` (the
  server's act thread never polls: ``--poll-us 0``), ``act_lowlatency`` (zenoh's
  low-latency transport on both ends), ``act_warm`` (the server warms the act path
  :data:`WARM_AHEAD_US` µs before the robot's next act is due, ``--warm-ahead-us``, then polls
  for its window) and ``act_warm_block`` (a warm-up :data:`WARM_BLOCK_AHEAD_US` µs ahead, then
  a sleep: ``--poll-us 0``); their servers' acts and warm-ups, from the line each logs as it
  stops, are printed beside the tables.

Beside the wire rows, the actor's forward alone is timed in process per layout of its weights,
warm and with the caches flushed before each act (:mod:`benchmarks.rate_layout`).

Rows run interleaved in blocks, in rotating order, at each rate in turn; the 1-minute load
average is recorded at the start of every rate. With ``cpu_latency``, the whole run repeats
while this process holds a CPU latency request of 0 µs (:func:`policylib.serve.hostqos.cpu_latency_request`:
system-wide, so it cannot be interleaved with the rows without it). With ``contention``, it
repeats beside :data:`CONTENTION_PROCS` CPU-bound processes (:class:`~benchmarks.load.CpuLoad`,
started before the servers and stopped by their pids at the end of the pass). Results go between
``<!-- bench:serve-rate:start -->`` and ``<!-- bench:serve-rate:end -->`` in docs/benchmarks.md.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import BENCH_MD, machine_info, machine_note, md_table, met, print_table
from benchmarks.load import CpuLoad
from benchmarks.rate_layout import layout_figures, layout_markdown, think_figures, think_markdown
from benchmarks.serve_load import TASK, LoadRow, _check_actions, _clients, _reference, _robot, _Servers, _start
from benchmarks.serve_wire import Call
from policylib.stats import percentiles

logger = logging.getLogger(__name__)

#: The warm-ahead of the warm row, µs (``policylib serve --warm-ahead-us``): the act thread polls
#: for its window (1000 µs) after the warm-up, so the act may come up to a window late.
WARM_AHEAD_US = "1000"
#: The warm-ahead of the warm row whose act thread sleeps after the warm-up (``--poll-us 0``), µs:
#: shorter, because a sleep lets the caches cool again.
WARM_BLOCK_AHEAD_US = "200"
#: The line a warm row's server logs as it stops (:mod:`policylib.serve.robot`).
WARM_LOG = re.compile(r"robot \S+: (\d+) acts, (\d+) warm-ups of the act path")
#: CPU-bound processes beside the servers in the contention pass.
CONTENTION_PROCS = 2
#: Rates of a run, Hz (0: back to back).
RATES = (0.0, 50.0, 100.0, 500.0)
#: The servers of the section (``act_client_block`` is a second client of the ``act`` server).
RATE_ROWS = (
    LoadRow("act", "serve"),
    LoadRow("echo", "echo"),
    LoadRow("websocket", "websocket"),
    LoadRow("grpc", "grpc"),
    LoadRow("act_block", "serve", poll_us="0"),
    LoadRow("act_lowlatency", "serve", lowlatency=True),
    LoadRow("act_warm", "serve", warm_ahead_us=WARM_AHEAD_US),
    LoadRow("act_warm_block", "serve", poll_us="0", warm_ahead_us=WARM_BLOCK_AHEAD_US),
)
ROW_LABELS = {
    "act": "policylib act (`PolicyClient`, as the controller example)",
    "echo": "raw zenoh echo",
    "websocket": "websocket act, openpi style",
    "grpc": "gRPC act, LeRobot style",
    "act_client_block": "lever: act, a client that sleeps for its reply",
    "act_block": "lever: act, server act thread never polls (`--poll-us 0`)",
    "act_lowlatency": "lever: act over zenoh's low-latency transport",
    "act_warm": f"lever: act, the server warms the act path {WARM_AHEAD_US} µs ahead (`--warm-ahead-us`)",
    "act_warm_block": f"lever: act, warmed {WARM_BLOCK_AHEAD_US} µs ahead, then the act thread sleeps (`--poll-us 0`)",
}
#: What the column headers add for each pass.
PASS_LABELS = {
    "default": "",
    "cpu_latency": " + CPU latency request",
    "contention": f" + {CONTENTION_PROCS} CPU-bound processes",
}
#: Targets at 50 Hz: act p50 <= the websocket p50; act p99 <= 1 ms; act p50 <= 1.5x its own back-to-back p50.
TARGET_HZ, TARGET_P99_US, TARGET_B2B_RATIO = 50.0, 1000.0, 1.5
#: Settings of a quick run (tests).
QUICK: dict[str, Any] = {"n": 40, "block": 20, "rates": (0.0, 100.0)}


def _act_calls(calls: dict[str, Call], servers: _Servers, obs: np.ndarray, stack: contextlib.ExitStack) -> None:
    """The act rows through ``PolicyClient`` with the controller's reply poll, and ``act_client_block`` beside them."""
    from policylib.serve.client import PolicyClient
    from policylib.serve.hostqos import CONTROLLER_SPIN_US
    from policylib.serve.zconfig import build_config, open_session

    for row in RATE_ROWS:
        if row.kind != "serve" or row.name not in servers.addresses:
            continue
        conf = build_config("peer", connect=[servers.addresses[row.name]], lowlatency=row.lowlatency)
        session = stack.enter_context(open_session(conf))
        spun = PolicyClient(_robot(row), session=session, spin_us=CONTROLLER_SPIN_US)
        spun.wait_ready(timeout=60)
        calls[row.name] = lambda i, c=spun: c.act(obs[i]).action
        if row.name == "act":
            block = PolicyClient(_robot(row), session=session, spin_us=0.0)
            calls["act_client_block"] = lambda i, c=block: c.act(obs[i]).action


def paced(calls: dict[str, Call], hz: float, n: int, block: int, n_obs: int, warmup: int = 20) -> dict[str, Any]:
    """``n`` timed calls per row at ``hz`` (0: back to back), in blocks of ``block``, the rows' order rotating.

    :return: the percentiles (µs) by row, with ``errors``.
    """
    period, clock = (1.0 / hz if hz > 0 else 0.0), time.perf_counter
    lat: dict[str, list[float]] = {r: [] for r in calls}
    errors = dict.fromkeys(calls, 0)
    rows, sizes = list(calls), [min(block, n - k) for k in range(0, n, block)]
    for b, size in enumerate(sizes):
        for row in rows[b % len(rows) :] + rows[: b % len(rows)]:
            call, out, tick = calls[row], lat[row], clock()
            for i in range(-warmup if b == 0 else 0, size):
                now = clock()
                if tick > now:
                    time.sleep(tick - now)
                t0 = clock()
                try:
                    call((b * block + i) % n_obs)
                except Exception:
                    errors[row] += 1
                    continue
                if i >= 0:
                    out.append(clock() - t0)
                tick = max(tick + period, clock())
    return {r: {**(percentiles(v, 1e6) if v else {"n": 0}), "errors": errors[r]} for r, v in lat.items()}


def _warm_ups(servers: _Servers) -> dict[str, dict[str, int]]:
    """The acts and warm-ups each warm row's server logged as it stopped, by row."""
    out = {}
    for row in RATE_ROWS:
        m = WARM_LOG.search(servers.log_tail(row.name)) if row.warm_ahead_us is not None else None
        if m:
            out[row.name] = {"acts": int(m[1]), "warm_ups": int(m[2])}
    return out


def _one_pass(
    store_dir: Path, obs: np.ndarray, rates: tuple[float, ...], n: int, block: int, warm_ups: dict[str, Any]
) -> dict[str, Any]:
    """Every row at every rate, with the servers of one start; the warm rows' warm-ups into ``warm_ups``."""
    from policylib.serve import protocol

    reference = _reference(store_dir, obs)
    reply_size = len(protocol.ActReplyEncoder(TASK, "sha256:" + "0" * 64)(np.zeros(len(reference), np.float32)))
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="policylib-bench-rate-") as tmp:
        servers = _Servers({}, {}, {}, {})
        try:
            _start(servers, RATE_ROWS, store_dir, Path(tmp), reply_size)
            with contextlib.ExitStack() as stack:
                calls, _status = _clients(stack, servers, tuple(r for r in RATE_ROWS if r.kind != "serve"), obs)
                _act_calls(calls, servers, obs, stack)
                order = [r for r in ROW_LABELS if r in calls]
                calls = {r: calls[r] for r in order}
                _check_actions(calls, reference)
                for hz in rates:
                    load = os.getloadavg()[0]
                    logger.info("rate section: %g Hz (load %.2f)", hz, load)
                    out[f"{hz:g}"] = {"hz": hz, "load": load, "rows": paced(calls, hz, n, block, len(obs))}
        finally:
            servers.stop()
            warm_ups.update(_warm_ups(servers))
    return out


def rate_targets(passes: dict[str, Any]) -> dict[str, Any]:
    """The verdicts at :data:`TARGET_HZ` of the pass without the CPU latency request."""
    base = passes.get("default") or {}
    at, b2b = base.get(f"{TARGET_HZ:g}", {}).get("rows", {}), base.get("0", {}).get("rows", {})
    act, ws, act0 = at.get("act") or {}, at.get("websocket") or {}, b2b.get("act") or {}
    if not (act.get("n") and ws.get("n")):
        return {}
    t = {"act_p50": act["p50"], "websocket_p50": ws["p50"], "act_p99": act["p99"]}
    t["p50_vs_websocket_ok"] = act["p50"] <= ws["p50"]
    t["p99_ok"] = act["p99"] <= TARGET_P99_US
    if act0.get("n"):
        t["vs_back_to_back"] = act["p50"] / act0["p50"]
        t["vs_back_to_back_ok"] = t["vs_back_to_back"] <= TARGET_B2B_RATIO
    return t


def _rows(passes: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    header = ["path"]
    order = [p for p in PASS_LABELS if p in passes] + [p for p in passes if p not in PASS_LABELS]
    cols = [(p, k) for p in order for k in sorted(passes[p], key=lambda k: passes[p][k]["hz"])]
    for p, k in cols:
        hz = passes[p][k]["hz"]
        name = "back to back" if hz == 0 else f"{hz:g} Hz"
        header.append(f"{name}{PASS_LABELS.get(p, '')}, p50 / p99 (µs)")
    rows = []
    for r, label in ROW_LABELS.items():
        cells = []
        for p, k in cols:
            m = passes[p][k]["rows"].get(r)
            cells.append(f"{m['p50']:,.0f} / {m['p99']:,.0f}" if m and m.get("n") else "—")
        if any(c != "—" for c in cells):
            rows.append([label, *cells])
    rows.append(["1-minute load average at the rate's start", *[f"{passes[p][k]['load']:.2f}" for p, k in cols]])
    return header, rows


def _warm_lines(warm_ups: dict[str, Any]) -> list[str]:
    """What the warm rows' servers logged: acts served and warm-ups run, per pass."""
    parts = [
        f"{row} {w['warm_ups']:,} in {w['acts']:,} acts{PASS_LABELS.get(p, '')}"
        for p, rows in warm_ups.items()
        for row, w in rows.items()
    ]
    return [f"Warm-ups the warm rows' servers ran (their logs at shutdown): {'; '.join(parts)}.", ""] if parts else []


def markdown(r: dict[str, Any]) -> str:
    """The rate section of docs/benchmarks.md."""
    header, rows = _rows(r["passes"])
    t = r["targets"]
    s = r["settings"]
    lines = [
        f"Generated by `policylib bench serve --only rate` on {r['date']}: {r['machine']}. {r.get('note') or ''}".rstrip(),
        "",
        f"Each path is timed at each rate with think time ({s['n']:,} requests per path and rate, in interleaved "
        f"blocks of {s['block']}): a request is sent at its tick and timed from send to reply. One server "
        "subprocess per path, the same `Runtime` and task behind each; the levers are the shipped act with one "
        "change.",
        "",
        *md_table(header, rows, align="l" + "r" * (len(header) - 1)),
        "",
        *layout_markdown(r.get("layout") or {}),
        *think_markdown(r.get("think") or {}),
        *_warm_lines(r.get("warm_ups") or {}),
    ]
    if t:
        lines += [
            f"- At {TARGET_HZ:g} Hz: act p50 {t['act_p50']:,.0f} µs against the websocket peer's "
            f"{t['websocket_p50']:,.0f} µs; target <=: {met(t['p50_vs_websocket_ok'])}.",
            f"- At {TARGET_HZ:g} Hz: act p99 {t['act_p99']:,.0f} µs; target <= {TARGET_P99_US:,.0f} µs: {met(t['p99_ok'])}.",
        ]
        if "vs_back_to_back" in t:
            lines.append(
                f"- At {TARGET_HZ:g} Hz: act p50 is {t['vs_back_to_back']:.2f}x its own back-to-back p50; target <= "
                f"{TARGET_B2B_RATIO:g}x: {met(t['vs_back_to_back_ok'])}."
            )
    else:
        lines.append(f"- Targets at {TARGET_HZ:g} Hz: not measured in this run.")
    return "\n".join(lines)


def run_rate_bench(
    out_md: Path | None = BENCH_MD,
    *,
    n: int = 500,
    block: int = 50,
    rates: tuple[float, ...] = RATES,
    cpu_latency: bool = False,
    contention: bool = False,
    note: str | None = None,
    quick: bool = False,
) -> dict[str, Any]:
    """Run the rate section; write it into ``out_md`` (unless ``None``) and print its table.

    :param n: timed requests per path and rate.
    :param block: requests per interleaved block.
    :param rates: the rates, Hz (0: back to back).
    :param cpu_latency: repeat the run while holding a CPU latency request of 0 µs (needs write
        access to ``/dev/cpu_dma_latency``).
    :param contention: repeat the run beside :data:`CONTENTION_PROCS` CPU-bound processes.
    :param note: what else ran on the machine.
    :param quick: :data:`QUICK` settings (for tests).
    :raises ConfigError: ``cpu_latency`` without access to the device.
    :return: ``passes`` (``default``, ``cpu_latency``, ``contention``) of per-rate figures, ``layout``
        (:func:`~benchmarks.rate_layout.layout_figures`), ``think`` (:func:`~benchmarks.rate_layout.think_figures`),
        ``targets``, ``settings``.
    """
    from benchmarks.serve import _quiet, library_with_mem_tasks
    from policylib.serve.hostqos import cpu_latency_request
    from policylib.spec import OBS_DIM

    if quick:
        n, block, rates = QUICK["n"], QUICK["block"], QUICK["rates"]
    info = machine_info()
    obs = np.random.default_rng(0).normal(0.0, 1.0, (500, OBS_DIM)).astype(np.float32)
    passes: dict[str, Any] = {}
    warm: dict[str, Any] = {}
    with _quiet("policylib.serve.runtime", "adapters_store"), tempfile.TemporaryDirectory() as tmp:
        store_dir, _ = library_with_mem_tasks(Path(tmp) / "lib", 0)
        passes["default"] = _one_pass(store_dir, obs, tuple(rates), n, block, warm.setdefault("default", {}))
        if cpu_latency:
            with cpu_latency_request(0):
                passes["cpu_latency"] = _one_pass(
                    store_dir, obs, tuple(rates), n, block, warm.setdefault("cpu_latency", {})
                )
        if contention:
            cpus = sorted(os.sched_getaffinity(0))
            with CpuLoad([cpus[i % len(cpus)] for i in range(CONTENTION_PROCS)]):
                passes["contention"] = _one_pass(
                    store_dir, obs, tuple(rates), n, block, warm.setdefault("contention", {})
                )
        layout = layout_figures(store_dir, TASK, obs, n=min(n, 300))
        think = think_figures(store_dir, TASK, obs, n=min(n, 200))
    r = {
        "date": time.strftime("%Y-%m-%d"),
        "machine": machine_note(info),
        "note": note,
        "settings": {
            "n": n,
            "block": block,
            "rates": list(rates),
            "cpu_latency": cpu_latency,
            "contention": contention,
        },
        "passes": passes,
        "layout": layout,
        "think": think,
        "warm_ups": warm,
    }
    r["targets"] = rate_targets(passes)
    header, rows = _rows(passes)
    print_table("policylib bench serve --only rate", header, rows, align="l" + "r" * (len(header) - 1))
    if out_md is not None:
        from benchmarks.render import publish

        publish(Path(out_md), "serve-rate", r)
    return r
