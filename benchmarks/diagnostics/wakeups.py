#!/usr/bin/env python3
"""How many thread wake-ups does one round trip cost, per path? A diagnostic, not a benchmark row.

Starts the servers of some rows of ``policylib bench serve``'s load section (the raw zenoh
echo, the websocket echo, the shipped act, the act over the low-latency transport, the
websocket act), drives each with ``--n`` round trips from this process, and reads every
thread's context-switch counts (``/proc/<pid>/task/<tid>/status``) of the server process and
of this client process before and after. A voluntary switch is a thread going to sleep to
wait (each is later one wake-up); involuntary ones are preemptions. Counts are per round
trip, by thread name; threads under 0.05 switches per round trip are left out.

Usage: ``python -m benchmarks.diagnostics.wakeups [--n 3000] [--zenoh-runtime RON]``. The counts do not depend on timing, so the
machine need not be idle.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np

from benchmarks import serve_load as sl
from benchmarks.serve import library_with_mem_tasks
from policylib.serve import protocol
from policylib.spec import ACT_DIM, OBS_DIM

ROWS = ("echo", "websocket_echo", "act", "act_lowlatency", "websocket")


def switches(pid: int) -> dict[str, list[int]]:
    """Voluntary and involuntary context switches by thread name (threads of one name summed)."""
    out: dict[str, list[int]] = defaultdict(lambda: [0, 0])
    for tid in os.listdir(f"/proc/{pid}/task"):
        with contextlib.suppress(OSError):
            name = Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
            for line in Path(f"/proc/{pid}/task/{tid}/status").read_text().splitlines():
                if line.startswith("voluntary_ctxt_switches"):
                    out[name][0] += int(line.split()[1])
                elif line.startswith("nonvoluntary_ctxt_switches"):
                    out[name][1] += int(line.split()[1])
    return out


def per_call(before: dict, after: dict, n: int) -> dict[str, tuple[float, float]]:
    res = {}
    for name, (v, i) in after.items():
        v0, i0 = before.get(name, (0, 0))
        dv, di = (v - v0) / n, (i - i0) / n
        if dv >= 0.05 or di >= 0.05:
            res[name] = (dv, di)
    return res


def show(side: str, counts: dict[str, tuple[float, float]]) -> None:
    total = sum(v for v, _ in counts.values())
    print(f"  {side}: {total:.2f} voluntary switches per round trip")
    for name, (v, i) in sorted(counts.items(), key=lambda kv: -kv[1][0]):
        print(f"    {name:24s} voluntary {v:5.2f}  involuntary {i:5.2f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=3000)
    p.add_argument("--zenoh-runtime", default=None, help="ZENOH_RUNTIME of the servers and of this client")
    args = p.parse_args()
    rows = tuple(r for r in sl.LOAD_ROWS if r.name in ROWS)
    if args.zenoh_runtime:
        os.environ["ZENOH_RUNTIME"] = args.zenoh_runtime  # before the first session: read once per process
        rows = tuple(dataclasses.replace(r, zenoh_runtime=args.zenoh_runtime) for r in rows)
    obs = np.random.default_rng(0).normal(0.0, 1.0, (100, OBS_DIM)).astype(np.float32)
    reply_size = len(protocol.ActReplyEncoder(sl.TASK, "sha256:" + "0" * 64)(np.zeros(ACT_DIM, np.float32)))
    with tempfile.TemporaryDirectory(prefix="policylib-wakeups-") as tmp:
        store_dir, _ = library_with_mem_tasks(Path(tmp) / "lib", 0)
        servers = sl._Servers({}, {}, {}, {})
        try:
            sl._start(servers, rows, store_dir, Path(tmp), reply_size)
            with contextlib.ExitStack() as stack:
                calls, _status = sl._clients(stack, servers, rows, obs)
                for row in ROWS:
                    call, server_pid = calls[row], servers.procs[row].pid
                    for i in range(300):  # warm
                        call(i % len(obs))
                    s0, c0 = switches(server_pid), switches(os.getpid())
                    for i in range(args.n):
                        call(i % len(obs))
                    s1, c1 = switches(server_pid), switches(os.getpid())
                    print(f"{row} ({args.n} round trips)")
                    show("server", per_call(s0, s1, args.n))
                    show("client", per_call(c0, c1, args.n))
        finally:
            servers.stop()


if __name__ == "__main__":
    main()
