"""Body reading stops early: a declared or streamed size, or a .npy header, over the limits is refused
before the rest of the body is read; the JSON scan sees what the parser will; .npz members decode as
numpy wrote them."""

from __future__ import annotations

import asyncio
import io
import json
import zipfile

import numpy as np
import pytest

from parco.service.bodies import NpyHeaderGuard, parse_npy, parse_window, read_body, read_json, read_points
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


def test_json_bound_cuts_a_streamed_body_early():
    """A chunked JSON body (no Content-Length) is cut once it outgrows any JSON cloud of max_points."""
    chunks = [b'{"points": ['] + [b"[0,0,0]," * 1000] * 100
    req = FakeRequest(chunks, {"content-type": "application/json"}, allowed=4)  # 16,896 bytes at most
    with pytest.raises(Problem) as e:
        run(read_points(req, max_points=100, max_body_bytes=10**9))
    assert e.value.status == 413 and "a JSON body of at most 100 points" in e.value.detail and req.read == 4


def test_json_bound_admits_an_indented_cloud_of_max_points():
    """json.dumps(indent=4) of max_points rows of 23-character numbers is within the JSON bound."""
    cloud = -np.abs(np.random.default_rng(2).normal(0, 1e-5, (500, 3)))
    text = json.dumps({"points": cloud.tolist(), "frame_idx": 3, "sensor_pose": np.eye(4).tolist()}, indent=4)
    req = FakeRequest([text.encode()], {"content-length": str(len(text)), "content-type": "application/json"})
    body = run(
        read_points(
            req, max_points=500, max_body_bytes=10**9, json_fields=("points", "frame_idx", "sensor_pose")
        )
    )
    np.testing.assert_array_equal(body.points, cloud)
    assert body.frame_idx == 3


def reference_scan(text: bytes) -> tuple[int, int]:
    """(deepest nesting, arrays and objects) of a JSON text, a byte at a time."""
    depth = deepest = count = 0
    in_string = escaped = False
    for c in text:
        if in_string:
            escaped, in_string = (False, True) if escaped else (c == 92, c != 34)
        elif c == 34:
            in_string = True
        elif c in b"[{":
            depth, count = depth + 1, count + 1
            deepest = max(deepest, depth)
        elif c in b"]}":
            depth -= 1
    return deepest, count


def random_doc(rng: np.random.Generator, depth: int = 0):
    """Nested lists and objects whose strings are full of brackets, quotes and backslashes."""
    r = rng.random()
    if depth > 6 or r < 0.3:
        return "".join(rng.choice(list('[]{}"\\ab'), size=int(rng.integers(0, 9))))
    if r < 0.4:
        return float(rng.normal())
    items = [random_doc(rng, depth + 1) for _ in range(int(rng.integers(0, 4)))]
    return items if r < 0.7 else {f"k{i}\\[": v for i, v in enumerate(items)}


@pytest.mark.parametrize("chunk", [1, 2, 3, 7, 1 << 20])
def test_json_scan_sees_what_the_parser_sees(monkeypatch, chunk):
    """Depth and container count by the numpy scan equal a byte-at-a-time reference on JSON whose
    strings hold brackets and escaped quotes and backslashes, with chunk boundaries anywhere."""
    from parco.service import bodies

    monkeypatch.setattr(bodies, "_CHUNK", chunk)
    rng = np.random.default_rng(chunk)
    for _ in range(60):
        text = json.dumps(random_doc(rng)).encode()
        deepest, count = reference_scan(text)
        assert bodies.json_containers(text, max_depth=deepest) == count, text
        if deepest:
            with pytest.raises(Problem) as e:
                bodies.json_containers(text, max_depth=deepest - 1)
            assert e.value.status == 422 and e.value.slug == "too-deep"


def test_read_json_bounds_size_and_depth_and_parses_on_the_runner():
    req = FakeRequest([b"{}"] * 5, {"content-length": "5000", "content-type": "application/json"}, allowed=0)
    with pytest.raises(Problem) as e:
        run(read_json(req, max_bytes=1000))
    assert e.value.status == 413 and req.read == 0
    req = FakeRequest([b"[" * 400] * 10, {}, allowed=3)
    with pytest.raises(Problem) as e:
        run(read_json(req, max_bytes=1000))
    assert e.value.status == 413 and req.read == 3
    with pytest.raises(Problem) as e:
        run(read_json(FakeRequest([b"[" * 9 + b"]" * 9], {}), max_bytes=1000, max_depth=8))
    assert e.value.status == 422 and "nesting depth is at most 8" in e.value.detail
    ran = []

    async def worker(fn):
        ran.append(fn)
        return fn()

    doc = run(read_json(FakeRequest([b'{"window": ', b"2}"], {}), max_bytes=1000, run=worker))
    assert doc == {"window": 2} and len(ran) == 1
    assert run(read_json(FakeRequest([b" \n"], {}), max_bytes=1000, allow_empty=True)) is None
    with pytest.raises(Problem) as e:
        run(read_json(FakeRequest([b""], {}), max_bytes=1000))
    assert e.value.status == 400 and "empty" in e.value.detail


def test_npz_members_decode_as_numpy_wrote_them():
    """Stored and deflated members, float32 and big-endian float64, C and Fortran order, the centre and
    the pose, and an archive comment (its end record not at the very end): read as np.load reads them."""
    rng = np.random.default_rng(0)
    clouds = [
        rng.normal(size=(50, 3)).astype(np.float32),
        np.asfortranarray(rng.normal(size=(40, 3))),
        rng.normal(size=(30, 3)).astype(">f8"),
    ]
    pose = np.eye(4)
    pose[:3, 3] = [0.1, 0.2, 0.3]
    for save in (np.savez, np.savez_compressed):
        buf = io.BytesIO()
        save(buf, *clouds, center=np.array([0.0, 0.1, 0.2]), sensor_pose=pose)
        with zipfile.ZipFile(buf, "a") as zf:
            zf.comment = b"written by a test"
        body = parse_window("application/x-npz", bytearray(buf.getvalue()), max_clouds=4, max_points=100)
        assert [c.dtype for c in body.clouds] == [c.dtype for c in clouds]
        for got, want in zip(body.clouds, clouds, strict=True):
            np.testing.assert_array_equal(got, want)
        assert body.center == [0.0, 0.1, 0.2]
        np.testing.assert_array_equal(body.sensor_pose, pose)


def test_npy_body_is_read_in_place():
    a = np.asfortranarray(np.random.default_rng(1).normal(size=(20, 3)))
    buf = io.BytesIO()
    np.save(buf, a)
    body = bytearray(buf.getvalue())
    got = parse_npy(body, max_rows=20)
    np.testing.assert_array_equal(got, a)
    assert np.shares_memory(got, np.frombuffer(body, np.uint8))
    with pytest.raises(Problem, match="header describes"):
        parse_npy(body + b"\0" * 8, max_rows=20)
