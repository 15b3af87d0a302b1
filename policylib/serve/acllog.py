"""Zenoh's access-control denials as policylib log records (``--log-denials``).

Zenoh decides each message against the ACL of the session that enforces it (a router, or a
server whose config has ``access_control``) and traces every decision, allowed or denied, at
``trace`` level on the process's standard output. :class:`DenialLog` turns that trace on for
the access-control module only, reads the process's standard output through a pipe, drops the
allowed decisions, logs each denial as a warning (one line per subject, message and key in each
:data:`REPEAT_WINDOW_S`, with the count of the repeats), and passes every other line through.

Tracing every decision costs the enforcing process a formatted line per message, so it is off
by default: turn it on to find out why a role gets no answer. ``RUST_LOG``, when set, replaces
the trace filter (zenoh reads it first).
"""

from __future__ import annotations

import logging
import os
import re
import sys
import threading
import time
from dataclasses import dataclass

import zenoh

logger = logging.getLogger(__name__)

__all__ = ["REPEAT_WINDOW_S", "Denial", "DenialLog", "TraceReader"]

#: Seconds during which the same denial is counted, not logged again.
REPEAT_WINDOW_S = 10.0
#: The most senders and denials kept (a peer denied on ever new keys cannot grow them without bound).
MAX_TRACKED = 4096
#: The trace filter: zenoh's warnings, and every decision of its access-control interceptor.
TRACE_FILTER = "warn,zenoh::net::routing::interceptor::access_control=trace"

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_THREAD = re.compile(r"ThreadId\((\d+)\)")
_CACHING = re.compile(r"access_control: ACL \((?:in|e)gress\): caching permissions for `(?P<key>[^`]*)`")
_DECISION = re.compile(
    r"access_control: (?P<cached>Using cached result: )?(?P<zid>[0-9a-f]+)(?: on (?P<subject>\S+))? "
    r"is (?P<verdict>un)?authorized to (?P<what>.+) on (?P<key>\S+)$"
)
_CN = re.compile(r"CertCommonName\(([^)]*)\)")


@dataclass(frozen=True)
class Denial:
    """One message that zenoh's ACL dropped.

    :param subject: who sent it: its certificate's common name, else zenoh's subject description
        (or its zenoh id, before any decision named the subject).
    :param message: what it was, with its flow (``Query (ingress)``, ``Put (egress)``, ...).
    :param key: its key expression.
    """

    subject: str
    message: str
    key: str


class TraceReader:
    """Tells the denials of dropped messages apart in zenoh's access-control trace.

    When a key expression is declared, zenoh decides every message type on it at once and
    caches the result (``caching permissions for `KEY` ...`` and one decision line each, on
    that thread): those lines drop nothing. A message later decided from the cache is traced
    with its sender's zenoh id only; the reader names the sender from the decisions it saw.
    """

    def __init__(self) -> None:
        self.subjects: dict[str, str] = {}  # zenoh id -> subject
        self._caching: dict[str, str] = {}  # thread -> the key whose permissions it is caching

    def feed(self, line: str) -> Denial | None:
        """The denial that one line of the trace reports, or ``None`` (anything else)."""
        line = _ANSI.sub("", line).rstrip()
        thread = _THREAD.search(line)
        tid = thread[1] if thread else ""
        caching = _CACHING.search(line)
        if caching is not None:
            self._caching[tid] = caching["key"]
            return None
        m = _DECISION.search(line)
        if m is None:
            return None
        if m["subject"] is not None:
            cn = _CN.search(m["subject"])
            if len(self.subjects) >= MAX_TRACKED and m["zid"] not in self.subjects:
                del self.subjects[next(iter(self.subjects))]  # the oldest
            self.subjects[m["zid"]] = cn[1] if cn else m["subject"]
        if not m["cached"] and self._caching.get(tid) == m["key"]:
            return None  # a cache being filled, not a message
        self._caching.pop(tid, None)
        if m["verdict"] is None:
            return None
        return Denial(self.subjects.get(m["zid"], m["zid"]), m["what"], m["key"].strip('"'))


class DenialLog:
    """Reads the process's standard output for zenoh's ACL decisions, from :meth:`start` to :meth:`stop`.

    :param window_s: seconds during which a repeated denial is counted, not logged again.
    """

    def __init__(self, window_s: float = REPEAT_WINDOW_S) -> None:
        self.window_s = float(window_s)
        self.denials = 0
        self._seen: dict[Denial, tuple[float, int]] = {}  # last logged at, repeats since
        self._trace = TraceReader()
        self._out: int | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> DenialLog:
        """Route standard output through the reader and turn zenoh's access-control trace on.

        Call it before the first zenoh session opens; zenoh's trace is set once per process.
        """
        read, write = os.pipe()
        self._out = os.dup(1)
        os.dup2(write, 1)
        os.close(write)
        self._thread = threading.Thread(target=self._read, args=(read,), name="acl-denials", daemon=True)
        self._thread.start()
        zenoh.init_log_from_env_or(TRACE_FILTER)
        logger.info("logging zenoh's access-control denials (each decision is traced: off unless asked)")
        return self

    def stop(self) -> None:
        """Give standard output back and log the repeats not yet said."""
        if self._out is None:
            return
        sys.stdout.flush()
        os.dup2(self._out, 1)  # the pipe's last writer goes: the reader sees its end
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        os.close(self._out)
        self._out = None
        for denial, (_, repeats) in self._seen.items():
            self._warn(denial, repeats, final=True)

    def __enter__(self) -> DenialLog:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _read(self, fd: int) -> None:
        with os.fdopen(fd, "rb") as pipe:
            for raw in pipe:
                line = raw.decode("utf-8", "replace")
                if "access_control" not in line:
                    os.write(self._out or 2, raw)
                    continue
                denial = self._trace.feed(line)
                if denial is not None:
                    self.note(denial)

    def note(self, denial: Denial, now: float | None = None) -> None:
        """Count ``denial``; log it unless it was logged less than ``window_s`` ago."""
        now = time.monotonic() if now is None else now
        self.denials += 1
        last, repeats = self._seen.get(denial, (None, 0))
        if last is not None and now - last < self.window_s:
            self._seen[denial] = (last, repeats + 1)
            return
        if last is None and len(self._seen) >= MAX_TRACKED:
            oldest = next(iter(self._seen))
            self._warn(oldest, self._seen.pop(oldest)[1], final=True)  # its repeats said before it goes
        self._seen[denial] = (now, 0)
        self._warn(denial, repeats)

    def _warn(self, denial: Denial, repeats: int, final: bool = False) -> None:
        if final and not repeats:
            return
        more = f" (and {repeats} more times since the last such line)" if repeats else ""
        logger.warning("access control denied %s: %s on %s%s", denial.subject, denial.message, denial.key, more)
