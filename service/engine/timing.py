"""The timing record of one request: seconds per stage, in the order the stages first ran.

The engine writes its stages into it (``encode``, ``aggregate``, ``modulate``, ``refine``, ``guard``,
``mesh``) and the service its own (``parse``, ``serialize``, ``topology``, ``sdf_grid``, ``query``). The
one record then gives the ``Server-Timing`` header (``header``), feeds the stage metrics (``observe``,
called once per stage as it ends) and is ``Reconstruction.timings``. The mesher's ``MeshingStats`` stays
its own, finer report (evaluations, grid and extraction seconds) of the ``mesh`` stage.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator, Mapping

Observer = Callable[[str, float], None]
"""Called with (stage, seconds) as each stage ends (the service's stage histogram)."""


class Timings(Mapping[str, float]):
    """Seconds per stage (``perf_counter``), plus ``total``: from the record's creation to the end of its
    last stage. A stage that raises is not recorded; a stage that runs twice adds up."""

    def __init__(self, observe: Observer | None = None):
        self._seconds: dict[str, float] = {}
        self._hidden: set[str] = set()
        self._observe = observe
        self._start = self._end = time.perf_counter()

    @contextlib.contextmanager
    def stage(self, name: str, in_header: bool = True) -> Iterator[None]:
        """Time the block as stage ``name``; ``in_header=False`` keeps it out of ``Server-Timing`` (the
        transport stages: reading and parsing the body)."""
        t0 = time.perf_counter()
        yield
        self.add(name, time.perf_counter() - t0, in_header)

    def add(self, name: str, seconds: float, in_header: bool = True) -> None:
        """Record ``seconds`` of stage ``name``."""
        self._seconds[name] = self._seconds.get(name, 0.0) + float(seconds)
        if not in_header:
            self._hidden.add(name)
        self._end = time.perf_counter()
        if self._observe is not None:
            self._observe(name, float(seconds))

    @property
    def total(self) -> float:
        """Seconds from the record's creation to the end of its last stage."""
        return self._end - self._start

    def header(self) -> str:
        """The ``Server-Timing`` value: ``name;dur=milliseconds`` per stage, ``total`` and the transport
        stages left out."""
        return ", ".join(f"{k};dur={v * 1e3:.1f}" for k, v in self._seconds.items() if k not in self._hidden)

    def __getitem__(self, name: str) -> float:
        return self.total if name == "total" else self._seconds[name]

    def __iter__(self) -> Iterator[str]:
        yield from self._seconds
        yield "total"

    def __len__(self) -> int:
        return len(self._seconds) + 1

    def __repr__(self) -> str:
        return f"Timings({dict(self)!r})"


__all__ = ["Observer", "Timings"]
