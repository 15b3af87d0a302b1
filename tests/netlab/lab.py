"""A network lab: Linux network namespaces joined by veth pairs to one bridge.

::

    with Lab(tag="nl") as lab:
        router, robot = lab.add_host("router"), lab.add_host("robot")
        proc = robot.popen([sys.executable, "-m", "policylib", "robots", "-e", router.endpoint(7447)])
        with lab.partitioned(robot):     # the robot's switch port goes down ...
            ...
        # ... and comes back up here

Every host is a namespace of its own with one interface ``eth0`` holding ``10.<n>.0.<i>/24``
and ``lo``. The bridge lives in a namespace of its own too, so nothing is added to the
namespace the test runs in: no address, no route, no link. A partition takes the host's port
on the bridge down, the way a cable pulled at the switch looks to the host: its own link
loses carrier, packets it sends are dropped, TCP retransmits, and when the port comes back
up the connections that survived carry on. All namespaces (and so all links) and all
processes started through the lab are removed by :meth:`Lab.close`, which ``with`` calls
even when the body fails; namespaces left by a killed run of the same tag are swept when the
next lab of that tag opens.
"""

from __future__ import annotations

import atexit
import contextlib
import ipaddress
import itertools
import logging
import os
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator, Sequence

logger = logging.getLogger(__name__)

TAG_ENV = "POLICYLIB_NETLAB_TAG"
"""Environment variable naming the prefix of every namespace and link a lab makes."""

_seq = itertools.count()
_probe_result: str | None | bool = False


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    p = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if check and p.returncode != 0:
        raise LabError(f"ip {' '.join(args)}: {p.stderr.strip() or p.returncode}")
    return p


class LabError(RuntimeError):
    """The lab could not make or change a namespace or link (the ``ip`` command's message)."""


def unavailable_reason() -> str | None:
    """Why no lab can be made here (not root, no iproute2, namespaces refused), or ``None``."""
    global _probe_result
    if _probe_result is not False:
        return _probe_result  # type: ignore[return-value]
    if os.geteuid() != 0:
        _probe_result = "network namespaces need root"
    elif shutil.which("ip") is None:
        _probe_result = "iproute2 ('ip') is not installed"
    else:
        probe = f"nlprobe-{os.getpid()}"
        p = _ip("netns", "add", probe, check=False)
        _probe_result = None if p.returncode == 0 else f"ip netns add failed: {p.stderr.strip()}"
        if p.returncode == 0:
            q = _ip("-n", probe, "link", "add", "nlb", "type", "bridge", check=False)
            _probe_result = None if q.returncode == 0 else f"no bridge in a namespace: {q.stderr.strip()}"
            _ip("netns", "del", probe, check=False)
    return _probe_result


def require_lab() -> None:
    """Skip the calling test, with the reason, when no lab can be made here."""
    import pytest

    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(f"network lab unavailable: {reason}")


def sweep_stale(tag: str) -> list[str]:
    """Delete the namespaces of tag ``tag`` whose creating process is gone; return their names."""
    gone = []
    for line in _ip("netns", "list").stdout.splitlines():
        name = line.split()[0] if line.strip() else ""
        parts = name.split("-")
        if len(parts) >= 3 and parts[0] == tag and parts[1].isdigit() and not _alive(int(parts[1])):
            _kill_netns_pids(name)
            _ip("netns", "del", name, check=False)
            gone.append(name)
    return gone


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _kill_netns_pids(ns: str) -> None:
    """Kill what still runs in one of the lab's own namespaces (all started through the lab)."""
    for pid in _ip("netns", "pids", ns, check=False).stdout.split():
        with contextlib.suppress(ProcessLookupError, ValueError):
            os.kill(int(pid), signal.SIGKILL)


def _free_subnet(seed: int) -> ipaddress.IPv4Network:
    """A 10.<n>.0.0/24 that no address of the test's own namespace falls in."""
    used = [
        ipaddress.ip_interface(w[3])
        for line in _ip("-o", "-4", "addr", "show").stdout.splitlines()
        if len(w := line.split()) > 3
    ]
    for k in range(200):
        net = ipaddress.ip_network(f"10.{20 + (seed + k) % 200}.0.0/24")
        if not any(u.ip in net or net.overlaps(u.network) for u in used):
            return net
    raise LabError("no free 10.<n>.0.0/24 subnet")


class Host:
    """One machine of the lab: a namespace with ``eth0`` on the bridge.

    :ivar name: the name given to :meth:`Lab.add_host`.
    :ivar ns: the namespace's name (for ``ip netns exec``).
    :ivar addr: its IPv4 address on the lab's subnet.
    :ivar port: its port on the bridge (the link a partition takes down).
    """

    def __init__(self, lab: Lab, name: str, ns: str, addr: str, port: str) -> None:
        self.lab, self.name, self.ns, self.addr, self.port = lab, name, ns, addr, port

    def __repr__(self) -> str:
        return f"Host({self.name!r}, ns={self.ns!r}, addr={self.addr})"

    def endpoint(self, port: int) -> str:
        """This host's Zenoh TCP endpoint on ``port``."""
        return f"tcp/{self.addr}:{port}"

    def popen(self, argv: Sequence[str], **kwargs) -> subprocess.Popen:
        """Start ``argv`` inside this host (``ip netns exec``); the lab kills it on close.

        It runs in a session of its own, so :meth:`Lab.close` can kill it with its children.
        Keyword arguments go to :class:`subprocess.Popen`.
        """
        kwargs.setdefault("start_new_session", True)
        proc = subprocess.Popen(["ip", "netns", "exec", self.ns, *argv], **kwargs)
        self.lab._procs.append(proc)
        return proc

    def run(self, argv: Sequence[str], timeout: float = 120, **kwargs) -> subprocess.CompletedProcess:
        """Run ``argv`` inside this host to completion (output captured as text)."""
        kwargs.setdefault("capture_output", True)
        kwargs.setdefault("text", True)
        return subprocess.run(["ip", "netns", "exec", self.ns, *argv], timeout=timeout, **kwargs)

    def down(self) -> None:
        """Take this host's port on the bridge down (a partition)."""
        self.lab.partition(self)

    def up(self) -> None:
        """Bring this host's port on the bridge back up (heal)."""
        self.lab.heal(self)


class Lab:
    """Namespaces on one bridge, made on ``__enter__`` and removed on ``__exit__``.

    :param tag: prefix of every namespace (``<tag>-<pid>-<k>-<host>``) and link name
        (``<tag>br``, ``<tag>v<i>``); defaults to ``$POLICYLIB_NETLAB_TAG`` or ``nl``.
        Keep it to a few characters: link names have at most 15.
    :raises LabError: when a namespace or link cannot be made (``ip``'s message).
    """

    def __init__(self, tag: str | None = None) -> None:
        self.tag = tag or os.environ.get(TAG_ENV, "nl")
        if not self.tag.isalnum() or len(self.tag) > 6:
            raise LabError(f"lab tag {self.tag!r}: up to 6 letters or digits")
        self._k = next(_seq)
        self._prefix = f"{self.tag}-{os.getpid()}-{self._k}"
        self.bridge_ns = f"{self._prefix}-br"
        self.bridge = f"{self.tag}br"
        self.hosts: dict[str, Host] = {}
        self._procs: list[subprocess.Popen] = []
        self._namespaces: list[str] = []
        self.subnet: ipaddress.IPv4Network | None = None

    def __enter__(self) -> Lab:
        reason = unavailable_reason()
        if reason is not None:
            raise LabError(f"network lab unavailable: {reason}")
        sweep_stale(self.tag)
        atexit.register(self.close)
        try:
            self.subnet = _free_subnet(os.getpid() + self._k)
            self._add_ns(self.bridge_ns)
            _ip("-n", self.bridge_ns, "link", "add", self.bridge, "type", "bridge")
            _ip("-n", self.bridge_ns, "link", "set", self.bridge, "up")
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _add_ns(self, ns: str) -> None:
        _ip("netns", "add", ns)
        self._namespaces.append(ns)
        _ip("-n", ns, "link", "set", "lo", "up")

    def add_host(self, name: str) -> Host:
        """Add a host named ``name`` (letters, digits): a namespace, its veth, its address."""
        if not name.isalnum() or name in self.hosts:
            raise LabError(f"host name {name!r}: letters or digits, unique in the lab")
        assert self.subnet is not None, "add hosts inside the lab's with block"
        i = len(self.hosts)
        ns, port = f"{self._prefix}-{name}", f"{self.tag}v{i}"
        addr = str(self.subnet.network_address + i + 1)
        self._add_ns(ns)
        _ip("-n", self.bridge_ns, "link", "add", port, "type", "veth", "peer", "name", "eth0", "netns", ns)
        _ip("-n", self.bridge_ns, "link", "set", port, "master", self.bridge)
        _ip("-n", self.bridge_ns, "link", "set", port, "up")
        _ip("-n", ns, "addr", "add", f"{addr}/{self.subnet.prefixlen}", "dev", "eth0")
        _ip("-n", ns, "link", "set", "eth0", "up")
        host = Host(self, name, ns, addr, port)
        self.hosts[name] = host
        return host

    def partition(self, *hosts: Host) -> None:
        """Cut ``hosts`` off the bridge (their ports go down; their own links lose carrier)."""
        for h in hosts:
            _ip("-n", self.bridge_ns, "link", "set", h.port, "down")

    def heal(self, *hosts: Host) -> None:
        """Put ``hosts`` back on the bridge."""
        for h in hosts:
            _ip("-n", self.bridge_ns, "link", "set", h.port, "up")

    @contextlib.contextmanager
    def partitioned(self, *hosts: Host) -> Iterator[None]:
        """Partition ``hosts`` for the body of a ``with``, healing them afterwards even on failure."""
        self.partition(*hosts)
        try:
            yield
        finally:
            self.heal(*hosts)

    def close(self) -> None:
        """Kill every process started through the lab and delete its namespaces (idempotent)."""
        for proc in self._procs:
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(proc.pid, signal.SIGCONT)
                    os.killpg(proc.pid, signal.SIGKILL)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=10)
        self._procs.clear()
        for ns in reversed(self._namespaces):
            _kill_netns_pids(ns)
            _ip("netns", "del", ns, check=False)
        self._namespaces.clear()
        self.hosts.clear()
        atexit.unregister(self.close)


def pause(proc: subprocess.Popen) -> float:
    """SIGSTOP ``proc`` (a process the test started); return the monotonic time it was stopped."""
    os.kill(proc.pid, signal.SIGSTOP)
    return time.monotonic()


def resume(proc: subprocess.Popen) -> float:
    """SIGCONT ``proc``; return the monotonic time it was continued."""
    os.kill(proc.pid, signal.SIGCONT)
    return time.monotonic()
