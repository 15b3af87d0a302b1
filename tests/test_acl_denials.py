"""``--log-denials``: what zenoh's access control drops is said in the enforcing process's log.

The end-to-end test runs ``policylib secure router DIR --log-denials`` (a real router with the
fleet's mTLS and per-robot ACL) and sends it, with r2's controller certificate, queries and puts
that the ACL denies and one that it allows.
"""

from __future__ import annotations

import logging

import pytest
import zenoh
from fleet_helpers import policylib_proc, policylib_run, wait_for_log
from service_helpers import stop_server

from policylib.serve import zconfig
from policylib.serve.acllog import Denial, DenialLog, TraceReader

DENIED_QUERY = (
    "\x1b[2m2026-12-25T12:57:33.134910Z\x1b[0m \x1b[35mTRACE\x1b[0m rx-1 ThreadId(09) "
    "\x1b[2mzenoh::net::routing::interceptor::access_control\x1b[0m\x1b[2m:\x1b[0m 63515cf78e8aae3a on "
    "Interface(lo)+CertCommonName(r2-controller)+Transport(Tls)+63515cf78e8aae3a is unauthorized to "
    "Query (ingress) on policylib/r1/act\n"
)
ALLOWED = (
    "2026-12-25T12:57:44.022627Z TRACE rx-1 ThreadId(09) zenoh::net::routing::interceptor::access_control: "
    "50e6 on Interface(lo)+CertCommonName(r2-controller)+Transport(Tls)+50e6 is authorized to Query (ingress) "
    "on policylib/r2/act"
)
NO_CN = (
    "2026-12-25T12:57:44.024109Z TRACE rx-0 zenoh::net::routing::interceptor::access_control: 50e6 on "
    "Interface(lo)+Transport(Tcp)+50e6 is unauthorized to Put (ingress) on policylib/r1/whatever"
)


CACHING = [
    "2026-12-25T13:00:29.120Z TRACE rx-2 ThreadId(07) zenoh::net::routing::interceptor::access_control: "
    "ACL (ingress): caching permissions for `policylib` ...",
    *(
        "2026-12-25T13:00:29.120Z TRACE rx-2 ThreadId(07) zenoh::net::routing::interceptor::access_control: "
        f"77aa on Interface(lo)+CertCommonName(robot0-trainer)+Transport(Tls)+77aa is unauthorized to {m} on policylib"
        for m in ("Query (ingress)", "Put (ingress)", "Declare/Undeclare Subscriber (ingress)")
    ),
]
CACHED = (
    "2026-12-25T13:00:48.900Z TRACE rx-1 ThreadId(09) zenoh::net::routing::interceptor::access_control: "
    "Using cached result: 77aa is unauthorized to Query (ingress) on policylib"
)


def test_a_denial_line_is_read_with_its_certificate_name_message_and_key():
    reader = TraceReader()
    assert reader.feed(DENIED_QUERY) == Denial("r2-controller", "Query (ingress)", "policylib/r1/act")
    assert reader.feed(NO_CN) == Denial("Interface(lo)+Transport(Tcp)+50e6", "Put (ingress)", "policylib/r1/whatever")


def test_the_decisions_that_fill_a_cache_drop_nothing_and_a_cached_denial_is_named():
    reader = TraceReader()
    assert [reader.feed(line) for line in CACHING] == [None] * len(CACHING)
    assert reader.feed(CACHED) == Denial("robot0-trainer", "Query (ingress)", "policylib")
    assert reader.feed(CACHED.replace("77aa", "99bb")) == Denial("99bb", "Query (ingress)", "policylib")


@pytest.mark.parametrize("line", [ALLOWED, "zenoh::net::runtime: Using ZID: 6345", "", "is unauthorized to"])
def test_allowed_decisions_and_other_lines_are_no_denial(line):
    assert TraceReader().feed(line) is None


def test_a_repeated_denial_is_counted_within_the_window_and_said_after_it(caplog):
    log = DenialLog(window_s=10.0)
    d = Denial("r2-controller", "Query (ingress)", "policylib/r1/act")
    other = Denial("trainer", "Query (ingress)", "policylib/r1/act")
    with caplog.at_level(logging.WARNING, logger="policylib.serve.acllog"):
        for t in (0.0, 1.0, 2.0, 9.9):
            log.note(d, now=t)
        log.note(other, now=3.0)
        log.note(d, now=10.5)
    said = [r.getMessage() for r in caplog.records]
    assert said == [
        "access control denied r2-controller: Query (ingress) on policylib/r1/act",
        "access control denied trainer: Query (ingress) on policylib/r1/act",
        "access control denied r2-controller: Query (ingress) on policylib/r1/act"
        " (and 3 more times since the last such line)",
    ]
    assert log.denials == 6


def test_the_router_logs_what_its_acl_denies_and_not_what_it_allows(tmp_path):
    pki, port = tmp_path / "pki", zconfig.free_port()
    init = policylib_run("secure", "init", str(pki), "--robot", "r1", "--robot", "r2",
                         "--router", "127.0.0.1", "--port", str(port))  # fmt: skip
    assert init.returncode == 0, init.stderr
    log = tmp_path / "router.log"
    router = policylib_proc("secure", "router", str(pki), "--log-denials", log=log)
    try:
        wait_for_log(log, "router serving", router)
        assert "logging zenoh's access-control denials" in log.read_text()
        session = zenoh.open(zconfig.client_config(config_file=str(pki / "r2-controller.json5")))
        try:
            assert list(session.get("policylib/r2/act", payload=b"{}", timeout=0.5)) == []  # allowed; no robot
            for _ in range(4):
                assert list(session.get("policylib/r1/act", payload=b"{}", timeout=0.5)) == []  # denied
            session.put("policylib/r1/events/server", b"forged")  # denied
            wait_for_log(
                log, "access control denied r2-controller: Put (ingress) on policylib/r1/events/server", router
            )
        finally:
            session.close()
    finally:
        stop_server(router)
    text = log.read_text()
    assert "access control denied r2-controller: Query (ingress) on policylib/r1/act\n" in text
    assert "access control denied r2-controller: Query (ingress) on policylib/r1/act (and 3 more times" in text
    assert "is authorized to" not in text and "is unauthorized to" not in text  # the raw trace is not passed on
    assert "policylib/r2/act" not in text  # the allowed query is not logged


def test_a_flood_of_distinct_denials_keeps_a_bounded_memory_and_says_the_forgotten_repeats(caplog, monkeypatch):
    from policylib.serve import acllog

    monkeypatch.setattr(acllog, "MAX_TRACKED", 3)
    log = DenialLog(window_s=10.0)
    first = Denial("r2-controller", "Query (ingress)", "policylib/r1/k0")
    with caplog.at_level(logging.WARNING, logger="policylib.serve.acllog"):
        log.note(first, now=0.0)
        log.note(first, now=1.0)  # a repeat, counted
        for i in range(1, 6):
            log.note(Denial("r2-controller", "Query (ingress)", f"policylib/r1/k{i}"), now=2.0)
    assert len(log._seen) == 3
    said = [r.getMessage() for r in caplog.records]
    assert said[3] == (  # k0, k1, k2, then k3 pushes k0 out
        "access control denied r2-controller: Query (ingress) on policylib/r1/k0 (and 1 more times since the last such line)"
    )
    assert len(said) == 7  # k0, k1..k5, and k0's repeat when it was forgotten


def test_the_reader_keeps_a_bounded_table_of_senders(monkeypatch):
    from policylib.serve import acllog

    monkeypatch.setattr(acllog, "MAX_TRACKED", 2)
    reader = TraceReader()
    for zid in ("aa01", "aa02", "aa03"):
        reader.feed(DENIED_QUERY.replace("63515cf78e8aae3a", zid))
    assert list(reader.subjects) == ["aa02", "aa03"]
