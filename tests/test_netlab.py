"""The network lab itself: namespaces on a bridge, partitions, cleanup, and the fault proxy.

The proxy tests run on loopback inside this process (an echo server in a thread); the lab
tests make real namespaces and veth links (root only: skipped with the reason otherwise).
Lower bounds on delay hold by construction (the proxy holds each chunk at least that long),
so they are asserted; upper bounds are not.
"""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import threading
import time

import pytest
from netlab import FaultProxy, Lab, LabError, LinkFaults, require_lab

ECHO = """
import socket, sys
s = socket.create_server(("0.0.0.0", int(sys.argv[1])))
while True:
    c, _ = s.accept()
    while d := c.recv(65536):
        c.sendall(d)
    c.close()
"""

CONNECT = """
import socket, sys
try:
    c = socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=float(sys.argv[3]))
    c.sendall(b"ping"); print(c.recv(4).decode())
except OSError as e:
    print(type(e).__name__)
"""


def _namespaces() -> list[str]:
    return [
        line.split()[0]
        for line in subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.splitlines()
        if line.strip()
    ]


@contextlib.contextmanager
def _echo_server():
    srv = socket.create_server(("127.0.0.1", 0))
    stop = threading.Event()

    def serve() -> None:
        srv.settimeout(0.1)
        while not stop.is_set():
            try:
                c, _ = srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            threading.Thread(target=_echo, args=(c,), daemon=True).start()

    threading.Thread(target=serve, daemon=True).start()
    try:
        yield srv.getsockname()[:2]
    finally:
        stop.set()
        srv.close()


def _echo(c: socket.socket) -> None:
    with contextlib.suppress(OSError), c:
        while d := c.recv(65536):
            c.sendall(d)


def _roundtrip(c: socket.socket, n: int) -> bytes:
    payload = bytes(range(256)) * (n // 256 + 1)
    c.sendall(payload[:n])
    got = b""
    while len(got) < n:
        chunk = c.recv(65536)
        assert chunk, "connection ended early"
        got += chunk
    assert got == payload[:n]
    return got


# --------------------------------------------------------------------------- the proxy


def test_the_proxy_holds_every_chunk_for_at_least_its_delay():
    with _echo_server() as target, FaultProxy(target, faults=LinkFaults(delay_s=0.02, jitter_s=0.005)) as p:
        with socket.create_connection(p.address) as c:
            for _ in range(5):
                t = time.monotonic()
                _roundtrip(c, 100)
                assert time.monotonic() - t >= 2 * 0.015  # each way holds >= delay - jitter
        assert p.stats.connections == 1 and p.stats.bytes == 2 * 5 * 100


def test_stalls_lose_and_duplicate_nothing():
    with _echo_server() as target, FaultProxy(target, faults=LinkFaults(stall_rate_hz=50, stall_s=0.02), seed=1) as p:
        with socket.create_connection(p.address) as c:
            n = 0
            while n < 20 or (p.stats.stalls == 0 and n < 2000):  # stalls come at random times
                _roundtrip(c, 5000)
                n += 1
        assert p.stats.stalls > 0 and p.stats.bytes == 2 * n * 5000


def test_a_throttled_link_takes_at_least_size_over_rate():
    with _echo_server() as target, FaultProxy(target, faults=LinkFaults(rate_bps=200_000)) as p:
        with socket.create_connection(p.address) as c:
            t = time.monotonic()
            _roundtrip(c, 100_000)
            assert time.monotonic() - t >= 100_000 / 200_000


def test_a_blocked_link_holds_the_bytes_and_delivers_them_on_unblock():
    with _echo_server() as target, FaultProxy(target) as p, socket.create_connection(p.address) as c:
        _roundtrip(c, 10)
        p.set(blocked=True)
        c.sendall(b"held")
        c.settimeout(0.3)
        with pytest.raises(TimeoutError, match="timed out"):
            c.recv(4)
        p.schedule([(0.1, lambda: p.set(blocked=False))])
        c.settimeout(10)
        assert c.recv(4) == b"held"


def test_cut_resets_every_open_connection():
    with _echo_server() as target, FaultProxy(target) as p, socket.create_connection(p.address) as c:
        _roundtrip(c, 10)
        assert p.open_connections == 1
        assert p.cut() == 1 and p.stats.cuts == 1
        c.settimeout(10)
        with pytest.raises(ConnectionResetError, match="reset"):
            c.sendall(b"x")
            c.recv(1)
            c.sendall(b"x")
            c.recv(1)


def test_a_refusing_proxy_resets_new_connections():
    with _echo_server() as target, FaultProxy(target, faults=LinkFaults(refuse=True)) as p:
        with socket.create_connection(p.address) as c, pytest.raises(ConnectionResetError, match="reset"):
            c.settimeout(10)
            c.sendall(b"x")
            c.recv(1)
            c.sendall(b"x")
        assert p.stats.refused == 1 and p.stats.connections == 0


def test_a_proxy_in_a_missing_namespace_fails_to_start():
    with pytest.raises(FileNotFoundError, match="No such file"):
        FaultProxy(("127.0.0.1", 1), listen_ns="nl-no-such-namespace").start()


# --------------------------------------------------------------------------- the lab


def test_a_lab_tag_and_host_names_are_checked():
    with pytest.raises(LabError, match="up to 6 letters or digits"):
        Lab(tag="too-long-tag")
    require_lab()
    with Lab() as lab, pytest.raises(LabError, match="letters or digits, unique"):
        lab.add_host("a-b")


def test_hosts_reach_each_other_and_a_partition_cuts_them_until_healed():
    require_lab()
    with Lab() as lab:
        a, b = lab.add_host("a"), lab.add_host("b")
        b.popen([sys.executable, "-c", ECHO, "9000"])
        probe = [sys.executable, "-c", CONNECT, b.addr, "9000"]
        deadline = time.monotonic() + 30
        while (out := a.run([*probe, "5"]).stdout.strip()) != "ping":  # the server takes a moment
            assert time.monotonic() < deadline, out
            time.sleep(0.1)
        with lab.partitioned(b):
            assert a.run([*probe, "1"]).stdout.strip() == "TimeoutError"
        assert a.run([*probe, "5"]).stdout.strip() == "ping"


def test_an_open_connection_rides_out_a_partition():
    require_lab()
    with Lab() as lab:
        a, b = lab.add_host("a"), lab.add_host("b")
        b.popen([sys.executable, "-c", ECHO, "9000"])
        with FaultProxy((b.addr, 9000), (a.addr, 9100), listen_ns=a.ns, target_ns=a.ns) as p:
            with contextlib.ExitStack() as stack:
                from netlab import in_netns

                deadline = time.monotonic() + 30
                while True:  # a socket made in a's namespace, from this thread
                    try:
                        with in_netns(a.ns):
                            c = stack.enter_context(socket.create_connection(p.address, timeout=5))
                        _roundtrip(c, 10)
                        break
                    except OSError:
                        assert time.monotonic() < deadline
                        time.sleep(0.1)
                lab.partition(b)
                c.sendall(b"late")
                c.settimeout(0.5)
                with pytest.raises(TimeoutError, match="timed out"):
                    c.recv(4)
                lab.heal(b)
                c.settimeout(30)
                assert c.recv(4) == b"late"


def test_close_removes_every_namespace_and_process_even_when_the_body_fails():
    require_lab()
    lab = Lab()
    with pytest.raises(RuntimeError, match="body failed"), lab:
        lab.add_host("a")
        proc = lab.hosts["a"].popen([sys.executable, "-c", "import time; time.sleep(600)"])
        made = [ns for ns in _namespaces() if ns.startswith(lab._prefix)]
        assert len(made) == 2  # the bridge's and the host's
        raise RuntimeError("body failed")
    assert proc.poll() is not None
    assert not [ns for ns in _namespaces() if ns.startswith(lab._prefix)]
