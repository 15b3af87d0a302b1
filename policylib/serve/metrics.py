"""Prometheus metrics of a policy server (``policylib serve --metrics-port PORT``).

:class:`ServerMetrics` serves the Prometheus/OpenMetrics text format over HTTP with
``prometheus_client``, one series per robot (label ``robot``):

``policylib_act_latency_seconds`` (histogram)
    the server-side time of each successful act, receipt to reply.
``policylib_requests_total{endpoint, outcome}`` (counter)
    requests answered per endpoint (``act``, ``select``, ``status``, ``adapters/add``: the pushes)
    by outcome (``ok``, ``error``).
``policylib_errors_total{code}`` (counter)
    error replies by wire code (docs/protocol.md).
``policylib_adapter_cache_bytes``, ``policylib_adapter_cache_adapters`` (gauges)
    the adapter cache of the process (every robot shares it).
``policylib_select_cache_total{result}`` (counter)
    selects whose adapter was already in the cache (``hit``) or was read from the store (``miss``).
``policylib_active_adapter_info{task, adapter, base}`` (info)
    the active task and its adapter's digest.
``policylib_up_seconds`` (gauge)
    time since the server started serving.

The serving threads are not slowed down: the counters are the server's own, read at scrape
time, and the act times are taken from each robot's ring of recent act times
(:attr:`RobotService._act_times`) by a drain thread every :data:`DRAIN_S` seconds, so the
histogram holds every act as long as a robot makes fewer than
``ACT_TIMES / DRAIN_S`` acts per second (beyond that the overwritten ones are counted in
``policylib_act_latency_dropped_total``). Select cache hits come from the robots' events
(:meth:`observe_event`).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Mapping
from typing import Any

import numpy as np

from policylib.errors import ConfigError, NetworkError
from policylib.serve.protocol import ACT

logger = logging.getLogger(__name__)

__all__ = ["LATENCY_BUCKETS_S", "DRAIN_S", "ServerMetrics"]

#: Upper bounds (s) of the act latency histogram's buckets: 25 µs to 100 ms.
LATENCY_BUCKETS_S = (25e-6, 50e-6, 100e-6, 200e-6, 500e-6, 1e-3, 2e-3, 5e-3, 10e-3, 25e-3, 50e-3, 100e-3)
#: Seconds between two drains of the act-time rings into the histograms.
DRAIN_S = 0.25


class _Latency:
    """One robot's cumulative act latency histogram, filled from its ring of act times."""

    def __init__(self) -> None:
        self.seen = 0  # acts whose time was taken from the ring (or dropped)
        self.buckets = np.zeros(len(LATENCY_BUCKETS_S) + 1, np.int64)  # per bucket, +Inf last
        self.total_s = 0.0
        self.dropped = 0
        self.last_served = -1  # the robot's act count at the previous drain

    def drain(self, ring: np.ndarray, served: int, final: bool) -> None:
        """Take the act times of acts ``seen .. served`` from ``ring`` (the last one only when
        ``final``: its time is written just after the act is counted)."""
        upto = served if final else served - 1
        if upto <= self.seen:
            return
        size = len(ring)
        if upto - self.seen > size:
            self.dropped += upto - self.seen - size
            self.seen = upto - size
        idx = np.arange(self.seen, upto) % size
        times = ring[idx]
        self.buckets += np.bincount(np.searchsorted(LATENCY_BUCKETS_S, times), minlength=len(self.buckets))
        self.total_s += float(times.sum())
        self.seen = upto


class ServerMetrics:
    """The metrics of one :class:`~policylib.serve.server.PolicyServer`, served on ``port``.

    :param server: the server (any number of robots).
    :param port: TCP port of the HTTP endpoint (``/metrics``; ``0``: a free port, see :attr:`port`).
    :param addr: address to listen on (default: every interface, as Prometheus scrapes from another host).
    """

    def __init__(self, server: Any, port: int, addr: str = "0.0.0.0") -> None:
        if not 0 <= int(port) <= 65535:
            raise ConfigError(f"--metrics-port {port}: not a TCP port (0-65535)")
        self.server = server
        self.addr, self.requested_port = addr, int(port)
        self.port: int | None = None
        self._latency = {r: _Latency() for r in server.robots}
        self._cache = {r: {"hit": 0, "miss": 0} for r in server.robots}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._httpd: Any = None
        self._thread: threading.Thread | None = None
        self._drainer = threading.Thread(target=self._drain_loop, name="policylib-metrics", daemon=True)

    # -- hooks ---------------------------------------------------------------------------
    def observe_event(self, robot: str, event: str, fields: Mapping[str, Any]) -> None:
        """Count what an event says (a robot's select, cache hit or miss); called by the robot's publisher."""
        if event == "task_selected" and robot in self._cache:
            with self._lock:
                self._cache[robot]["hit" if fields.get("cached") else "miss"] += 1

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> ServerMetrics:
        """Start the HTTP endpoint and the drain thread.

        :raises NetworkError: the port cannot be bound (one line naming it).
        """
        from prometheus_client import CollectorRegistry, start_http_server

        registry = CollectorRegistry(auto_describe=False)
        registry.register(self)
        try:
            self._httpd, self._thread = start_http_server(self.requested_port, addr=self.addr, registry=registry)
        except OSError as e:
            raise NetworkError(
                f"--metrics-port {self.requested_port}: cannot listen on {self.addr}:{self.requested_port} "
                f"({e.strerror or e}); choose another port"
            ) from None
        self.port = int(self._httpd.server_address[1])
        self._drainer.start()
        logger.info("Prometheus metrics on http://%s:%d/metrics", self.addr, self.port)
        return self

    def close(self) -> None:
        """Stop the HTTP endpoint and the drain thread."""
        self._stop.set()
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
        if self._drainer.is_alive():
            self._drainer.join(timeout=2)

    def _drain_loop(self) -> None:
        while not self._stop.wait(DRAIN_S):
            self.drain()

    def drain(self, final: bool = False) -> None:
        """Move the act times of every robot's new acts into its histogram."""
        with self._lock:
            for svc in self.server.services():
                lat = self._latency[svc.robot]
                served = svc.served[ACT]
                # an idle robot's last act has had a whole drain period to write its time
                lat.drain(svc._act_times, served, final or served == lat.last_served)
                lat.last_served = served

    # -- the collector (prometheus_client calls collect() at each scrape) --------------------
    def collect(self):
        """The metric families of every robot (the :class:`prometheus_client.registry.Collector` protocol)."""
        from prometheus_client.core import (
            CounterMetricFamily,
            GaugeMetricFamily,
            HistogramMetricFamily,
            InfoMetricFamily,
        )

        self.drain()
        lat = HistogramMetricFamily("policylib_act_latency_seconds", "Server-side time per act.", labels=["robot"])
        dropped = CounterMetricFamily(
            "policylib_act_latency_dropped", "Acts whose time was overwritten before a drain.", labels=["robot"]
        )
        req = CounterMetricFamily(
            "policylib_requests", "Requests answered, by endpoint and outcome.", labels=["robot", "endpoint", "outcome"]
        )
        codes = CounterMetricFamily("policylib_errors", "Error replies by wire code.", labels=["robot", "code"])
        hits = CounterMetricFamily(
            "policylib_select_cache", "Selects by adapter cache result (hit, miss).", labels=["robot", "result"]
        )
        info = InfoMetricFamily("policylib_active_adapter", "The active task and adapter.", labels=["robot"])
        up = GaugeMetricFamily("policylib_up_seconds", "Seconds since the server started serving.", labels=["robot"])
        with self._lock:
            for svc in self.server.services():
                r = svc.robot
                h = self._latency[r]
                cum = np.cumsum(h.buckets)
                bounds = [f"{b:g}" for b in LATENCY_BUCKETS_S] + ["+Inf"]
                lat.add_metric([r], list(zip(bounds, (int(c) for c in cum), strict=True)), h.total_s)
                dropped.add_metric([r], h.dropped)
                for result, n in self._cache[r].items():
                    hits.add_metric([r, result], n)
                for ep in svc.served:
                    req.add_metric([r, ep, "ok"], svc.served[ep])
                    req.add_metric([r, ep, "error"], svc.errors[ep])
                with svc._codes_lock:
                    by_code = dict(svc._codes)
                for code, n in sorted(by_code.items()):
                    codes.add_metric([r, code], n)
                active = svc.runtime.active
                task, adapter = (active.task, active.digest) if active else ("", "")
                info.add_metric([r], {"task": task, "adapter": adapter, "base": str(svc.runtime.fleet.base_digest)})
                up.add_metric([r], self.server.uptime_s())
        fleet = self.server.fleet
        size = GaugeMetricFamily("policylib_adapter_cache_bytes", "Bytes of the adapter cache.", fleet.cache_nbytes())
        count = GaugeMetricFamily("policylib_adapter_cache_adapters", "Adapters in the cache.", len(fleet.cached()))
        return [lat, dropped, req, codes, hits, info, up, size, count]
