"""The serving process, ``policylib serve``: host set-up, the default store, signals.

:func:`serve` prepares the host (CPU pinning, a CPU latency request, the act thread's
poll window: :mod:`policylib.serve.hostqos`), opens the default store when none is given
(seeded from the shipped library on a fresh robot), loads the trust policy (``--trust``),
refuses a session reachable from the network without TLS (protected mode,
:mod:`policylib.serve.protection`), then runs one
:class:`~policylib.serve.server.PolicyServer` (one robot or several: ``--robot`` repeated, or
``--robots FILE`` read by :func:`read_robots_file`) until SIGTERM or SIGINT.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from policylib.errors import ConfigError
from policylib.serve import zconfig
from policylib.serve.hostqos import auto_poll_us, check_poll_us, cpu_latency_request, parse_cpu_list, pin_cpus
from policylib.serve.protection import check_protected
from policylib.serve.server import PolicyServer, check_robots
from policylib.trust import TrustSet

logger = logging.getLogger(__name__)

#: Largest ``--robots`` file read.
MAX_ROBOTS_FILE = 1 << 20


def _default_store():
    """The default store; on a fresh robot (no base yet) seeded from the shipped library, if any."""
    from adapters_store import Store
    from policylib.library import LIBRARY_DIR, listing_path
    from policylib.library.seed import seed_store

    store = Store()
    if not store.list_objects(kind="base") and listing_path(LIBRARY_DIR).is_file():
        n = seed_store(store, LIBRARY_DIR)
        logger.info("seeded the default store %s from the shipped library (%d tasks)", store.root, n)
    return store


def serve(
    store: Path | str | None = None,
    *,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    mode: str | None = None,
    zenoh_config: Path | str | None = None,
    multicast: bool = False,
    cpu_latency_us: int | None = None,
    cpus: str | None = None,
    poll_us: float | None = None,
    trust: Sequence[Path | str] = (),
    insecure: bool = False,
    lowlatency: bool = False,
    metrics_port: int | None = None,
    fetch_deadline: float | None = None,
    **server_options: Any,
) -> int:
    """Serve until SIGTERM/SIGINT; return the exit code (0 after a clean shutdown).

    With no ``listen``/``connect``/``zenoh_config`` this is the embedded default: a peer listening on
    ``tcp/127.0.0.1:7447``, multicast scouting off. With no ``store``, the default store is used,
    seeded from the shipped library on a fresh robot. ``server_options`` (``robot``, ``robots``,
    ``task``, ``base``, ``cache_bytes``, ``merge``, ``spin_backoff``, ``batch``, ``warm_ahead_us``)
    go to :class:`PolicyServer`; ``listen``, ``connect``, ``mode``, ``multicast`` and ``lowlatency``
    are those of :func:`policylib.serve.zconfig.server_config`; and:

    :param cpu_latency_us: hold a Linux CPU latency request of this many µs while serving
        (``0``: idle CPUs poll instead of sleeping; see :mod:`policylib.serve.hostqos`).
    :param cpus: pin the process to these CPUs (``taskset -c`` syntax) before the session opens.
    :param poll_us: busy-poll window of the act thread (:class:`PolicyServer`); ``None``: :func:`.auto_poll_us`.
    :param trust: public key files (``NAME.pub``) and directories of them: with any, only adapters signed
        by one of these keys are selected or added. Without, a warning says that adapters are not verified.
    :param insecure: serve even if reachable from the network without TLS (a warning); else refused (:func:`.check_protected`).
    :param lowlatency: zenoh's low-latency unicast transport, QoS off (:data:`.zconfig.LOWLATENCY`); clients too.
    :param metrics_port: serve Prometheus metrics on this TCP port (:mod:`policylib.serve.metrics`).
    :raises policylib.errors.ConfigError: the request cannot be made, or the CPUs are not available.
    :raises policylib.errors.ConfigError: ``poll_us`` out of range, an unreadable trust key, or an unprotected session without ``insecure``.
    """
    if cpus is not None:  # a bad list is a start error before anything else happens
        parse_cpu_list(cpus)
    if poll_us is not None:
        check_poll_us(poll_us)
    conf = zconfig.server_config(
        listen=listen, connect=connect, mode=mode, config_file=zenoh_config, multicast=multicast, lowlatency=lowlatency
    )
    check_protected(conf, insecure=insecure)  # before anything else: an exposed server never starts
    if zconfig.is_lowlatency(conf):
        logger.info("zenoh low-latency unicast transport, QoS off: clients need it too (--lowlatency)")
    trust_set = _trust_set(trust)
    with contextlib.ExitStack() as stack:
        if cpus is not None:
            pin_cpus(cpus)
        if cpu_latency_us is not None:  # first: a request that cannot be made is a start error
            stack.enter_context(cpu_latency_request(cpu_latency_us))
        if poll_us is None:
            poll_us, why = auto_poll_us(cpu_latency_us)
            logger.info("act thread poll window %g µs (%s; --poll-us sets it)", poll_us, why)
        server = PolicyServer(
            _default_store() if store is None else store,
            config=conf,
            poll_us=poll_us,
            trust=trust_set,
            registry=fetch_deadline is not None,
            fetch_deadline=fetch_deadline,
            **server_options,
        )
        _start_metrics(server, metrics_port, stack)
        return run_until_signal(server)


def _start_metrics(server: PolicyServer, port: int | None, stack: contextlib.ExitStack) -> None:
    """Serve ``server``'s Prometheus metrics on ``port`` (none for ``None``) until ``stack`` closes."""
    if port is None:
        return
    from policylib.serve.metrics import ServerMetrics

    server.metrics = ServerMetrics(server, port).start()
    for svc in server.services():
        svc.metrics = server.metrics
    stack.callback(server.metrics.close)


def read_robots_file(path: Path | str) -> list[str]:
    """The robot ids of a ``--robots`` file: a YAML list (``[r1, r2]`` or ``- r1`` lines), or one id
    per line (blank lines and ``#`` comments ignored).

    :param path: the file.
    :raises ConfigError: unreadable, not a list of ids, an invalid id, or one given twice.
    :return: the ids, in file order.
    """
    import yaml

    from policylib.trust.keys import read_bounded

    try:
        text = read_bounded(path, MAX_ROBOTS_FILE, "robots file").decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"cannot read the robots file {path}: {e}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError:
        data = None
    if not isinstance(data, list):  # one id per line (a single id also parses as a YAML scalar)
        data = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
        data = [ln for ln in data if ln]
    data = [str(r) if isinstance(r, int) and not isinstance(r, bool) else r for r in data]
    if not all(isinstance(r, str) for r in data):
        raise ConfigError(f"the robots file {path} must list robot ids (strings), got {data!r}")
    try:
        return check_robots(data)
    except ConfigError as e:
        raise ConfigError(f"the robots file {path}: {e}") from None


def _trust_set(paths: Sequence[Path | str]) -> TrustSet:
    """The trust policy of ``--trust`` (logs a warning when there is none, or when it trusts the DEMO key)."""
    from policylib.library.signing import DEMO_PUBLIC_KEY
    from policylib.trust import key_id, load_public_key

    trust = TrustSet.from_paths(paths)
    if not trust.enabled:
        logger.warning(
            "no trust policy: adapters are not verified (any adapter in the store or pushed is served); "
            "sign adapters with `policylib sign` and serve with --trust KEY.pub"
        )
        return trust
    demo = key_id(load_public_key(DEMO_PUBLIC_KEY)) if DEMO_PUBLIC_KEY.is_file() else None
    if demo in trust:
        logger.warning(
            "--trust includes the DEMO public key %s (%s): its private half is public, so anyone can sign an "
            "adapter this robot accepts; trust only your own keys in production",
            trust.name_of(demo),
            demo,
        )
    return trust


def run_until_signal(server: PolicyServer) -> int:
    """Run ``server`` (a :class:`PolicyServer`, a registry: anything served) until SIGTERM or SIGINT
    (handlers installed from the main thread only); tell systemd when it serves and when it stops
    (:func:`policylib.serve.sdnotify.notify`)."""
    from policylib.serve.sdnotify import notify

    stop = threading.Event()
    received: list[int] = []

    def _on_signal(signum, _frame) -> None:
        received.append(signum)
        stop.set()

    old = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            old[sig] = signal.signal(sig, _on_signal)
    try:
        with server:
            notify("READY=1", f"STATUS=serving {', '.join(getattr(server, 'robots', ()) or ['the registry'])}")
            while not stop.wait(0.25):
                pass
            logger.info("received %s, shutting down", signal.Signals(received[0]).name if received else "stop")
            notify("STOPPING=1")
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
    return 0
