"""Prometheus metrics of one service process, kept by prometheus-client in a registry of the app's own
(tests build many apps in one process) and written in the text exposition format 0.0.4.

    parco_requests_total{route, method, status}    requests answered
    parco_request_seconds{route, method}           wall time per request (histogram)
    parco_stage_seconds{stage}                     parse, encode, aggregate, mesh, serialize, sdf_grid,
                                                   query, reconstruct (histogram)
    parco_frames_total{result}                     accepted, replayed, stale, rejected
    parco_sessions_active                          live sessions (gauge)
    parco_sessions_created_total
    parco_sessions_ended_total{reason}             idle_timeout, max_lifetime, evicted, deleted
    parco_requests_in_flight                       admitted requests (gauge)
    parco_rejected_total{reason}                   busy (503), session_busy (429)
    parco_model_loaded                             1 once the model is loaded (gauge)

Every label takes a bounded set of values: ``route`` is the matched route's template (``/v1/sessions/
{session_id}/frames``, or ``unmatched``), never the raw path; ``method`` is one of ``METHODS`` or
``other``; the rest are fixed words and HTTP status codes.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import prometheus_client
from prometheus_client import CollectorRegistry
from prometheus_client.metrics import MetricWrapperBase
from prometheus_client.metrics_core import Metric
from prometheus_client.registry import Collector

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
"""Histogram bucket upper bounds, seconds (+Inf is added)."""
METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS", "GRPC"})
"""HTTP methods counted by name, and ``GRPC`` for the gRPC front-end's calls (whose ``route`` is the
full method name and ``status`` the status code's name); any other becomes ``method="other"``, so a
client cannot grow the series."""
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
"""The media type of what ``generate_latest`` writes (prometheus-client 0.22+ calls it
``CONTENT_TYPE_PLAIN_0_0_4``; its ``CONTENT_TYPE_LATEST`` has moved on to 1.0.0)."""


def _bounded(labels: dict[str, object]) -> dict[str, str]:
    out = {k: str(v) for k, v in labels.items()}
    if "method" in out and out["method"] not in METHODS:
        out["method"] = "other"
    return out


class _Labelled:
    """A prometheus-client counter or histogram called with its labels as keywords:
    ``rejected.inc(reason="busy")``, ``stage_seconds.observe(0.02, stage="mesh")``."""

    def __init__(self, metric: MetricWrapperBase, registry: CollectorRegistry, sample: str):
        self.metric, self.registry, self.sample = metric, registry, sample

    def _child(self, labels: dict[str, object]) -> MetricWrapperBase:
        return self.metric.labels(**_bounded(labels)) if labels else self.metric

    def inc(self, amount: float = 1.0, **labels: object) -> None:
        self._child(labels).inc(amount)

    def observe(self, value: float, **labels: object) -> None:
        self._child(labels).observe(value)

    def value(self, **labels: object) -> float:
        """The counter's value (a histogram's count) for these labels; 0 if never touched."""
        return self.registry.get_sample_value(self.sample, _bounded(labels)) or 0.0

    def count(self, **labels: object) -> int:
        return int(self.value(**labels))


class _WithoutCreated(Collector):
    """The registry less its ``*_created`` samples: OpenMetrics start times the text format did not carry
    here before (prometheus-client's switch for them, ``disable_created_metrics``, is process-wide)."""

    def __init__(self, registry: CollectorRegistry):
        self.registry = registry

    def collect(self) -> Iterator[Metric]:
        for family in self.registry.collect():
            family.samples = [s for s in family.samples if s.name != family.name + "_created"]
            yield family


class Metrics:
    """The service's metrics; gauges read live state through the callables they are given."""

    def __init__(
        self,
        sessions_active: Callable[[], float] = lambda: 0,
        in_flight: Callable[[], float] = lambda: 0,
        model_loaded: Callable[[], float] = lambda: 0,
    ):
        self.registry = reg = CollectorRegistry()

        def counter(name: str, help: str, *labels: str) -> _Labelled:
            return _Labelled(prometheus_client.Counter(name, help, labels, registry=reg), reg, name)

        def histogram(name: str, help: str, *labels: str) -> _Labelled:
            metric = prometheus_client.Histogram(name, help, labels, registry=reg, buckets=LATENCY_BUCKETS)
            return _Labelled(metric, reg, name + "_count")

        def gauge(name: str, help: str, read: Callable[[], float]) -> None:
            prometheus_client.Gauge(name, help, registry=reg).set_function(read)

        self.requests = counter(
            "parco_requests_total",
            "HTTP requests answered, by route, method and status.",
            *("route", "method", "status"),
        )
        self.request_seconds = histogram(
            "parco_request_seconds", "Wall time per HTTP request, seconds.", "route", "method"
        )
        self.stage_seconds = histogram("parco_stage_seconds", "Time per processing stage, seconds.", "stage")
        self.frames = counter(
            "parco_frames_total", "Frames pushed, by result (accepted, replayed, stale, rejected).", "result"
        )
        gauge("parco_sessions_active", "Live sessions.", sessions_active)
        self.sessions_created = counter("parco_sessions_created_total", "Sessions created.")
        self.sessions_ended = counter(
            "parco_sessions_ended_total",
            "Sessions ended, by reason (idle_timeout, max_lifetime, evicted, deleted).",
            "reason",
        )
        gauge("parco_requests_in_flight", "Requests admitted and not yet answered.", in_flight)
        self.rejected = counter(
            "parco_rejected_total", "Requests refused for load: busy (503), session_busy (429).", "reason"
        )
        gauge("parco_model_loaded", "1 once the model is loaded and the service is ready.", model_loaded)
        self._exposed = _WithoutCreated(reg)

    def render(self) -> str:
        """The exposition text (format 0.0.4) of every metric."""
        return prometheus_client.generate_latest(self._exposed).decode("utf-8")


__all__ = ["CONTENT_TYPE", "LATENCY_BUCKETS", "METHODS", "Metrics"]
