"""Body reading stops early: a declared or streamed size, or a .npy header, over the limits is refused
before the rest of the body is read."""

from __future__ import annotations

import asyncio
import io

import numpy as np
import pytest
from parco.service.bodies import NpyHeaderGuard, read_body, read_points
from parco.service.errors import Problem


class FakeRequest:
    """The parts of a Starlette request ``read_body`` uses; fails if read past ``allowed`` chunks."""

    def __init__(self, chunks: list[bytes], headers: dict[str, str], allowed: int | None = None):
        self.chunks, self.headers, self.allowed, self.read = chunks, headers, allowed, 0

    async def stream(self):
        for c in self.chunks:
            if self.allowed is not None and self.read >= self.allowed:
                raise AssertionError("read past the point where the body should have been refused")
            self.read += 1
            yield c


def run(coro):
    return asyncio.run(coro)


def header(shape, dtype="<f4") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def test_content_length_over_the_limit_reads_nothing():
    req = FakeRequest([b"x" * 10] * 5, {"content-length": "5000"}, allowed=0)
    with pytest.raises(Problem) as e:
        run(read_body(req, limit=1000))
    assert e.value.status == 413 and e.value.slug == "body-too-large" and req.read == 0


def test_raw_point_count_from_content_length_reads_nothing():
    req = FakeRequest(
        [b"\0" * 1200], {"content-length": "1200", "content-type": "application/octet-stream"}, allowed=0
    )
    with pytest.raises(Problem) as e:
        run(read_points(req, max_points=99, max_body_bytes=10**6))
    assert e.value.status == 413 and "holds 100 points" in e.value.detail


def test_streamed_body_is_cut_at_the_limit():
    req = FakeRequest([b"x" * 400] * 10, {}, allowed=3)  # chunked: no Content-Length
    with pytest.raises(Problem) as e:
        run(read_body(req, limit=1000))
    assert e.value.status == 413 and req.read == 3


def test_npy_header_refuses_before_the_data():
    head = header((10**6, 3))
    data = [head[:20], head[20:], b"\0" * 4096, b"\0" * 4096]
    req = FakeRequest(data, {"content-type": "application/x-npy"}, allowed=2)
    with pytest.raises(Problem) as e:
        run(read_points(req, max_points=1000, max_body_bytes=10**9))
    assert e.value.status == 413 and "1000000 points in the .npy header" in e.value.detail and req.read == 2
    for shape, dtype, status, words in (
        ((10, 2), "<f4", 422, "shape (N, 3)"),
        ((10, 3), "<i8", 422, "int64"),
        ((10, 3), "|O", 422, "float32 or float64"),
    ):
        req = FakeRequest(
            [header(shape, dtype), b"\0" * 4096], {"content-type": "application/x-npy"}, allowed=1
        )
        with pytest.raises(Problem) as e:
            run(read_points(req, max_points=1000, max_body_bytes=10**9))
        assert e.value.status == status and words in e.value.detail


def test_npy_guard_waits_for_the_whole_header():
    guard = NpyHeaderGuard(10)
    head = header((5, 3))
    for n in range(1, len(head)):
        guard(head[:n])
        assert not guard.done
    guard(head)
    assert guard.done
    with pytest.raises(Problem, match="magic"):
        NpyHeaderGuard(10)(b"PK\x03\x04 not an npy file")
