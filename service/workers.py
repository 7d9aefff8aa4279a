"""The worker pool: inference threads (numpy and onnxruntime release the GIL, so different sessions run
at once) behind bounded admission counters, in two lanes so that no kind of work starves the other:

- ``frames``: pushed frames (parsing the body, encoding the cloud: milliseconds each) on
  ``frame_workers`` threads, at most ``max_frames_in_flight`` admitted;
- ``answers``: meshes, SDF grids and queries, stateless reconstructions (tens of milliseconds to
  seconds) on ``workers`` threads, at most ``max_in_flight`` admitted.

A push so never waits in a queue behind other sessions' meshes, and clients asking for many meshes
cannot take the admission slots pushes need (on the 2-core machine at 16 sessions x 10 fps with a
mesh every 10th frame, one shared pool had pushes at p95 1.6 s behind the meshes). Past a lane's limit
the service answers 503 with ``Retry-After`` instead of queueing without bound. A request is admitted
once its body is in (``parco.service.work.Work``), so slow uploads hold no slot.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
from collections.abc import AsyncIterator, Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Literal, TypeVar

from parco.service.errors import overloaded
from parco.service.metrics import Metrics

T = TypeVar("T")
Lane = Literal["frames", "answers"]
LANES: tuple[Lane, ...] = ("frames", "answers")


class WorkerPool:
    """Two lanes of inference threads, each behind a bounded admission counter (503 when full)."""

    def __init__(
        self,
        threads: int,
        max_in_flight: int,
        retry_after_s: int,
        metrics: Metrics,
        frame_threads: int = 1,
        max_frames_in_flight: int | None = None,
    ):
        self._executors: dict[Lane, ThreadPoolExecutor] = {
            "frames": ThreadPoolExecutor(frame_threads, thread_name_prefix="parco-frames"),
            "answers": ThreadPoolExecutor(threads, thread_name_prefix="parco-worker"),
        }
        self.limits: dict[Lane, int] = {
            "frames": max_in_flight if max_frames_in_flight is None else max_frames_in_flight,
            "answers": max_in_flight,
        }
        """Requests each lane admits at once."""
        self.admitted: dict[Lane, int] = {lane: 0 for lane in LANES}
        """Requests admitted now, per lane."""
        self.retry_after_s, self.metrics = retry_after_s, metrics

    @property
    def in_flight(self) -> int:
        """Requests admitted now, both lanes."""
        return sum(self.admitted.values())

    @property
    def max_in_flight(self) -> int:
        """The answers lane's limit (``max_in_flight``)."""
        return self.limits["answers"]

    @contextlib.asynccontextmanager
    async def admit(self, lane: Lane = "answers") -> AsyncIterator[None]:
        """Hold one of ``lane``'s slots for the block (503 when none is free)."""
        n, limit = self.admitted[lane], self.limits[lane]
        if n >= limit:
            self.metrics.rejected.inc(reason="busy")
            what = "frames are being pushed" if lane == "frames" else "answers are being computed"
            setting = "max_frames_in_flight" if lane == "frames" else "max_in_flight"
            raise overloaded(
                503, "server-busy", f"{n} {what} ({setting}={limit}); retry shortly", self.retry_after_s
            )
        self.admitted[lane] += 1
        try:
            yield
        finally:
            self.admitted[lane] -= 1

    async def run(self, fn: Callable[..., T], *args: Any, lane: Lane = "answers", **kwargs: Any) -> T:
        """``fn(*args, **kwargs)`` on one of ``lane``'s threads, awaited from the event loop."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._executors[lane], functools.partial(fn, *args, **kwargs))

    def executor(self, lane: Lane = "answers") -> ThreadPoolExecutor:
        """``lane``'s threads (tests occupy them to hold work back)."""
        return self._executors[lane]

    def close(self) -> None:
        for e in self._executors.values():
            e.shutdown(wait=False, cancel_futures=True)


__all__ = ["LANES", "Lane", "WorkerPool"]
