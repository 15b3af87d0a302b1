"""The subprocess roles of ``policylib bench serve``: the echo server (the floor), the memory probes,
and ``policylib serve`` with a GIL switch interval of its own.

Each role runs in its own process, started by the benchmark as
``python -m benchmarks.serve_roles echo ...``, ``... mem ...`` or ``... serve ...``; the
echo and the probes print their result as one JSON line on stdout.
"""

from __future__ import annotations

import argparse
import gc
import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from policylib.errors import ConfigError
from policylib.stats import percentiles

#: Key expression prefix of the echo servers.
ECHO_KEY = "benchmarks/echo"
#: Server-side times reported by an echo server: the last this many queries.
ECHO_TIMES_KEPT = 4096


def echo_server(
    listen: str, reply_size: int, cpus: str | None = None, poll_us: str = "0", key_expr: str = ECHO_KEY
) -> None:
    """The floor: a queryable answering every query with ``reply_size`` bytes, same threading as ``act``.

    Runs until SIGTERM, then prints ``{"times": <percentiles in µs>, "poll_us": <window>}``.

    :param listen: the Zenoh endpoint to listen on.
    :param reply_size: bytes of every reply.
    :param cpus: pin the process to these CPUs first, as ``policylib serve --cpus`` does.
    :param poll_us: a busy-poll window as the policy server's
        (:class:`~policylib.serve.server.QueryPoller`), in µs or ``auto`` (chosen as
        ``policylib serve`` chooses it); ``0`` is the raw zenoh-python echo.
    :param key_expr: the key expression to answer on.
    """
    import zenoh

    from policylib.serve.hostqos import auto_poll_us, check_poll_us, pin_cpus
    from policylib.serve.server import QueryPoller
    from policylib.serve.zconfig import build_config, open_session

    if cpus is not None:  # before the session, so its threads inherit the affinity
        pin_cpus(cpus)
    window = auto_poll_us()[0] if poll_us == "auto" else check_poll_us(poll_us)
    reply = b"\x00" * reply_size
    times: list[float] = []  # server-side time per query, as the policy server's status `act_us`
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with open_session(build_config("peer", listen=[listen])) as session:
        q = session.declare_queryable(key_expr, zenoh.handlers.FifoChannel(256))
        key = zenoh.KeyExpr(key_expr)
        poller = QueryPoller(q, window)

        def loop() -> None:
            while True:
                try:
                    query = poller.next()
                except zenoh.ZError:
                    return
                t0 = time.perf_counter()
                with query:
                    payload = query.payload
                    if payload is not None:
                        payload.to_bytes()
                    query.reply(key, reply)
                times.append(time.perf_counter() - t0)
                poller.answered()

        threading.Thread(target=loop, daemon=True).start()
        while not stop.wait(0.25):
            pass
    last = times[-ECHO_TIMES_KEPT:]
    print(json.dumps({"times": percentiles(last, 1e6) if last else {}, "poll_us": window}), flush=True)


def _rss() -> int:
    import psutil

    gc.collect()
    return psutil.Process().memory_info().rss


def mem_adapters(store_dir: Path, count: int) -> dict[str, Any]:
    """RSS of a runtime holding ``count`` cached adapters ``mem-*`` (plus the frozen base).

    :raises ConfigError: if the store has fewer than ``count`` ``mem-*`` tasks.
    """
    from adapters_store import Store
    from policylib.serve.runtime import Runtime, find_base

    store = Store(store_dir)
    rt = Runtime(store, find_base(store), cache_bytes=1 << 40)
    tasks = sorted(t for t in store.refs() if t.startswith("mem-"))[:count]
    if len(tasks) < count:
        raise ConfigError(f"only {len(tasks)} mem-* tasks in {store_dir}")
    before = _rss()
    for t in tasks:
        rt.fleet.preload(t)
    after = _rss()
    return {
        "count": count,
        "rss_before": before,
        "rss_after": after,
        "tensor_bytes": rt.fleet.cache_nbytes(),
        "base_actor_bytes": rt.fleet.base_nbytes,
    }


def mem_sb3(store_dir: Path, count: int) -> dict[str, Any]:
    """RSS of ``count`` full SB3 ``ActorCriticPolicy`` objects (one per task, LoRA merged)."""
    import torch

    from adapters_store import Store
    from policylib.files.artifacts import build_policy, load_adapter, load_base
    from policylib.serve.runtime import find_base

    torch.set_num_threads(1)
    store = Store(store_dir)
    base = load_base(store.get(find_base(store)))
    adapter = load_adapter(store.get(store.resolve(sorted(store.refs())[0])), base)
    build_policy(base, adapter)  # warm up torch's allocator and lazy imports
    before = _rss()
    keep = [build_policy(base, adapter) for _ in range(count)]
    after = _rss()
    params = sum(p.numel() * p.element_size() for p in keep[0].parameters()) if keep else 0
    return {"count": count, "rss_before": before, "rss_after": after, "tensor_bytes": params * count}


def policy_server(
    store_dir: Path,
    robot: str,
    task: str,
    listen: str,
    switch_interval_s: float | None,
    poll_us: float | None = None,
    zenoh_config: Path | None = None,
    spin_backoff: bool = True,
) -> int:
    """``policylib serve`` with the interpreter's switch interval changed before anything runs, or
    the act thread's spin without its back-off.

    :param store_dir: the store.
    :param robot: the robot id.
    :param task: the task to serve.
    :param listen: the Zenoh endpoint to listen on.
    :param switch_interval_s: the interpreter's thread switch interval (``None``: Python's default, 5 ms).
    :param poll_us: the act thread's poll window (``None``: chosen as ``policylib serve`` chooses it).
    :param zenoh_config: a zenoh configuration file.
    :param spin_backoff: ``serve(spin_backoff=...)`` (``False``: the act thread spins its whole window
        even while the CPU is contended).
    :return: the exit code of :func:`policylib.serve.process.serve`.
    """
    from policylib.serve.process import serve

    if switch_interval_s is not None:
        sys.setswitchinterval(switch_interval_s)
    return serve(
        store_dir,
        robot=robot,
        task=task,
        listen=[listen],
        poll_us=poll_us,
        spin_backoff=spin_backoff,
        zenoh_config=zenoh_config,
    )


def main(argv: list[str] | None = None) -> None:
    """``python -m benchmarks.serve_roles echo|mem|serve ...`` (started by the benchmark)."""
    p = argparse.ArgumentParser(prog="python -m benchmarks.serve_roles", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("echo", help="the raw echo server")
    e.add_argument("--listen", required=True)
    e.add_argument("--reply-size", type=int, required=True)
    e.add_argument("--cpus", default=None)
    e.add_argument("--poll-us", default="0", help="µs, or auto")
    e.add_argument("--key", default=ECHO_KEY)
    m = sub.add_parser("mem", help="one memory probe")
    m.add_argument("--store", type=Path, required=True)
    m.add_argument("--what", choices=["adapters", "sb3"], required=True)
    m.add_argument("--count", type=int, required=True)
    s = sub.add_parser("serve", help="policylib serve with its own GIL switch interval or spin")
    s.add_argument("--switch-interval", type=float, default=None, help="seconds")
    s.add_argument("--no-spin-backoff", action="store_true", help="spin without the back-off under contention")
    s.add_argument("--store", type=Path, required=True)
    s.add_argument("--robot", required=True)
    s.add_argument("--task", required=True)
    s.add_argument("--listen", required=True)
    s.add_argument("--poll-us", type=float, default=None)
    s.add_argument("--zenoh-config", type=Path, default=None)
    args = p.parse_args(argv)
    if args.cmd == "echo":
        echo_server(args.listen, args.reply_size, args.cpus, args.poll_us, args.key)
    elif args.cmd == "serve":
        a = args
        backoff = not a.no_spin_backoff
        sys.exit(
            policy_server(a.store, a.robot, a.task, a.listen, a.switch_interval, a.poll_us, a.zenoh_config, backoff)
        )
    else:
        fn = mem_adapters if args.what == "adapters" else mem_sb3
        print(json.dumps(fn(args.store, args.count)), flush=True)


if __name__ == "__main__":
    main()
