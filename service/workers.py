"""The worker pool: a fixed number of inference threads (numpy and onnxruntime release the GIL, so
different sessions run at once) behind a bounded admission counter. Past ``max_in_flight`` admitted
requests the service answers 503 with ``Retry-After`` instead of queueing without bound. A request is
admitted once its body is in (``parco.service.work.Work``), so slow uploads hold no slot.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
from collections.abc import AsyncIterator, Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

from parco.service.errors import overloaded
from parco.service.metrics import Metrics

T = TypeVar("T")


class WorkerPool:
    """A fixed pool of inference threads behind a bounded admission counter (503 when full)."""

    def __init__(self, threads: int, max_in_flight: int, retry_after_s: int, metrics: Metrics):
        self._executor = ThreadPoolExecutor(threads, thread_name_prefix="parco-worker")
        self.max_in_flight, self.retry_after_s, self.metrics = max_in_flight, retry_after_s, metrics
        self.in_flight = 0

    @contextlib.asynccontextmanager
    async def admit(self) -> AsyncIterator[None]:
        """Hold one of ``max_in_flight`` slots for the block (503 when none is free)."""
        if self.in_flight >= self.max_in_flight:
            self.metrics.rejected.inc(reason="busy")
            raise overloaded(
                503,
                "server-busy",
                f"{self.in_flight} requests are in flight "
                f"(max_in_flight={self.max_in_flight}); retry shortly",
                self.retry_after_s,
            )
        self.in_flight += 1
        try:
            yield
        finally:
            self.in_flight -= 1

    async def run(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """``fn(*args, **kwargs)`` on a worker thread, awaited from the event loop."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._executor, functools.partial(fn, *args, **kwargs))

    def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)


__all__ = ["WorkerPool"]
