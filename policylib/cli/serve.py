"""Service commands: ``policylib serve`` (the policy server) and ``policylib push`` (trainer push).

Registered by :mod:`policylib.cli.app`; the demo is :mod:`policylib.cli.demo`. ``serve``
seeds a store that holds no base (the default one or ``--store DIR``, created if missing)
from the shipped library, and says so in its log. ``push`` refuses a task that is not a
Meta-World v3 task and an adapter whose metadata names another task (``--force`` pushes it
anyway, with a warning).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import typer

from policylib.cli.common import (
    CONNECT_OPTION,
    DEFAULT_ROBOT,
    FORCE_OPTION,
    JSON_OPTION,
    ROBOT_OPTION,
    VERBOSE_OPTION,
    ZENOH_CONFIG_OPTION,
    ZENOH_MODE_OPTION,
    check_task,
    check_zenoh_options,
    client_config,
    denial_log,
    emit_json,
    fail,
    read_parsed,
    run,
    setup_logging,
    warn,
)
from policylib.cliopts import LOG_DENIALS_OPTION, LOG_FORMAT_OPTION, LOWLATENCY_OPTION
from policylib.serve.hostqos import MAX_POLL_US, SERVE_POLL_US

LISTEN_HELP = "Zenoh endpoint to listen on (repeatable). Default for a peer: tcp/127.0.0.1:7447."
STORE_HELP = (
    "Store directory (default: $POLICYLIB_STORE or the user data dir); one without a base is seeded "
    "from the shipped library."
)
log = logging.getLogger(__name__)
MERGE_HELP = (
    "Fold LoRA into private weights at select "
    "(the default: faster act; ~1.3 MB for the active policy and a few hundred µs per select)."
)
CPU_LATENCY_HELP = (
    "Hold a Linux CPU latency request (/dev/cpu_dma_latency) while serving: 0 keeps idle CPUs polling "
    "instead of sleeping (lowest latency, burns idle CPU; needs root or write access to the device)."
)
POLL_HELP = (
    "Busy-poll window of the act thread (µs): after an act that came within this long of the previous one, "
    "poll for the next instead of sleeping (lower latency; costs CPU only while acts come that fast; "
    "backs off while the CPU is contended). "
    f"0: always sleep. Default: {SERVE_POLL_US:g}, or 0 when the server may use one CPU only (--cpus, or a "
    "container CPU quota under 2) or a CPU latency request of 0 µs is in force (where polling is slower)."
)
TRUST_HELP = (
    "Trust adapters signed by this public key (NAME.pub), or by every *.pub in this directory (repeatable). "
    "With any, a select or push of an adapter without a valid signature by one of them is refused "
    "(untrusted_adapter). Default: no trust policy (a warning says adapters are not verified)."
)
SERVE_ROBOT_HELP = (
    "Robot id: the <robot> chunk of the key expressions policylib/<robot>/... Repeatable: one process "
    f"serves every robot given, the base in memory once, each with its own task and state. Default: {DEFAULT_ROBOT}."
)
ROBOTS_FILE_HELP = "Also serve the robot ids of this file: a YAML list, or one id per line."
WARM_HELP = (
    "Warm the act path this many µs before the robot's next act is due (its period learned from the acts; "
    "never while it is irregular), so the act after a think time finds its caches warm. 0: off. One robot only."
)
BATCH_HELP = (
    "One act thread answers every robot's acts, and the acts that arrive together are computed in one batched "
    "pass; --no-batch: an act thread per robot. Default: batched with several robots, not with one."
)
REGISTRY_HELP = (
    "Resolve a select through the registry this server's session reaches (`policylib registry serve`): "
    "a task the robot lacks, or holds at an older adapter than the registry's ref, is fetched, verified "
    "(as add-adapter, and --trust) and stored before the swap. Without a reachable registry, tasks held "
    "locally serve and the select reply says so."
)
INSECURE_HELP = (
    "Serve even when reachable from the network without mutual TLS (a warning at every start). "
    "Without it, listening beyond loopback needs TLS: see `policylib secure init`."
)

_METRICS_PORT: Any = typer.Option(
    None,
    "--metrics-port",
    min=0,
    max=65535,
    help="Serve Prometheus metrics on http://0.0.0.0:PORT/metrics (act latency, requests and errors, "
    "adapter cache, active task; per robot).",
)


def serve_cmd(
    robot: list[str] | None = typer.Option(None, "--robot", "-r", help=SERVE_ROBOT_HELP),
    robots_file: Path | None = typer.Option(None, "--robots", help=ROBOTS_FILE_HELP),
    store: Path | None = typer.Option(None, help=STORE_HELP),
    task: str | None = typer.Option(
        None,
        help="Task to select at start when no saved state restores one "
        "(the last active task is restored after a restart).",
    ),
    base: str | None = typer.Option(
        None, help="Base digest (or unambiguous prefix) to serve (default: the only base in the store)."
    ),
    listen: list[str] | None = typer.Option(None, "--listen", "-l", help=LISTEN_HELP),
    connect: list[str] | None = CONNECT_OPTION,
    mode: str | None = ZENOH_MODE_OPTION,
    zenoh_config: Path | None = ZENOH_CONFIG_OPTION,
    cache_mb: float = typer.Option(256.0, help="Adapter cache budget in MiB (the active adapter is never evicted)."),
    merge: bool = typer.Option(True, "--merge/--no-merge", help=MERGE_HELP),
    cpu_latency_us: int | None = typer.Option(None, "--cpu-latency-us", help=CPU_LATENCY_HELP),
    cpus: str | None = typer.Option(
        None,
        "--cpus",
        help="Pin the server to these CPUs (taskset -c syntax, e.g. 1 or 2-3), away from the controller.",
    ),
    poll_us: float | None = typer.Option(None, "--poll-us", min=0.0, max=MAX_POLL_US, help=POLL_HELP),
    trust: list[Path] | None = typer.Option(None, "--trust", help=TRUST_HELP),
    insecure: bool = typer.Option(False, "--insecure", help=INSECURE_HELP),
    lowlatency: bool = LOWLATENCY_OPTION,
    metrics_port: int | None = _METRICS_PORT,
    log_format: str | None = LOG_FORMAT_OPTION,
    batch: bool | None = typer.Option(None, "--batch/--no-batch", help=BATCH_HELP),
    warm_ahead_us: float = typer.Option(0.0, "--warm-ahead-us", min=0.0, max=MAX_POLL_US, help=WARM_HELP),
    registry: bool = typer.Option(False, "--registry", help=REGISTRY_HELP),
    fetch_deadline: float = typer.Option(
        30.0, "--fetch-deadline", min=0.1, help="Seconds one registry fetch may take."
    ),
    log_denials: bool = LOG_DENIALS_OPTION,
    verbose: bool = VERBOSE_OPTION,
) -> None:
    """Serve the policy library over Zenoh to one robot or several (one process) until SIGTERM/SIGINT."""
    from policylib.serve.process import read_robots_file, serve
    from policylib.serve.server import check_robots

    setup_logging(verbose, fmt=log_format)
    robots = [*(robot or ()), *(run(read_robots_file, robots_file) if robots_file else ())] or [DEFAULT_ROBOT]
    run(check_robots, robots)
    check_zenoh_options(mode, zenoh_config, mode_flag="--mode")
    if mode == "client" and not connect and zenoh_config is None:
        fail("--mode client needs --connect ENDPOINT (a zenoh router) or --zenoh-config")
    if cpus is not None:  # validate before the store is opened or seeded
        from policylib.serve.hostqos import parse_cpu_list

        run(parse_cpu_list, cpus)
    st = run(serving_store, store)
    with denial_log(log_denials):
        code = run(
            serve,
            st,
            robots=robots,
            task=task,
            base=run(_base_digest, st, base),
            listen=listen or None,
            connect=connect or None,
            mode=mode,
            zenoh_config=zenoh_config,
            cache_bytes=int(cache_mb * 2**20),
            merge=merge,
            cpu_latency_us=cpu_latency_us,
            cpus=cpus,
            poll_us=poll_us,
            trust=trust or (),
            insecure=insecure,
            lowlatency=lowlatency,
            metrics_port=metrics_port,
            batch=batch,
            fetch_deadline=fetch_deadline if registry else None,
            warm_ahead_us=warm_ahead_us,
        )
    raise typer.Exit(code)


def serving_store(store: Path | None) -> Any:
    """The store ``serve`` serves: ``store`` (default: the user's store), created if missing and,
    while it holds no base, seeded from the shipped library (logged).

    :param store: the ``--store`` value.
    :raises AdapterError: the shipped library is unreadable.
    :return: the :class:`adapters_store.Store`.
    """
    from adapters_store import Store
    from policylib.library import LIBRARY_DIR, listing_path
    from policylib.library.seed import seed_store

    st = Store(store)
    if not st.list_objects(kind="base"):
        if listing_path(LIBRARY_DIR).is_file():
            n = seed_store(st, LIBRARY_DIR)
            log.info("the store %s held no base: seeded it from the shipped library (%d tasks)", st.root, n)
        else:
            log.warning("the store %s holds no base and there is no shipped library to seed it from", st.root)
    return st


def _base_digest(st: Any, base: str | None) -> str | None:
    """``--base`` as a full digest: ``sha256:<hex>`` or bare hex digits, whole or an unambiguous prefix."""
    if base is None:
        return None
    b = base.strip().lower()
    return str(st.resolve(b if b.startswith("sha256:") else "sha256:" + b))


def push_cmd(
    file: Path = typer.Argument(
        ..., help="Adapter file (safetensors), e.g. runs/lora8/<task>-s0/adapter.actor.safetensors."
    ),
    task: str = typer.Option(
        ..., "--task", "-t", help="Meta-World v3 task the robot stores the adapter under (another name needs --force)."
    ),
    robot: str = ROBOT_OPTION,
    connect: list[str] | None = CONNECT_OPTION,
    mode: str | None = ZENOH_MODE_OPTION,
    zenoh_config: Path | None = ZENOH_CONFIG_OPTION,
    timeout: float = typer.Option(60.0, help="Seconds to wait for the robot's acknowledgement."),
    sign_key: Path | None = typer.Option(
        None, "--sign-key", help="Sign the adapter for --task with this private key (NAME.key) and send the signature."
    ),
    signature: Path | None = typer.Option(
        None, "--signature", help="Send this detached signature (from `policylib sign`) with the adapter."
    ),
    force: bool = FORCE_OPTION,
    json: bool = JSON_OPTION,
) -> None:
    """Push an adapter to a running robot (policylib/<robot>/adapters/add); print the acknowledged digest.

    A robot with a trust policy (``serve --trust``) accepts only a signed adapter: give
    ``--sign-key`` or ``--signature``. A push has no ``--lowlatency``: zenoh's low-latency
    transport does not fragment, and a bundle is larger than its message limit; a
    ``serve --lowlatency`` robot accepts a push over zenoh's default transport.
    """
    from policylib.serve.client import push_adapter

    if sign_key is not None and signature is not None:
        fail("give --sign-key or --signature, not both")
    conf = client_config(connect, mode, zenoh_config, mode_flag="--mode")
    adapter, document = checked_adapter(file, task, force, sign_key, signature)
    ack = run(push_adapter, adapter, task, robot, conf, timeout=timeout, signature=document, reply=True)
    if json:
        emit_json({"task": task, "robot": robot, "digest": ack.adapter, "previous": ack.previous})
        return
    typer.echo(ack.adapter)
    typer.echo(f"task {task} on robot {robot}:{replaced(ack)}", err=True)


def replaced(ack: Any) -> str:
    """What a push replaced, for the line after it: the task's previous adapter, or that it is new."""
    if ack.previous is None:
        return " a new task"
    if ack.previous == ack.adapter:
        return " unchanged (already this adapter)"
    return f" replaced {ack.previous}"


def checked_adapter(
    file: Path, task: str, force: bool, sign_key: Path | None, signature: Path | None
) -> tuple[Any, bytes | None]:
    """What ``push`` and ``publish`` send: the adapter file, read and parsed once and checked against
    ``task``, and its signature document (made with ``sign_key``, or read from ``signature``;
    ``None`` without either).

    Exits with the error line on a task or adapter that does not fit (``--force`` lets it pass).
    """
    from policylib.cli.trust import read_signature
    from policylib.files.checks import adapter_family, check_adapter_task, sign_adapter_file

    adapter = run(read_parsed, file)
    run(check_task, task, force=force, forceable=True, family=adapter_family(adapter))
    warn(run(check_adapter_task, adapter, task, force=force))
    if sign_key is not None:
        return adapter, run(sign_adapter_file, adapter, sign_key, task=task)[0]
    return adapter, run(read_signature, signature) if signature is not None else None
