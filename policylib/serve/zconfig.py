"""The one zenoh configuration builder of policylib.

The server, the supervisor, the trainer push, the examples and the tests all build their
``zenoh.Config`` here, in the style of zenoh-python's examples: start from a file
(``zenoh.Config.from_file``) or the defaults, then override single keys with
``config.insert_json5``.

The embedded default (what ``policylib serve`` uses with no options) is a peer listening
on ``tcp/127.0.0.1:7447`` with multicast scouting off, so nothing leaves the machine and
clients find the server by connecting to that endpoint (:data:`DEFAULT_ENDPOINT`).

Zenoh's own errors carry nested messages and the source locations of its build; every
policylib session opens through :func:`open_session`, which turns them into one line
naming the endpoint and the likely cause (:func:`session_error`), and the builders check
each endpoint's form first (:func:`check_endpoint`). It also runs the process's zenoh runtimes on
one thread unless the operator set ``ZENOH_RUNTIME`` (:func:`use_one_runtime_thread`).
"""

from __future__ import annotations

import functools
import json
import os
import random
import re
import socket
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import zenoh

from policylib.errors import AddressInUse, BadEndpoint, ConfigError, NetworkError, NotReachable
from policylib.serve.linkwatch import apply_link_settings, config_value

#: The embedded default endpoint (the server listens, clients connect).
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
MODES = ("peer", "client", "router")
#: Zenoh's link protocols whose address is ``HOST:PORT``.
IP_PROTOCOLS = ("tcp", "tls", "udp", "quic", "ws")
#: Zenoh's other link protocols (a path or a device as the address).
OTHER_PROTOCOLS = ("unixsock-stream", "unixpipe", "serial", "vsock")
#: The endpoint forms named by the error messages.
EXPECTED_FORM = "tcp/HOST:PORT or tls/HOST:PORT (e.g. tcp/127.0.0.1:7447)"
#: What zenoh listens on when a peer or router is given no listen endpoint (a client listens on nothing).
ZENOH_DEFAULT_LISTEN = {"peer": ["tcp/[::]:0"], "router": ["tcp/[::]:7447"], "client": []}
#: The keys of zenoh's low-latency unicast transport (``--lowlatency``; it needs QoS off). A link
#: uses it only when both of its ends ask for it; otherwise it falls back to zenoh's default
#: transport, without QoS if either end turned QoS off (docs/performance-notes.md). Gossip is off
#: too: on that transport zenoh sends gossip's link-state messages blocking, from the receiving
#: task under the routing tables' lock, and on the one-thread runtimes (:data:`ONE_THREAD_RUNTIME`)
#: a session linked to several such peers could hang there. policylib sessions reach each other
#: by explicit endpoints, so gossip adds nothing.
LOWLATENCY = {
    "transport/unicast/lowlatency": True,
    "transport/unicast/qos/enabled": False,
    "scouting/gossip/enabled": False,
}
#: The largest payload, in bytes, policylib sends over a session that asks for the low-latency
#: transport. That transport does not fragment: zenoh drops a larger message without an error (a
#: query or a reply of more than about 49,100 bytes of payload, measured with zenoh 1.10 on loopback),
#: so the limit stays under it with room for the key expression and the message headers.
#: A link with one end on zenoh's default transport fragments and carries any size
#: (docs/performance-notes.md, "Zenoh's low-latency unicast transport").
LOWLATENCY_MAX_PAYLOAD = 48_000
#: The environment variable zenoh reads its runtimes' threads from, once per process, when the
#: process's first session opens (a RON map of the roles ``app``, ``acc``, ``tx``, ``rx``, ``net``).
RUNTIME_ENV = "ZENOH_RUNTIME"
#: policylib's zenoh runtimes: every role handed over to one ``app`` worker thread. By default
#: zenoh runs its roles on threads of their own (two for ``rx``), and a message crosses several
#: of them: a query/reply round trip wakes about 7 threads in each process, against 3 on one
#: thread. Each wake-up waits for the scheduler when the cores are busy, so under load the act
#: is faster on one thread (docs/performance-notes.md, "Zenoh's runtimes on one thread").
ONE_THREAD_RUNTIME = (
    "(app: (worker_threads: 1), acc: (handover: app), tx: (handover: app), rx: (handover: app), net: (handover: app))"
)


def build_config(
    mode: str | None = "peer",
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    multicast: bool = False,
    config_file: str | Path | None = None,
    lowlatency: bool = False,
) -> zenoh.Config:
    """Build a ``zenoh.Config``.

    :param mode: ``peer`` (default), ``client`` (needs ``connect``: a router or a peer) or
        ``router``; ``None`` keeps the file's mode (zenoh's default, peer, without a file).
    :param listen: endpoints to listen on, e.g. ``["tcp/127.0.0.1:7447"]``; ``None`` keeps
        the file's (or zenoh's default) setting.
    :param connect: endpoints to connect to; ``None`` keeps the file's setting.
    :param multicast: enable multicast scouting. Off unless asked for, also over a file that
        enables it: policylib sessions find each other by explicit endpoints only.
    :param config_file: a zenoh JSON5 configuration file loaded first; ``mode`` (unless
        ``None``), ``listen``, ``connect`` and ``multicast`` override its keys.
    :param lowlatency: zenoh's low-latency unicast transport with QoS off (:data:`LOWLATENCY`);
        ``False`` keeps the file's (or zenoh's default) transport. Both ends of a link must set it.
    :raises ConfigError: unknown mode, or a config file that cannot be read.
    :raises BadEndpoint: a malformed endpoint (the message gives the expected form).
    """
    if mode is not None and mode not in MODES:
        raise ConfigError(f"unknown zenoh mode {mode!r}; expected one of {', '.join(MODES)}")
    listen = [check_endpoint(e, "listen") for e in listen or ()]
    connect = [check_endpoint(e, "connect") for e in connect or ()]
    conf = _read_config_file(config_file) if config_file is not None else zenoh.Config()
    try:
        if mode is not None or config_file is None:
            conf.insert_json5("mode", json.dumps(mode or "peer"))
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(listen))
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(connect))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
        for key, value in LOWLATENCY.items() if lowlatency else ():
            conf.insert_json5(key, json.dumps(value))
        apply_link_settings(conf)  # lease and connect retry: how fast a lost peer is noticed and found
    except zenoh.ZError as e:
        raise ConfigError(f"invalid zenoh configuration: {clean_message(str(e))}") from None
    return conf


def _read_config_file(path: str | Path) -> zenoh.Config:
    """A zenoh config file, read bounded with its TLS files checked (:mod:`policylib.serve.zconfigfile`),
    its errors as one line (a malformed endpoint names the expected form)."""
    from policylib.serve.zconfigfile import check_tls_files, read_config_text

    text = read_config_text(path)
    try:
        conf = zenoh.Config.from_json5(text)
    except zenoh.ZError as e:
        message = clean_message(str(e))
        bad = re.search(r"Endpoints must be of the form \S+: (\S+)", message)
        if bad:
            raise BadEndpoint(f"malformed endpoint {bad.group(1)!r} in {path}: expected {EXPECTED_FORM}") from None
        raise ConfigError(f"cannot read the zenoh config {path}: {message}") from None
    check_tls_files(conf, path)
    return conf


def server_config(
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    mode: str | None = None,
    config_file: str | Path | None = None,
    multicast: bool = False,
    lowlatency: bool = False,
) -> zenoh.Config:
    """The server's config: the embedded default unless told otherwise.

    A peer with no explicit ``listen``/``connect`` (and no file) listens on
    :data:`DEFAULT_ENDPOINT`; a client only connects. ``lowlatency``: see :func:`build_config`.
    """
    if mode in (None, "peer") and not listen and not connect and config_file is None:
        listen = [DEFAULT_ENDPOINT]
    return build_config(mode, listen, connect, multicast, config_file, lowlatency)


def client_config(
    connect: Sequence[str] | None = None,
    mode: str | None = None,
    config_file: str | Path | None = None,
    multicast: bool = False,
    listen: Sequence[str] | None = None,
    lowlatency: bool = False,
) -> zenoh.Config:
    """A client-side config (supervisor, push, controller): connects to :data:`DEFAULT_ENDPOINT`
    unless ``connect`` (or the file) says otherwise. ``lowlatency``: see :func:`build_config`.
    """
    if not connect and config_file is None:
        connect = [DEFAULT_ENDPOINT]
    return build_config(mode, listen, connect, multicast, config_file, lowlatency)


_HANDED_OUT: set[int] = set()
"""Ports :func:`free_port` has returned in this process: never returned twice."""
_PORTS_RNG = random.SystemRandom()
"""Its own generator: SB3 seeds the global ``random`` (``set_random_seed``), which would give two
processes that trained with the same seed the same ports."""


@functools.cache
def _ephemeral_floor() -> int:
    """The lowest port the kernel gives outgoing connections (Linux's ``ip_local_port_range``; IANA's
    49152 elsewhere)."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 49152


#: Environment variable naming the ports :func:`free_port` draws from, ``LOW-HIGH`` (inclusive).
PORT_RANGE_ENV = "POLICYLIB_PORT_RANGE"


def free_port_range() -> range:
    """The ports :func:`free_port` draws from: ``$POLICYLIB_PORT_RANGE`` (``LOW-HIGH``, inclusive)
    if set and non-empty, else the 12,000 ports below the kernel's ephemeral range.

    :raises ConfigError: ``$POLICYLIB_PORT_RANGE`` is not ``LOW-HIGH`` with 1024 <= LOW <= HIGH <= 65535.
    """
    spec = os.environ.get(PORT_RANGE_ENV, "").strip()
    if not spec:
        floor = _ephemeral_floor()
        return range(max(1024, floor - 12000), floor)
    lo, _, hi = spec.partition("-")
    if not (lo.strip().isdigit() and hi.strip().isdigit()) or not 1024 <= int(lo) <= int(hi) <= 65535:
        raise ConfigError(
            f"{PORT_RANGE_ENV}={spec!r} is not a port range LOW-HIGH with 1024 <= LOW <= HIGH <= 65535, e.g. 21000-26999"
        )
    return range(int(lo), int(hi) + 1)


def free_port(host: str = "127.0.0.1") -> int:
    """An unused TCP port on ``host``, for tests, benchmarks and the demo.

    The port is drawn at random from :func:`free_port_range`: by default the 12,000 ports below
    the kernel's ephemeral range, so an outgoing connection made meanwhile (whose source port the
    kernel takes from that range) cannot take it before the caller's server binds it. It is never
    one this process returned before. Processes that pick ports at the same time (parallel test
    workers) stay apart when each has its own ``$POLICYLIB_PORT_RANGE``; otherwise two of them may
    draw the same port before either binds it, and ``bind`` decides who wins.

    :raises ConfigError: a malformed ``$POLICYLIB_PORT_RANGE``.
    """
    ports = free_port_range()
    for _ in range(256):
        port = _PORTS_RNG.choice(ports)
        if port in _HANDED_OUT:
            continue
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
        _HANDED_OUT.add(port)
        return port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:  # that range is full: let the kernel pick
        s.bind((host, 0))
        port = s.getsockname()[1]
    _HANDED_OUT.add(port)
    return port


def port_in_use(endpoint: str) -> bool:
    """Whether a ``tcp/HOST:PORT`` endpoint's port is already bound on this machine."""
    try:
        host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind((host, int(port)))
    except OSError:
        return True
    except (ValueError, IndexError):
        return False
    return False


def tcp_endpoint(port: int, host: str = "127.0.0.1") -> str:
    """``tcp/<host>:<port>``."""
    return f"tcp/{host}:{port}"


# --------------------------------------------------------------------------- endpoints


def _address_problem(address: str, listening: bool) -> str | None:
    """What is wrong with the ``HOST:PORT`` of an IP endpoint (``None``: nothing)."""
    if ":" not in address:
        return "no port" if address else "no address"
    host, port = address.rsplit(":", 1)
    if not host.strip("[]"):
        return "no host"
    if not port.isdigit():
        return f"port {port!r} is not a number"
    lowest = 0 if listening else 1
    if not lowest <= int(port) <= 65535:
        return f"port {port} is out of range ({lowest}-65535)"
    return None


def check_endpoint(endpoint: object, role: str = "connect") -> str:
    """Return ``endpoint`` if it has the form ``<protocol>/<address>[?<metadata>][#<config>]``
    of a zenoh link protocol, with ``HOST:PORT`` as the address of an IP protocol.

    >>> check_endpoint("tcp/127.0.0.1:7447")
    'tcp/127.0.0.1:7447'

    :param endpoint: the endpoint (``--listen``, ``--connect``).
    :param role: ``listen`` or ``connect``, for the message (a listen port may be 0: any port).
    :raises BadEndpoint: otherwise; the message gives the expected form.
    :return: ``endpoint``.
    """
    text = endpoint if isinstance(endpoint, str) else ""
    proto, sep, rest = text.partition("/")
    address = rest.split("?", 1)[0].split("#", 1)[0]
    if not sep:
        why: str | None = "no protocol" if text else "empty"
    elif proto not in IP_PROTOCOLS + OTHER_PROTOCOLS:
        why = f"unknown protocol {proto!r}"
    elif proto in IP_PROTOCOLS:
        why = _address_problem(address, listening=role == "listen")
    else:
        why = None if address else "no address"
    if why is not None:
        raise BadEndpoint(f"malformed {role} endpoint {endpoint!r}: {why}; expected {EXPECTED_FORM}")
    return text


def _mode_entry(value: Any, mode: str) -> list[str]:
    if isinstance(value, dict):  # the per-mode form {"peer": [...], "router": [...]}
        value = value.get(mode)
    return [str(e) for e in value or []]


def is_lowlatency(config: Any) -> bool:
    """Whether a ``zenoh.Config`` asks for zenoh's low-latency unicast transport
    (``transport/unicast/lowlatency``), by an option (:data:`LOWLATENCY`) or by its file.

    An open ``zenoh.Session`` does not expose its config (zenoh-python 1.10), so a session
    cannot be asked: ask the config it was opened with (for a session shared with
    :class:`~policylib.serve.client.PolicyClient`, pass its ``lowlatency`` flag).

    :param config: a ``zenoh.Config``.
    :return: ``True`` when the key is set to ``true``; ``False`` otherwise (also for anything
        that is not a config).
    """
    return config_value(config, "transport/unicast/lowlatency") is True


def mtls_enabled(config: Any) -> bool:
    """Whether ``config`` turns mutual TLS on (``transport/link/tls/enable_mtls``)."""
    return config_value(config, "transport/link/tls/enable_mtls") is True


def acl_enabled(config: Any) -> bool:
    """Whether ``config`` turns zenoh's access control on (``access_control/enabled``)."""
    return config_value(config, "access_control/enabled") is True


def config_mode(config: Any) -> str:
    """The mode of a ``zenoh.Config`` (``peer`` when it names none)."""
    mode = config_value(config, "mode")
    return mode if isinstance(mode, str) else "peer"


def listen_endpoints(config: Any) -> list[str]:
    """The endpoints a session of ``config`` listens on: those it is given, in every mode (a
    client given some listens on them too), else zenoh's defaults (:data:`ZENOH_DEFAULT_LISTEN`:
    none for a client).

    :param config: a ``zenoh.Config``.
    :return: the endpoints.
    """
    mode = config_mode(config)
    return _mode_entry(config_value(config, "listen/endpoints"), mode) or list(ZENOH_DEFAULT_LISTEN.get(mode, []))


def connect_endpoints(config: Any) -> list[str]:
    """The endpoints a session of ``config`` connects to."""
    return _mode_entry(config_value(config, "connect/endpoints"), config_mode(config))


def describe_links(config: Any) -> str:
    """``"peer, listening on A, connecting to B"``: a session's mode and its configured endpoints, for messages."""
    mode = config_mode(config)
    parts = [mode]
    listen = listen_endpoints(config)
    if listen == ZENOH_DEFAULT_LISTEN.get(mode):
        listen = []  # zenoh's defaults: not configured
    connect = connect_endpoints(config)
    if listen:
        parts.append("listening on " + ", ".join(listen))
    if connect:
        parts.append("connecting to " + ", ".join(connect))
    return ", ".join(parts)


# --------------------------------------------------------------------------- sessions and their errors


def clean_message(message: str) -> str:
    """A zenoh error message without its nesting and the source locations of zenoh's build.

    :param message: ``str()`` of a ``zenoh.ZError``.
    :return: the message on one line.
    """
    inner = re.search(r'Message \{ msg: "(.*?)", location', message)
    text = inner.group(1) if inner else message
    text = re.sub(r"\s*\bat \S+\.rs:\d+\.?", "", text)
    return " ".join(text.split()).rstrip("!. ")


def _cannot_listen(message: str, listen: list[str]) -> NetworkError | None:
    """The error of a listen endpoint that zenoh could not bind, or ``None``."""
    low = message.lower()
    where = ", ".join(listen) or "the listen endpoint"
    if "address already in use" in low:
        bound = re.search(r"bound to (\S+?):? ", message)
        endpoint = bound.group(1) if bound else where
        port = endpoint.rsplit(":", 1)[-1]
        return AddressInUse(
            f"cannot listen on {endpoint}: port {port} is already in use (another `policylib serve` or a zenoh "
            f"router?); stop it or listen on another port (--listen tcp/HOST:PORT)"
        )
    causes = {
        "cannot assign requested address": "the host is not an address of this machine",
        "lookup address": "the host name does not resolve",
        "invalid socket address": f"not a socket address; expected {EXPECTED_FORM}",
        "invalid port": f"invalid port; expected {EXPECTED_FORM}",
        "not supported for": f"the protocol cannot listen; expected {EXPECTED_FORM}",
        "permission denied": "permission denied (a port below 1024 needs privileges)",
    }
    for needle, cause in causes.items():
        if needle in low:
            return BadEndpoint(f"cannot listen on {where}: {cause}")
    return None


def session_error(exc: BaseException, config: Any, action: str = "open the zenoh session") -> NetworkError:
    """The one-line error for a zenoh failure at session open (or at a declaration).

    :param exc: the ``zenoh.ZError``.
    :param config: the session's ``zenoh.Config``.
    :param action: what failed, for the message.
    :return: :class:`~policylib.errors.AddressInUse` (which port), :class:`~policylib.errors.NotReachable`
        (which endpoints were tried), :class:`~policylib.errors.BadEndpoint` (a listen endpoint that
        cannot be bound), or a plain :class:`~policylib.errors.NetworkError` naming the session's endpoints.
    """
    message = clean_message(str(exc))
    listen, connect = listen_endpoints(config), connect_endpoints(config)
    found = _cannot_listen(message, listen)
    if found is not None:
        return found
    if "unable to connect" in message.lower():
        tried = ", ".join(re.findall(r"Single\(([^)]+)\)", message) or connect) or "(no --connect endpoint)"
        tls = any(e.startswith(("tls/", "quic/")) for e in connect)
        hint = " or the TLS handshake failed (check the certificates of the zenoh config)" if tls else ""
        if config_mode(config) == "client":
            return NotReachable(
                f"no zenoh router reachable at {tried}: nothing answers there{hint}; a client-mode session needs a "
                f"zenoh router (or a peer) listening at --connect (is it running?)"
            )
        return NotReachable(f"cannot connect to {tried}: nothing answers there{hint}")
    return NetworkError(f"cannot {action} ({describe_links(config)}): {message}")


def use_one_runtime_thread() -> bool:
    """Run this process's zenoh runtimes on one thread (:data:`ONE_THREAD_RUNTIME`), unless
    :data:`RUNTIME_ENV` is set already (an operator's choice wins; ``ZENOH_RUNTIME='()'`` gives
    zenoh's own defaults).

    Zenoh reads the variable once, when the process's first session opens: called later, this
    changes nothing for the process (it still sets the variable its children inherit).
    :func:`open_session` calls it.

    :return: whether it set the variable.
    """
    if os.environ.get(RUNTIME_ENV) is not None:
        return False
    os.environ[RUNTIME_ENV] = ONE_THREAD_RUNTIME
    return True


def open_session(config: zenoh.Config | None = None) -> zenoh.Session:
    """``zenoh.open(config)`` on policylib's runtimes (:func:`use_one_runtime_thread`), its
    errors as one line (:func:`session_error`).

    :param config: the session's config (default: :func:`client_config`).
    :raises NetworkError: the session cannot open (:class:`~policylib.errors.AddressInUse`,
        :class:`~policylib.errors.NotReachable`, :class:`~policylib.errors.BadEndpoint`).
    :raises ConfigError: zenoh cannot parse :data:`RUNTIME_ENV`.
    :return: the open session.
    """
    config = config if config is not None else client_config()
    use_one_runtime_thread()
    try:
        return zenoh.open(config)
    except zenoh.ZError as e:
        raise session_error(e, config) from None
    except BaseException as e:  # zenoh panics (pyo3's PanicException) on a runtime setting it cannot parse
        if type(e).__name__ != "PanicException" or RUNTIME_ENV not in os.environ:
            raise
        raise ConfigError(
            f"zenoh cannot start its runtimes from {RUNTIME_ENV}={os.environ[RUNTIME_ENV]!r} ({clean_message(str(e))}); "
            f"unset it for policylib's setting, or give a RON map such as {ONE_THREAD_RUNTIME!r}"
        ) from None
