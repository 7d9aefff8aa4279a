"""Per-thread BLAS thread count for numpy's OpenBLAS.

The engine's decoder runs its sine-MLP blocks on a small pool of Python threads. Each block is a few
(1024, 256) x (256, 256) products; letting every pool thread also fork OpenBLAS threads oversubscribes
the cores, while one BLAS thread per pool thread runs both the products and numpy's single-threaded
``sin`` on every core (measured on the 2-core machine: about 1.7x the throughput of one Python thread
with multi-threaded BLAS). OpenBLAS >= 0.3.27 has ``openblas_set_num_threads_local`` for exactly this;
where it is missing (another BLAS, an older OpenBLAS, not Linux) ``set_local_threads`` returns False
and the engine still works, just without the gain.
"""

from __future__ import annotations

import ctypes
import functools
import re
import sys


@functools.cache
def _numpy_openblas() -> ctypes.CDLL | None:
    """numpy's already-loaded OpenBLAS, found in this process's memory map (Linux only)."""
    import numpy as np  # noqa: F401 - make sure the library is mapped

    if not sys.platform.startswith("linux"):
        return None
    try:
        with open("/proc/self/maps") as f:
            paths = sorted(set(re.findall(r"(/\S*openblas\S*\.so[\S]*)", f.read())))
    except OSError:
        return None
    # numpy and scipy may each carry their own copy; numpy's is the one np.matmul calls.
    paths.sort(key=lambda p: "numpy" not in p)
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        if hasattr(lib, "openblas_set_num_threads_local"):
            lib.openblas_set_num_threads_local.argtypes = [ctypes.c_int]
            lib.openblas_set_num_threads_local.restype = ctypes.c_int
            return lib
    return None


def set_local_threads(n: int) -> bool:
    """Make numpy's BLAS use ``n`` threads for calls from the calling thread only; True if it could."""
    lib = _numpy_openblas()
    if lib is None:
        return False
    lib.openblas_set_num_threads_local(int(n))
    return True


def available() -> bool:
    """Whether per-thread BLAS thread counts are supported here."""
    return _numpy_openblas() is not None
