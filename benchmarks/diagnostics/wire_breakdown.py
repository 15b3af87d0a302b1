#!/usr/bin/env python3
"""Where does an act round trip over Zenoh spend its time? A diagnostic, not a benchmark row.

For each variant, a server subprocess answers ``exp/breakdown`` queries and records, per
query, when its Python thread got the query (t1) and when the reply was handed to Zenoh
(t2); the client records when it sent (t0) and when its Python thread had the reply (t3).
``time.perf_counter`` is CLOCK_MONOTONIC on Linux, shared by all processes, so the round
trip splits into: request path (t1 - t0), server (t2 - t1), reply path (t3 - t2).

Variants (same request and reply sizes as ``act``):
- ``echo``: reply at once (the floor of ``policylib bench serve``);
- ``act``: decode + ``Runtime.act`` + encode, as the policy server's act loop;
- ``... poll``: the same, with the act thread's busy-polling (``QueryPoller``, the
  ``policylib serve`` default window);
- ``echo+spinN``: reply after busy-waiting N µs (server work without the act's memory traffic).

Usage: ``python -m benchmarks.diagnostics.wire_breakdown [--n 3000] [--cpu-latency-us 0] [--client-spin-us 2000]``; prints medians (µs), the
round trip's p99, and each segment's median over the slowest 1% of round trips.
Run it on an idle machine.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from policylib.spec import ACT_DIM, OBS_DIM

KEY = "exp/breakdown"


def server(mode: str, listen: str, store_dir: str, out: str, spin_us: float, poll_us: float) -> None:
    import zenoh

    from policylib.serve import protocol
    from policylib.serve.server import QueryPoller
    from policylib.serve.zconfig import build_config

    rt = None
    if mode == "act":
        from adapters_store import Store
        from policylib.serve.runtime import Runtime, find_base

        store = Store(store_dir)
        rt = Runtime(store, find_base(store))
        rt.select("reach-v3")
        rt.settle()
        np.seterr(invalid="ignore")
    reply = protocol.ActReplyEncoder("reach-v3", "sha256:" + "0" * 64)(np.zeros(ACT_DIM, np.float32))
    t1s: list[float] = []
    t2s: list[float] = []
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with zenoh.open(build_config("peer", listen=[listen])) as session:
        q = session.declare_queryable(KEY, zenoh.handlers.FifoChannel(256))
        key = zenoh.KeyExpr(KEY)
        poller = QueryPoller(q, poll_us)

        def loop() -> None:
            clock, encode = time.perf_counter, None
            while True:
                try:
                    query = poller.next()
                except zenoh.ZError:
                    return
                t1 = clock()
                with query:
                    data = query.payload.to_bytes()
                    if rt is not None:
                        obs, seq, task = protocol.decode_act(data)
                        r = rt.act(obs, task)
                        if encode is None:
                            encode = protocol.ActReplyEncoder(r.task, r.digest)
                        query.reply(key, encode(r.action, seq))
                    else:
                        end = t1 + spin_us * 1e-6
                        while clock() < end:
                            pass
                        query.reply(key, reply)
                    t2 = clock()
                poller.answered()
                t1s.append(t1)
                t2s.append(t2)

        threading.Thread(target=loop, daemon=True).start()
        while not stop.wait(0.2):
            pass
    Path(out).write_text(json.dumps({"t1": t1s, "t2": t2s}))


def client(n: int, reps: int, spins: list[float], client_spin_us: float = 0.0) -> None:
    import zenoh

    from policylib.library.placeholder import build_placeholder_library
    from policylib.serve import protocol
    from policylib.serve.hostqos import SERVE_POLL_US, poll_recv
    from policylib.serve.zconfig import build_config, free_port, tcp_endpoint

    obs = np.random.default_rng(0).normal(0, 1, (1000, OBS_DIM)).astype(np.float32)
    tmp = tempfile.mkdtemp(prefix="policylib-breakdown-")
    build_placeholder_library(Path(tmp) / "lib", ("reach-v3", "push-v3"))
    store_dir = Path(tmp) / "lib" / "store"
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONWARNINGS="ignore")

    variants = [
        ("echo", 0.0, 0.0),
        ("echo", 0.0, SERVE_POLL_US),
        ("act", 0.0, SERVE_POLL_US),
        ("act", 0.0, 0.0),
        *[("echo", s, 0.0) for s in spins],
    ]
    print(
        "| variant | round trip | request path | server | reply path | RTT p99 | slowest 1%: request / server / "
        "reply |\n|---|---:|---:|---:|---:|---:|---:|"
    )
    for rep in range(reps):
        for mode, spin, poll in variants:
            ep, out = tcp_endpoint(free_port()), f"{tmp}/srv.json"
            srv = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "benchmarks.diagnostics.wire_breakdown",
                    "server",
                    mode,
                    ep,
                    str(store_dir),
                    out,
                    str(spin),
                    str(poll),
                ],
                env=env,
                stderr=subprocess.DEVNULL,
            )
            t0s, t3s = [], []
            with zenoh.open(build_config("peer", connect=[ep])) as session:
                querier = session.declare_querier(KEY, timeout=5.0)
                for _ in range(300):  # wait for the server
                    try:
                        if querier.get(payload=protocol.encode_act(obs[0])).recv().ok is not None:
                            break
                    except Exception:
                        time.sleep(0.1)
                clock = time.perf_counter
                cspin = client_spin_us * 1e-6
                for i in range(n + 300):
                    payload = protocol.encode_act(obs[i % 1000])
                    t0 = clock()
                    poll_recv(querier.get(payload=payload), cspin).ok.payload.to_bytes()
                    t3 = clock()
                    if i >= 300:  # after a warm-up
                        t0s.append(t0)
                        t3s.append(t3)
            srv.send_signal(signal.SIGTERM)
            srv.wait(timeout=30)
            d = json.loads(Path(out).read_text())
            t1, t2 = np.asarray(d["t1"][-n:]), np.asarray(d["t2"][-n:])
            t0, t3 = np.asarray(t0s), np.asarray(t3s)
            med = lambda a: float(np.median(a) * 1e6)  # noqa: E731
            name = (mode if not spin else f"echo + {spin:g} µs busy-wait") + (f" (poll {poll:g} µs)" if poll else "")
            rtt = t3 - t0
            slow = rtt >= np.percentile(rtt, 99)  # where the tail comes from: each segment's median there
            print(
                f"| {name} (run {rep + 1}) | {med(rtt):.0f} | {med(t1 - t0):.0f} | {med(t2 - t1):.0f} | "
                f"{med(t3 - t2):.0f} | {np.percentile(rtt, 99) * 1e6:.0f} | {med((t1 - t0)[slow]):.0f} / "
                f"{med((t2 - t1)[slow]):.0f} / {med((t3 - t2)[slow]):.0f} |",
                flush=True,
            )


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "server":
        server(sys.argv[2], sys.argv[3], sys.argv[4], sys.argv[5], float(sys.argv[6]), float(sys.argv[7]))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=3000, help="queries per variant and run")
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--spin", type=float, action="append", default=None, help="busy-wait variants (µs)")
    ap.add_argument("--cpu-latency-us", type=int, default=None, help="hold a CPU latency request meanwhile")
    ap.add_argument(
        "--client-spin-us",
        type=float,
        default=0.0,
        help="the client polls for each reply (try_recv + sched_yield) for up to this long, then sleeps",
    )
    args = ap.parse_args()
    spins = args.spin if args.spin is not None else [60.0, 120.0]
    if args.cpu_latency_us is None:
        client(args.n, args.reps, spins, args.client_spin_us)
    else:
        from policylib.serve.hostqos import cpu_latency_request

        with cpu_latency_request(args.cpu_latency_us):
            client(args.n, args.reps, spins, args.client_spin_us)
    return 0


if __name__ == "__main__":
    sys.exit(main())
