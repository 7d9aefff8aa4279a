"""The decoder's fast path: the window's sine MLP evaluated in numpy, row blocks on a thread pool.

``decoder.onnx`` is the exported artifact and onnxruntime runs it as the checked reference; this module
evaluates the same function from the parameters ``modulator.onnx`` returns. Why not onnxruntime: its CPU
``Sin`` is single-threaded and ~3x slower than numpy's SIMD ``sin`` (0.5 vs 1.6 G elements/s here), and a
session cannot overlap it with the next matmul. Here each pool thread runs a whole block (matmul, bias,
sin, five times) with its own single BLAS thread and its own buffers, so both cores stay in sgemm or
sin all the time (``parco.service.engine.blas``). Blocks of ~1024 rows keep a layer's (1024, 256) activations
in L2. The bench (``bench/run.py``) measures this against the same-run sgemm peak.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from parco.service.engine import blas

T = TypeVar("T")
R = TypeVar("R")

DEFAULT_BLOCK = 1024
"""Query rows per pool task (L2-sized activations; measured best of 512/1024/2048/4096 on this machine)."""


@dataclass(frozen=True)
class SirenParams:
    """One window's sine MLP: ``f = w_out . h_L + b_out``, ``h_l = sin(h_{l-1} @ weights[l] + biases[l])``."""

    weights: tuple[np.ndarray, ...]
    """(in, out) float32 per sine layer: the transposed ONNX w_l, omega folded in."""
    biases: tuple[np.ndarray, ...]
    """(out,) float32 per sine layer, FiLM shifts included."""
    w_out: np.ndarray
    """(H,) float32 output weights."""
    b_out: np.float32
    """Output bias."""

    @classmethod
    def from_onnx(cls, names: Sequence[str], arrays: Sequence[np.ndarray]) -> SirenParams:
        """From the modulator's outputs, named w0, b0, ..., w_out, b_out (``SirenLayout.param_names``)."""
        p = dict(zip(names, arrays, strict=True))
        n = (len(names) - 2) // 2
        weights = tuple(np.ascontiguousarray(np.asarray(p[f"w{i}"], np.float32).T) for i in range(n))
        biases = tuple(np.ascontiguousarray(np.asarray(p[f"b{i}"], np.float32)) for i in range(n))
        return cls(
            weights,
            biases,
            np.asarray(p["w_out"], np.float32).reshape(-1),
            np.float32(np.asarray(p["b_out"]).reshape(-1)[0]),
        )

    @property
    def hidden(self) -> int:
        return int(self.weights[0].shape[1])

    @property
    def flops_per_query(self) -> int:
        """Multiply-adds x 2 of one value evaluation (the matmuls; sin and bias adds not counted)."""
        return 2 * (sum(w.shape[0] * w.shape[1] for w in self.weights) + len(self.w_out))


_local = threading.local()


def _buffers(rows: int, width: int, count: int) -> list[np.ndarray]:
    """This thread's ``count`` scratch (rows, width) float32 arrays, reused across calls."""
    cache = getattr(_local, "bufs", None)
    if cache is None:
        cache = _local.bufs = {}
    key = (rows, width, count)
    if key not in cache:
        if len(cache) >= 4:  # a few shapes per thread (value and gradient passes, block sizes), no more
            cache.clear()
        cache[key] = [np.empty((rows, width), np.float32) for _ in range(count)]
    return cache[key]


def sdf_block(x: np.ndarray, p: SirenParams) -> np.ndarray:
    """x (C, 3) float32 -> f (C,) float32, one thread."""
    a, h = (b[: len(x)] for b in _buffers(max(len(x), DEFAULT_BLOCK), p.hidden, 2))
    inp = x
    for w, b in zip(p.weights, p.biases, strict=True):
        np.matmul(inp, w, out=a)  # (C, H)
        a += b
        np.sin(a, out=h)
        inp = h
    return h @ p.w_out + p.b_out


def sdf_grad_block(x: np.ndarray, p: SirenParams) -> tuple[np.ndarray, np.ndarray]:
    """x (C, 3) -> f (C,), grad_x f (C, 3): the closed-form reverse pass of ``parco.model.decoder``'s
    ``siren_sdf_and_grad`` (df/da_l = cos(a_l) df/dh_l, df/dh_{l-1} = W_l df/da_l)."""
    L = len(p.weights)
    bufs = _buffers(max(len(x), DEFAULT_BLOCK), p.hidden, L + 2)
    a, h, cos = bufs[0][: len(x)], bufs[1][: len(x)], [c[: len(x)] for c in bufs[2:]]
    inp = x
    for w, b, c in zip(p.weights, p.biases, cos, strict=True):
        np.matmul(inp, w, out=a)
        a += b
        np.cos(a, out=c)
        np.sin(a, out=h)
        inp = h
    f = h @ p.w_out + p.b_out
    g = np.multiply(cos[-1], p.w_out, out=a)  # (C, H)
    for l in range(L - 1, 0, -1):
        np.matmul(g, p.weights[l].T, out=h)
        np.multiply(h, cos[l - 1], out=a)
        g = a
    return f, g @ p.weights[0].T  # (C, 3)


class BlockPool:
    """Worker threads that split a query array into row blocks; each has one BLAS thread."""

    def __init__(self, workers: int | None = None):
        self.workers = max(1, int(workers or min(2, os.cpu_count() or 1)))
        self.blas_per_thread = blas.available()
        self._pool = ThreadPoolExecutor(
            self.workers, thread_name_prefix="parco-sdf", initializer=blas.set_local_threads, initargs=(1,)
        )
        if self.workers > 1:
            self._start_all()

    def _start_all(self) -> None:
        """Start every thread now, each through its initializer. The thread-local BLAS call also changes
        the count the library reports process-wide on the OpenBLAS numpy ships (0.3.27+, measured:
        ``blas.set_local_threads`` in one thread and the main thread's count drops to 1), and sgemm's
        rounding depends on it; started lazily, the threads would change other threads' BLAS (and so
        the low bits of a refined field) at the first large evaluation, making an answer depend on the
        requests before it. Started here, every evaluation after the engine loads sees the same state."""
        ready = threading.Barrier(self.workers)
        for f in [self._pool.submit(ready.wait, 30) for _ in range(self.workers)]:
            f.result()

    def map(self, fn: Callable[[int, int], None], n: int, block: int) -> None:
        """Run ``fn(start, stop)`` over [0, n) in blocks of ``block`` rows; returns when all are done."""
        if n <= block or self.workers == 1:
            for s in range(0, n, block):
                fn(s, min(s + block, n))
            return
        futures = [self._pool.submit(fn, s, min(s + block, n)) for s in range(0, n, block)]
        for fut in futures:
            fut.result()  # re-raises a worker's exception here

    def each(self, fn: Callable[[T], R], items: Sequence[T]) -> list[R]:
        """``[fn(item) for item in items]``, the items on the pool's threads (in the calling thread when
        there is one item or one worker). ``fn`` must not use this pool itself: a worker waiting on its
        own pool can wait forever. Every item's call ends before this returns or raises (the first
        item's exception, in order), so nothing of it runs on afterwards."""
        if len(items) <= 1 or self.workers == 1:
            return [fn(item) for item in items]
        futures = [self._pool.submit(fn, item) for item in items]
        wait(futures)
        return [fut.result() for fut in futures]

    def close(self) -> None:
        self._pool.shutdown(wait=True)


def evaluate(pool: BlockPool, p: SirenParams, points: np.ndarray, block: int = DEFAULT_BLOCK) -> np.ndarray:
    """(Q, 3) float32 -> (Q,) float32 on the pool."""
    x = np.ascontiguousarray(points, dtype=np.float32)
    out = np.empty(len(x), np.float32)

    def run(s: int, e: int) -> None:
        out[s:e] = sdf_block(x[s:e], p)

    pool.map(run, len(x), block)
    return out


def evaluate_grad(
    pool: BlockPool, p: SirenParams, points: np.ndarray, block: int = DEFAULT_BLOCK
) -> tuple[np.ndarray, np.ndarray]:
    """(Q, 3) -> f (Q,), grad (Q, 3) on the pool."""
    x = np.ascontiguousarray(points, dtype=np.float32)
    f = np.empty(len(x), np.float32)
    g = np.empty((len(x), 3), np.float32)

    def run(s: int, e: int) -> None:
        f[s:e], g[s:e] = sdf_grad_block(x[s:e], p)

    pool.map(run, len(x), block)
    return f, g
