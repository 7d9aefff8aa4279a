"""Prometheus metrics in the text exposition format (0.0.4), written by hand: a few counters, gauges
and histograms are all the service needs, and they are cheaper than a dependency.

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
"""

from __future__ import annotations

import bisect
import threading
from collections.abc import Callable

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
Labels = tuple[tuple[str, str], ...]


def _fmt_labels(labels: Labels, extra: tuple[tuple[str, str], ...] = ()) -> str:
    items = labels + extra
    if not items:
        return ""
    esc = [(k, v.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')) for k, v in items]
    return "{" + ",".join(f'{k}="{v}"' for k, v in esc) + "}"


def _fmt_value(v: float) -> str:
    if v == float("inf"):
        return "+Inf"
    return repr(float(v)) if not float(v).is_integer() else str(int(v))


class _Metric:
    kind = ""

    def __init__(self, name: str, help: str):
        self.name, self.help = name, help
        self._lock = threading.Lock()

    def header(self) -> list[str]:
        return [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} {self.kind}"]


class Counter(_Metric):
    kind = "counter"

    def __init__(self, name: str, help: str):
        super().__init__(name, help)
        self._values: dict[Labels, float] = {}

    def inc(self, amount: float = 1.0, **labels: str) -> None:
        key = tuple(sorted((k, str(v)) for k, v in labels.items()))
        with self._lock:
            self._values[key] = self._values.get(key, 0.0) + amount

    def value(self, **labels: str) -> float:
        return self._values.get(tuple(sorted((k, str(v)) for k, v in labels.items())), 0.0)

    def render(self) -> list[str]:
        with self._lock:
            items = sorted(self._values.items())
        return self.header() + [f"{self.name}{_fmt_labels(k)} {_fmt_value(v)}" for k, v in items]


class Gauge(_Metric):
    """A value read at scrape time from a callable (sessions, in-flight requests, readiness)."""

    kind = "gauge"

    def __init__(self, name: str, help: str, read: Callable[[], float]):
        super().__init__(name, help)
        self.read = read

    def render(self) -> list[str]:
        return [*self.header(), f"{self.name} {_fmt_value(self.read())}"]


class Histogram(_Metric):
    kind = "histogram"

    def __init__(self, name: str, help: str, buckets: tuple[float, ...] = LATENCY_BUCKETS):
        super().__init__(name, help)
        self.buckets = tuple(buckets)
        self._series: dict[Labels, list] = {}  # labels -> [bucket counts..., sum, count]

    def observe(self, value: float, **labels: str) -> None:
        key = tuple(sorted((k, str(v)) for k, v in labels.items()))
        i = bisect.bisect_left(self.buckets, value)
        with self._lock:
            s = self._series.setdefault(key, [0] * len(self.buckets) + [0.0, 0])
            if i < len(self.buckets):
                s[i] += 1
            s[-2] += value
            s[-1] += 1

    def count(self, **labels: str) -> int:
        s = self._series.get(tuple(sorted((k, str(v)) for k, v in labels.items())))
        return 0 if s is None else int(s[-1])

    def render(self) -> list[str]:
        with self._lock:
            items = sorted((k, list(v)) for k, v in self._series.items())
        lines = self.header()
        for labels, s in items:
            cum = 0
            for b, c in zip(self.buckets, s[: len(self.buckets)], strict=True):
                cum += c
                lines.append(f"{self.name}_bucket{_fmt_labels(labels, (('le', _fmt_value(b)),))} {cum}")
            lines.append(f"{self.name}_bucket{_fmt_labels(labels, (('le', '+Inf'),))} {s[-1]}")
            lines.append(f"{self.name}_sum{_fmt_labels(labels)} {_fmt_value(s[-2])}")
            lines.append(f"{self.name}_count{_fmt_labels(labels)} {s[-1]}")
        return lines


class Metrics:
    """The service's metrics; gauges read live state through the callables they are given."""

    def __init__(
        self,
        sessions_active: Callable[[], float] = lambda: 0,
        in_flight: Callable[[], float] = lambda: 0,
        model_loaded: Callable[[], float] = lambda: 0,
    ):
        self.requests = Counter(
            "parco_requests_total", "HTTP requests answered, by route, method and status."
        )
        self.request_seconds = Histogram("parco_request_seconds", "Wall time per HTTP request, seconds.")
        self.stage_seconds = Histogram("parco_stage_seconds", "Time per processing stage, seconds.")
        self.frames = Counter(
            "parco_frames_total", "Frames pushed, by result (accepted, replayed, stale, rejected)."
        )
        self.sessions_created = Counter("parco_sessions_created_total", "Sessions created.")
        self.sessions_ended = Counter(
            "parco_sessions_ended_total",
            "Sessions ended, by reason (idle_timeout, max_lifetime, evicted, deleted).",
        )
        self.rejected = Counter(
            "parco_rejected_total", "Requests refused for load: busy (503), session_busy (429)."
        )
        self._all: list[_Metric] = [
            self.requests,
            self.request_seconds,
            self.stage_seconds,
            self.frames,
            Gauge("parco_sessions_active", "Live sessions.", sessions_active),
            self.sessions_created,
            self.sessions_ended,
            Gauge("parco_requests_in_flight", "Requests admitted and not yet answered.", in_flight),
            self.rejected,
            Gauge("parco_model_loaded", "1 once the model is loaded and the service is ready.", model_loaded),
        ]

    def render(self) -> str:
        return "\n".join(line for m in self._all for line in m.render()) + "\n"


CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"

__all__ = ["CONTENT_TYPE", "LATENCY_BUCKETS", "Counter", "Gauge", "Histogram", "Metrics"]
