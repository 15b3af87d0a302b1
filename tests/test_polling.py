"""Busy-polling: the act thread's (``QueryPoller``, ``policylib serve --poll-us``) and the client's
(``PolicyClient(spin_us=...)``, ``robot_controller.py --spin-us``)."""

from __future__ import annotations

import math
import os
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh

from policylib.errors import ConfigError
from policylib.serve import zconfig
from policylib.serve.hostqos import (
    BACKOFF_MAX_S,
    BACKOFF_MIN_S,
    MAX_POLL_US,
    SERVE_POLL_US,
    STALL_STREAK,
    SpinBackoff,
    auto_poll_us,
    check_poll_us,
    current_cpu_latency_us,
    poll,
)
from policylib.serve.server import PolicyServer, QueryPoller
from tests.conftest import REPO, run_cli

KEY = "policylib/test/poll"


def test_check_poll_us():
    assert check_poll_us(0) == 0.0 and check_poll_us("250") == 250.0 and check_poll_us(MAX_POLL_US) == MAX_POLL_US
    for bad in (-1, math.nan, MAX_POLL_US + 1, math.inf):
        with pytest.raises(ConfigError, match="the poll window must be between 0 and 100000 µs"):
            check_poll_us(bad)
    with pytest.raises(ConfigError, match="the poll window must be a number of µs, got 'fast'"):
        check_poll_us("fast")


def test_current_cpu_latency(tmp_path):
    dev = tmp_path / "dev"
    dev.write_bytes(struct.pack("i", 0))
    assert current_cpu_latency_us(str(dev)) == 0
    dev.write_bytes(struct.pack("i", 2_000_000_000))
    assert current_cpu_latency_us(str(dev)) == 2_000_000_000
    dev.write_bytes(b"\x01")
    assert current_cpu_latency_us(str(dev)) is None  # not a 4-byte value
    assert current_cpu_latency_us(str(tmp_path / "missing")) is None


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs 2 CPUs")
def test_auto_poll_window(tmp_path):
    none, zero = tmp_path / "none", tmp_path / "zero"
    none.write_bytes(struct.pack("i", 2_000_000_000))
    zero.write_bytes(struct.pack("i", 0))
    nocg = str(tmp_path / "no-cgroup")
    assert auto_poll_us(None, str(none), nocg) == (SERVE_POLL_US, "default")
    assert auto_poll_us(None, str(tmp_path / "unreadable"), nocg) == (SERVE_POLL_US, "default")
    assert auto_poll_us(25, str(none), nocg)[0] == SERVE_POLL_US  # a request that still lets CPUs sleep
    for req, dev in ((0, none), (None, zero)):  # idle CPUs poll already: this server's request, or anyone's
        assert auto_poll_us(req, str(dev), nocg) == (
            0.0,
            "a CPU latency request of 0 µs keeps idle CPUs polling already",
        )
    v2, v1 = tmp_path / "v2", tmp_path / "v1"
    v2.mkdir()
    (v1 / "cpu,cpuacct").mkdir(parents=True)
    (v2 / "cpu.max").write_text("150000 100000\n")  # docker run --cpus 1.5
    assert auto_poll_us(None, str(none), str(v2)) == (0.0, "its cgroup CPU quota is under 2 CPUs (1.5)")
    (v2 / "cpu.max").write_text("max 100000\n")
    assert auto_poll_us(None, str(none), str(v2))[0] == SERVE_POLL_US
    (v1 / "cpu,cpuacct" / "cpu.cfs_quota_us").write_text("100000\n")
    (v1 / "cpu,cpuacct" / "cpu.cfs_period_us").write_text("100000\n")
    assert auto_poll_us(None, str(none), str(v1)) == (0.0, "its cgroup CPU quota is under 2 CPUs (1)")
    (v1 / "cpu,cpuacct" / "cpu.cfs_quota_us").write_text("-1\n")  # unlimited
    assert auto_poll_us(None, str(none), str(v1))[0] == SERVE_POLL_US
    code = (
        "import os; os.sched_setaffinity(0, {min(os.sched_getaffinity(0))}); "
        "from policylib.serve.hostqos import auto_poll_us; print(auto_poll_us(None, '/nonexistent', '/nonexistent'))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO).stdout
    assert out.strip() == "(0.0, 'this process may use one CPU only')"


def test_server_rejects_a_bad_window_before_touching_the_store(tmp_path):
    with pytest.raises(ConfigError, match="the poll window must be between 0 and 100000 µs, got -5"):
        PolicyServer(tmp_path / "store", poll_us=-5)
    assert not (tmp_path / "store").exists()


def test_serve_cli_rejects_a_bad_window(tmp_path):
    p = run_cli("serve", "--store", str(tmp_path / "store"), "--poll-us", "-1", check=False)
    assert p.returncode == 2 and "--poll-us" in p.stderr and "greater than or equal to 0" in p.stderr
    p = run_cli("serve", "--store", str(tmp_path / "store"), "--poll-us", "1e9", check=False)
    assert p.returncode == 2 and "less than or equal to 100000" in p.stderr
    assert not (tmp_path / "store").exists()


@pytest.fixture()
def queryable_pair():
    """A queryable on one real peer session and a client session, over loopback, already routed."""
    ep = zconfig.tcp_endpoint(zconfig.free_port())
    srv = zenoh.open(zconfig.build_config("peer", listen=[ep]))
    cli = zenoh.open(zconfig.build_config("peer", connect=[ep]))
    q = srv.declare_queryable(KEY, zenoh.handlers.FifoChannel(16))
    try:
        deadline = time.monotonic() + 30
        while True:  # until a query reaches the queryable (the declaration has propagated)
            asked = _ask(cli, b"ready", timeout=0.5)
            query = q.try_recv()
            deadline_q = time.monotonic() + 0.5
            while query is None and time.monotonic() < deadline_q:
                time.sleep(0.01)
                query = q.try_recv()
            if query is not None:
                with query:
                    query.reply(KEY, b"ready")
                asked.join(5)
                break
            asked.join(5)
            assert time.monotonic() < deadline, "the queryable never became reachable"
        yield srv, cli, q
    finally:
        cli.close()
        srv.close()


class _ask(threading.Thread):
    """Send one query from a thread after ``delay`` s; its replies end up in ``replies``."""

    def __init__(self, cli, payload: bytes, delay: float = 0.0, timeout: float = 5.0) -> None:
        super().__init__(daemon=True)
        self.cli, self.payload, self.delay, self.timeout, self.replies = cli, payload, delay, timeout, []
        self.start()

    def run(self) -> None:
        time.sleep(self.delay)
        for r in self.cli.get(KEY, payload=self.payload, timeout=self.timeout):
            if r.ok is not None:
                self.replies.append(r.ok.payload.to_bytes())


def _answer(poller: QueryPoller) -> bytes:
    query = poller.next()
    with query:
        data = query.payload.to_bytes()
        query.reply(KEY, data)
    poller.answered()
    return data


def test_poller_polls_only_after_a_fast_query(queryable_pair):
    _srv, cli, q = queryable_pair
    poller = QueryPoller(q, MAX_POLL_US)  # 100 ms: generous for a loaded CI machine
    assert not poller.polling  # nothing seen yet: the first query is waited for in recv()
    t = _ask(cli, b"1")
    assert _answer(poller) == b"1"
    t.join(5)
    assert t.replies == [b"1"]
    assert not poller.polling  # it came long after "the previous answer" (there was none)
    t = _ask(cli, b"2")  # within the window of the last answer
    assert _answer(poller) == b"2"
    t.join(5)
    assert poller.polling  # a fast client: the next query is polled for
    t = _ask(cli, b"3", delay=1.0)
    assert _answer(poller) == b"3"  # the window passed (1 s > 100 ms): found by recv()
    t.join(5)
    assert t.replies == [b"3"]
    assert not poller.polling  # a slow client: no more polling


def test_zero_window_never_polls(queryable_pair):
    _srv, cli, q = queryable_pair
    poller = QueryPoller(q, 0)
    for i in range(3):
        t = _ask(cli, str(i).encode())
        assert _answer(poller) == str(i).encode()
        t.join(5)
        assert not poller.polling


@pytest.mark.parametrize("polling", [True, False])
def test_poller_raises_when_the_session_closes(queryable_pair, polling):
    srv, cli, q = queryable_pair
    poller = QueryPoller(q, MAX_POLL_US)
    if polling:  # get it polling first
        for _i in range(2):
            t = _ask(cli, b"x")
            _answer(poller)
            t.join(5)
        assert poller.polling
    errors = []

    def run() -> None:
        try:
            poller.next()
        except zenoh.ZError as e:
            errors.append(e)

    th = threading.Thread(target=run)
    th.start()
    time.sleep(0.05)
    srv.close()
    th.join(5)
    assert not th.is_alive() and len(errors) == 1


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs 2 CPUs")
def test_serve_picks_its_window(tmp_path):
    """Without --poll-us, serve picks its window as auto_poll_us does (1000 µs on an unconstrained
    machine); pinned to one CPU (--cpus N) it does not poll."""
    from service_helpers import TASKS, build_library, client_for, start_server, stop_server

    lib = build_library(tmp_path / "lib", TASKS[:1])
    here = auto_poll_us()[0]  # what this machine gives an unpinned server (a quota or a 0 µs request: 0)
    for robot, args, want in (("auto", [], here), ("one-cpu", ["--cpus", str(max(os.sched_getaffinity(0)))], 0.0)):
        endpoint = zconfig.tcp_endpoint(zconfig.free_port())
        proc = start_server(lib.store_dir, endpoint, robot, "--task", TASKS[0], *args)
        try:
            with client_for(endpoint, robot) as c:
                c.wait_ready(timeout=60)
                assert c.status().act_poll_us == want
        finally:
            assert stop_server(proc) == 0


def test_a_polling_server_serves_a_fast_and_a_slow_client(tmp_path):
    """The default ``serve`` polls; acts from a back-to-back client and a slow one are all answered right."""
    from service_helpers import TASKS, build_library, client_for, start_server, stop_server

    lib = build_library(tmp_path / "lib", TASKS[:1])
    endpoint = zconfig.tcp_endpoint(zconfig.free_port())
    proc = start_server(lib.store_dir, endpoint, "poller", "--task", TASKS[0], "--poll-us", "5000")
    try:
        with client_for(endpoint, "poller") as c:
            c.wait_ready(timeout=60)
            obs = np.random.default_rng(0).normal(size=(50, 39)).astype(np.float32)
            fast = [c.act(o).action for o in obs]
            slow = []
            for o in obs[:5]:
                time.sleep(0.02)  # longer than the window: the server sleeps in recv() between these
                slow.append(c.act(o).action)
            np.testing.assert_array_equal(np.stack(slow), np.stack(fast[:5]))
            with client_for(endpoint, "poller", spin_us=MAX_POLL_US) as spinning:  # polls for its replies too
                np.testing.assert_array_equal(np.stack([spinning.act(o).action for o in obs]), np.stack(fast))
            st = c.status()
            assert st.errors == 0 and st.act_poll_us == 5000.0
    finally:
        assert stop_server(proc) == 0


def test_client_rejects_a_bad_spin_window():
    from policylib.serve.client import PolicyClient

    for bad in (-1, math.nan, MAX_POLL_US + 1):
        with pytest.raises(ConfigError, match="the poll window must be between 0 and 100000 µs"):
            PolicyClient("r", zconfig.client_config([zconfig.tcp_endpoint(zconfig.free_port())]), spin_us=bad)
    proc = subprocess.run(
        [sys.executable, "examples/robot_controller.py", "--spin-us", "-3"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "argument --spin-us: the poll window must be between 0 and 100000 µs, got '-3'" in proc.stderr


@pytest.mark.parametrize("spin_us, timeout", [(50_000.0, 0.3), (MAX_POLL_US, 0.05)])
def test_a_spinning_client_times_out_cleanly(spin_us, timeout):
    """Nobody answers: the spin ends (before or after the query's timeout closes the reply
    channel) and the act raises ServiceTimeout, as a sleeping client does."""
    from policylib.errors import ServiceTimeout
    from policylib.serve.client import PolicyClient

    listen = zconfig.tcp_endpoint(zconfig.free_port())
    with PolicyClient("nobody", zconfig.build_config("peer", listen=[listen]), timeout=timeout, spin_us=spin_us) as c:
        with pytest.raises(ServiceTimeout, match="no reply on policylib/nobody/act within"):
            c.act(np.zeros(39, np.float32))


# --------------------------------------------------------------------------- the spin's back-off under contention


def test_backoff_starts_after_a_streak_grows_and_resets():
    b = SpinBackoff(streak=3, min_s=0.01, max_s=0.05)
    assert b.allows(0.0)
    b.stalled(1.0)
    b.stalled(1.001)
    assert b.allows(1.002) and b.until == float("-inf")  # two stalled spins in a row: not yet a back-off
    b.stalled(1.002)  # the third: back off for min_s
    assert not b.allows(1.002) and not b.allows(1.0119) and b.allows(1.0121)
    for now, period in ((1.012, 0.02), (1.032, 0.04), (1.072, 0.05), (1.122, 0.05)):  # doubles up to max_s
        b.stalled(now)
        assert math.isclose(b.until, now + period) and not b.allows(now + period / 2)
    b.calm()  # a spin without a stall: contention over, the streak starts again from 0
    assert b.stalled_spins == 0 and b.period_s == 0.01 and b.stalls == 7
    b.stalled(2.0)
    assert b.allows(2.0)  # one stall after a calm spin does not back off


def test_backoff_defaults_and_bad_settings():
    b = SpinBackoff()
    assert (b.streak, b.min_s, b.max_s) == (STALL_STREAK, BACKOFF_MIN_S, BACKOFF_MAX_S)
    assert 0 < b.stall_s < SERVE_POLL_US * 1e-6
    for kw in ({"stall_s": 0}, {"streak": 0}, {"min_s": -1.0}, {"min_s": 2.0, "max_s": 1.0}):
        with pytest.raises(ConfigError, match="a spin back-off needs stall_s > 0, streak >= 1 and 0 < min_s <= max_s"):
            SpinBackoff(**kw)


class _Clock:
    """An injected clock: each call advances by ``step`` seconds (a step over the stall time is a stall)."""

    def __init__(self, step: float) -> None:
        self.t, self.step, self.calls = 0.0, step, 0

    def __call__(self) -> float:
        self.t += self.step
        self.calls += 1
        return self.t


def test_poll_ends_the_spin_at_a_stall_and_skips_it_while_backing_off(queryable_pair):
    """A real (empty) FIFO channel; the clock says every iteration lost the CPU."""
    _srv, _cli, q = queryable_pair
    b = SpinBackoff(streak=2, min_s=0.5, max_s=1.0)
    slow = _Clock(1e-3)  # every iteration 1 ms: over the stall time
    assert poll(q, 1.0, b, slow) is None and slow.calls == 2  # one iteration, then it gave up
    assert b.stalls == 1 and b.allows(slow.t)
    assert poll(q, 1.0, b, slow) is None and b.stalls == 2 and not b.allows(slow.t)  # second in a row: back off
    calls = slow.calls
    assert poll(q, 1.0, b, slow) is None and slow.calls == calls + 1  # backing off: no spin at all
    fast = _Clock(1e-6)
    fast.t = b.until  # the back-off is over: a spin without a stall runs the whole window and resets
    assert poll(q, 1e-3, b, fast) is None and fast.calls > 100
    assert b.stalled_spins == 0 and b.period_s == 0.5 and b.stalls == 2
    assert poll(q, 1e-3, None, slow) is None and b.stalls == 2  # no back-off given: the plain spin


def test_poller_answers_beside_busy_loops(queryable_pair):
    """One busy-loop process per CPU beside a fast client: the backing-off poller answers every
    query right. Whether a spin loses its CPU here is the scheduler's choice, so the stall logic
    itself is checked with a fake clock above, not here."""
    from benchmarks.load import CpuLoad

    _srv, cli, q = queryable_pair
    poller = QueryPoller(q, MAX_POLL_US)  # a 100 ms window: the poller stays hot however slow the client
    assert poller.backoff is not None
    payloads = [str(i).encode() for i in range(40)]
    got: list[bytes] = []

    def client() -> None:
        for p in payloads:
            for r in cli.get(KEY, payload=p, timeout=30):
                if r.ok is not None:
                    got.append(r.ok.payload.to_bytes())

    with CpuLoad():
        th = threading.Thread(target=client, daemon=True)
        th.start()
        answered = [_answer(poller) for _ in payloads]
        th.join(60)
    assert answered == payloads and got == payloads


def test_a_zero_window_or_no_backoff_poller_has_no_backoff(queryable_pair):
    _srv, _cli, q = queryable_pair
    assert QueryPoller(q, 0).backoff is None
    assert QueryPoller(q, SERVE_POLL_US, backoff=False).backoff is None
    assert isinstance(QueryPoller(q, SERVE_POLL_US).backoff, SpinBackoff)
