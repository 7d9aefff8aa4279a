"""``Service``: what every request reaches through ``app.state.service``: the settings, the API keys, the
engine once loaded (and its model id), the session store (this process's memory, or Redis shared by
replicas), the worker pool, the metrics and the clock."""

from __future__ import annotations

import hashlib
import time

from parco.service.engine import Engine, Timings
from parco.service.keys import KeyRing
from parco.service.metrics import Metrics
from parco.service.settings import Settings
from parco.service.store import Clock, SessionStore, StoreFactory, open_store
from parco.service.workers import WorkerPool


def model_id(engine: Engine) -> str:
    """A stable id of the loaded model: its method and a digest of the graphs' sha256s."""
    m = engine.manifest
    digest = hashlib.sha256("".join(f"{r}:{e.sha256};" for r, e in sorted(m.files.items())).encode())
    return f"{m.method}-{digest.hexdigest()[:12]}"


class Service:
    """Settings, keys, the engine once loaded, sessions, workers, metrics and the clock of one app."""

    def __init__(
        self,
        settings: Settings,
        clock: Clock = time.time,
        engine: Engine | None = None,
        store: StoreFactory = open_store,
    ):
        self.settings = settings
        self.keys = KeyRing.from_settings(settings)
        """The API keys accepted (none: the service is open); a bad keys file raises ``KeyFileError``."""
        self.clock = clock
        self.engine: Engine | None = None
        self.model_id = ""
        self.load_error: str | None = None
        self.metrics = Metrics(
            sessions_active=lambda: len(self.store),
            in_flight=lambda: self.pool.in_flight,
            model_loaded=lambda: float(self.engine is not None),
        )
        self.store: SessionStore = store(settings, clock, self.metrics)
        """Where sessions live (``open_store``: Redis with ``redis_url``, else this process's memory)."""
        self.pool = WorkerPool(
            settings.workers,
            settings.max_in_flight,
            settings.retry_after_s,
            self.metrics,
            frame_threads=settings.frame_workers,
            max_frames_in_flight=settings.max_frames_in_flight,
        )
        if engine is not None:
            self.set_engine(engine)

    def set_engine(self, engine: Engine) -> None:
        self.model_id = model_id(engine)
        self.store.bind(engine, self.model_id)
        self.engine = engine

    def timings(self) -> Timings:
        """A request's timing record; each stage it records is observed by the stage metrics."""
        return Timings(lambda stage, seconds: self.metrics.stage_seconds.observe(seconds, stage=stage))


__all__ = ["Service", "model_id"]
