"""The warm-ahead of the act thread (``PolicyServer(warm_ahead_us=...)``, ``policylib serve --warm-ahead-us``):
the period learning, the inbox's wait with a timeout, and the replies, which it never changes."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from policylib.errors import ConfigError
from policylib.serve import zconfig
from policylib.serve.actwait import (
    MIN_INTERVALS,
    PERIOD_WINDOW,
    PeriodLearner,
    QueryPoller,
    WarmPoller,
    check_warm_ahead_us,
)
from policylib.serve.inbox import EMPTY, Inbox
from policylib.serve.server import PolicyServer
from policylib.spec import OBS_DIM
from tests.service_helpers import TASKS, build_library, client_for

#: Arrival times (ms) of a 50 Hz controller's acts: sub-millisecond jitter, and one act 9 ms late
#: (its successor then on its own tick).
STEADY_50HZ_MS = [
    0.0, 20.31, 40.12, 60.48, 80.09, 100.77, 120.21, 140.05, 160.62, 180.18, 200.34,
    229.41, 240.27, 260.08, 280.55, 300.13, 320.92, 340.20, 360.46, 380.11, 400.38,
]  # fmt: skip
#: Arrival times (ms) recorded at a server's act thread from a 50 Hz controller on a 2-CPU machine
#: at load 10: intervals of 11.7 to 27.1 ms, too irregular to know when the next act comes.
LOADED_50HZ_MS = [
    0.0, 20.12, 38.07, 58.34, 85.45, 100.76, 118.05, 142.51, 162.42, 180.48, 206.37,
    218.05, 239.87, 258.52, 284.76, 304.78, 318.12, 339.47, 362.07, 378.11, 402.58,
]  # fmt: skip


def _learner_fed(times_ms: list[float], **kw) -> PeriodLearner:
    learner = PeriodLearner(**kw)
    for t in times_ms:
        learner.arrived(t * 1e-3)
    return learner


def test_the_period_is_learned_from_a_steady_controller_despite_a_late_act():
    learner = PeriodLearner()
    for i, t in enumerate(STEADY_50HZ_MS):
        learner.arrived(t * 1e-3)
        if i < MIN_INTERVALS:
            assert learner.period is None and learner.due() is None  # unknown: too few intervals yet
    assert learner.period == pytest.approx(0.020, abs=0.0005)
    assert learner.due() == pytest.approx(STEADY_50HZ_MS[-1] * 1e-3 + learner.period)
    learner.reset()
    assert learner.period is None and learner.due() is None


@pytest.mark.parametrize(
    "times_ms",
    [
        LOADED_50HZ_MS,
        np.cumsum(np.random.default_rng(3).uniform(3.0, 40.0, 40)).tolist(),  # no period at all
        np.cumsum([10.0, 30.0] * 20).tolist(),  # two alternating intervals: the median agrees with neither
        np.arange(40) * 1.0,  # 1 kHz: faster than a warm-up could help
        np.arange(40) * 20_000.0,  # a 20 s "period": not a control loop
    ],
    ids=["loaded-50hz", "random", "alternating", "too-fast", "too-slow"],
)
def test_no_period_while_the_acts_are_irregular(times_ms):
    learner = _learner_fed(list(times_ms))
    assert learner.period is None and learner.due() is None


def test_a_period_is_forgotten_once_the_acts_turn_irregular():
    learner = _learner_fed(STEADY_50HZ_MS)
    assert learner.period is not None
    t, rng = STEADY_50HZ_MS[-1], np.random.default_rng(5)
    for _ in range(PERIOD_WINDOW):
        t += rng.uniform(3.0, 40.0)
        learner.arrived(t * 1e-3)
    assert learner.period is None


def test_bad_settings_are_refused():
    with pytest.raises(ConfigError, match="needs 2 <= min_intervals <= window"):
        PeriodLearner(window=4, min_intervals=8)
    with pytest.raises(ConfigError, match=r"tolerance and quorum in \(0, 1\]"):
        PeriodLearner(tolerance=0.0)
    with pytest.raises(ConfigError, match="a period range needs 0 < min <= max"):
        PeriodLearner(min_period_s=0.5, max_period_s=0.1)
    assert check_warm_ahead_us("500") == 500.0 and check_warm_ahead_us(0) == 0.0
    with pytest.raises(ConfigError, match="the warm-ahead must be between 0 and 100000 µs, got -1"):
        check_warm_ahead_us(-1)
    with pytest.raises(ConfigError, match="the warm-ahead must be a number of µs, got 'soon'"):
        check_warm_ahead_us("soon")


def test_the_inbox_waits_with_a_timeout_and_says_when_it_closed():
    inbox = Inbox(4, refuse=lambda q: None)
    assert inbox.recv(0.01) is EMPTY and inbox.recv(-1.0) is EMPTY and inbox.try_recv() is None
    inbox._put("q1")  # the queryable's callback (zenoh's thread) does this
    assert inbox.try_recv() == "q1"
    inbox._put("q2")
    inbox.close()
    assert inbox.recv(0.01) == "q2"
    assert inbox.try_recv() is None and inbox.recv(0.01) is None and inbox.recv() is None  # closed, for good


def _steady_learner(last: float, period: float = 0.02) -> PeriodLearner:
    learner = PeriodLearner()
    for k in range(MIN_INTERVALS + 2, -1, -1):
        learner.arrived(last - k * period)
    return learner


def test_the_poller_warms_once_before_a_due_act_with_the_last_request():
    inbox, warmed = Inbox(4, refuse=lambda q: None), []

    def warm(payload: bytes) -> None:
        warmed.append(payload)
        inbox._put("act")  # the act comes during the warm-up's wait for it

    learner = _steady_learner(time.perf_counter(), period=0.2)
    poller = WarmPoller(inbox, 0.0, True, 100_000.0, warm, learner)  # due in 200 ms: warm 100 ms before
    poller.answered(b"last request")
    late = threading.Timer(10.0, inbox._put, ("a late act",))  # only if this thread stalled past the due time
    late.start()
    try:
        assert poller.next() == "act" and warmed == [b"last request"] and poller.warms == 1
    finally:
        late.cancel()


@pytest.mark.parametrize("case", ["irregular", "overdue", "nothing answered yet"])
def test_the_poller_does_not_warm_without_a_due_act_to_warm_for(case):
    inbox, warmed = Inbox(4, refuse=lambda q: None), []
    now = time.perf_counter()
    if case == "irregular":
        learner = _learner_fed((np.cumsum(np.random.default_rng(1).uniform(3.0, 40.0, 20)) + now * 1e3).tolist())
    else:
        learner = _steady_learner(now - (1.0 if case == "overdue" else 0.0))
    poller = WarmPoller(inbox, 0.0, True, 15_000.0, warmed.append, learner)
    if case != "nothing answered yet":
        poller.answered(b"last request")
    timer = threading.Timer(0.05, inbox._put, ("act",))
    timer.start()
    assert poller.next() == "act" and warmed == [] and poller.warms == 0
    timer.join()
    inbox.close()
    assert poller.next() is None  # closed: the act thread ends


def test_a_warm_ahead_needs_a_robot_of_its_own_act_thread(tmp_path):
    with pytest.raises(ConfigError, match="a batched act thread .* has none"):
        PolicyServer(tmp_path / "store", robots=["w1", "w2"], warm_ahead_us=500)
    with pytest.raises(ConfigError, match="the warm-ahead must be between 0 and 100000 µs"):
        PolicyServer(tmp_path / "store", robot="w1", warm_ahead_us=1e9)


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    return build_library(tmp_path_factory.mktemp("warm-lib"))


def _paced(clients, obs: np.ndarray, period_s: float, intervals: np.ndarray | None = None):
    """One act per observation to every client, sent on ticks ``period_s`` apart (or ``intervals``)."""
    replies: list[list] = [[] for _ in clients]
    tick = time.perf_counter()
    for i, o in enumerate(obs):
        now = time.perf_counter()
        if tick > now:
            time.sleep(tick - now)
        for c, out in zip(clients, replies, strict=True):
            out.append(c.act(o, seq=i))
        tick += period_s if intervals is None else intervals[i]
    return replies


def _same(a, b) -> None:
    assert [r.action.tobytes() for r in a] == [r.action.tobytes() for r in b]
    assert [(r.task, r.adapter, r.seq) for r in a] == [(r.task, r.adapter, r.seq) for r in b]


def test_warm_ahead_warms_at_a_steady_rate_never_changes_a_reply_and_stops_when_irregular(lib):
    endpoints = [zconfig.tcp_endpoint(zconfig.free_port()) for _ in range(2)]
    configs = [zconfig.server_config(listen=[e]) for e in endpoints]
    rng = np.random.default_rng(0)
    with (
        PolicyServer(lib.store_dir, robot="warm", config=configs[0], task=TASKS[1], warm_ahead_us=2000) as warm,
        PolicyServer(lib.store_dir, robot="plain", config=configs[1], task=TASKS[1]) as plain,
        client_for(endpoints[0], "warm") as cw,
        client_for(endpoints[1], "plain") as cp,
    ):
        for server, c in ((warm, cw), (plain, cp)):
            c.wait_ready(timeout=30)
            assert server.services()[0].runtime.settle(30)  # both serve the folded copy from the first act
        poller = warm.service("warm").act_poller
        assert isinstance(poller, WarmPoller) and isinstance(plain.service("plain").act_poller, QueryPoller)
        # A learner that tolerates a loaded test machine's jitter (the act thread reads it at each act).
        poller.learner = PeriodLearner(tolerance=0.5, quorum=0.5)
        steady: list[list] = [[], []]
        while poller.warms < 3 and len(steady[0]) < 400:  # 100 Hz until it has warmed (a few dozen acts)
            batch = _paced([cw, cp], rng.normal(0, 1, (20, OBS_DIM)).astype(np.float32), 0.01)
            for out, got in zip(steady, batch, strict=True):
                out.extend(got)
        assert poller.warms >= 3, f"no warm-up in {len(steady[0])} acts at 100 Hz"
        _same(*steady)
        assert all(r.task == TASKS[1] and r.adapter == lib.adapters[TASKS[1]] for r in steady[0])
        poller.learner = PeriodLearner()  # the product's learner from here on
        time.sleep(0.2)  # past the act the thread may still be waiting to warm for (the old learner's period)
        warms = poller.warms
        irregular = np.tile([0.003, 0.060], PERIOD_WINDOW)  # a median that no interval comes near
        obs = rng.normal(0, 1, (2 * PERIOD_WINDOW, OBS_DIM)).astype(np.float32)
        replies = _paced([cw, cp], obs, 0.0, irregular)
        assert poller.warms == warms and poller.learner.period is None  # no warm-up while irregular
        _same(*replies)
