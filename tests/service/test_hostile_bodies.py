"""Hostile bodies (issue 11): archives whose members are many, large or lie about their size, JSON too
large, too deep or too many arrays, coordinates that overflow, a PLY that lies about its vertices, and
an unauthenticated giant upload. Each is refused with a problem+json naming the limit, quickly, without
the server's memory growing by more than 100 MB (the live server runs in this process, in a thread, so
this process's peak RSS is the server's), and leaves the session exactly as it was.
"""

from __future__ import annotations

import bz2
import contextlib
import io
import json
import lzma
import math
import re
import socket
import struct
import threading
import time
import zipfile
import zlib
from collections.abc import Iterator

import httpx
import numpy as np
import pytest

J, NPY, NPZ, PLY = "application/json", "application/x-npy", "application/x-npz", "application/ply"
MAX_RSS_GROWTH_MB = 100
T = 4  # the test bundle's window


# ---- measuring


def _status_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        return int(re.search(rf"^{field}:\s+(\d+) kB", f.read(), re.M).group(1))


class Growth:
    mb = 0.0


@contextlib.contextmanager
def rss_growth() -> Iterator[Growth]:
    """The peak RSS growth of this process over the block, in MB (VmHWM after resetting it)."""
    with contextlib.suppress(OSError), open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # resets VmHWM to the current RSS
    before, g = _status_kb("VmRSS"), Growth()
    try:
        yield g
    finally:
        g.mb = (max(_status_kb("VmHWM"), _status_kb("VmRSS")) - before) / 1024


def check_problem(r: httpx.Response, status: int, slug: str, *words: str) -> dict:
    assert r.status_code == status, r.text[:500]
    assert r.headers["content-type"] == "application/problem+json"
    p = r.json()
    assert p["type"] == f"urn:parco:problem:{slug}" and p["status"] == status, p
    for w in words:
        assert w in p["detail"], p["detail"]
    return p


def pieces(body: bytes) -> Iterator[bytes]:
    """The body a MiB at a time: httpx would copy it whole into one write (and into this process's RSS)."""
    view = memoryview(body)
    for i in range(0, len(body), 1 << 20):
        yield bytes(view[i : i + (1 << 20)])


def hostile(http: httpx.Client, method: str, path: str, body: bytes, ctype: str, **kw) -> httpx.Response:
    """One hostile request, answered within 5 s and with under 100 MB of memory growth."""
    headers = {"content-type": ctype, "content-length": str(len(body))}
    t0 = time.monotonic()
    with rss_growth() as g:
        r = http.request(method, path, content=pieces(body), headers=headers, **kw)
    assert time.monotonic() - t0 < 5, f"{path} took {time.monotonic() - t0:.1f} s"
    assert g.mb < MAX_RSS_GROWTH_MB, f"{path}: RSS grew by {g.mb:.0f} MB"
    return r


@pytest.fixture(scope="module")
def sid(server, band_clouds) -> str:
    """A session with two frames."""
    with httpx.Client(base_url=server.url, timeout=60) as http:
        sid = http.post("/v1/sessions").json()["id"]
        for f in range(2):
            r = http.post(
                f"/v1/sessions/{sid}/frames", json={"points": band_clouds[f].tolist(), "frame_idx": f}
            )
            assert r.status_code == 200, r.text
    return sid


def info(url: str, sid: str) -> dict:
    return httpx.get(f"{url}/v1/sessions/{sid}", timeout=30).json()


# ---- crafting archives


def npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def npy_head(shape: tuple[int, ...], dtype: str = "<f8") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def zip_bytes(members: list[tuple[str, int, bytes, int, int]]) -> bytes:
    """A zip of (name, compression, compressed data, declared uncompressed size, CRC) members, written
    by hand so that the sizes may lie."""
    out, central = bytearray(), bytearray()
    for name, method, data, size, crc in members:
        n, offset = name.encode(), len(out)
        common = (method, 0, 0, crc, len(data), size, len(n), 0)  # method, time, date, CRC, sizes, name
        out += struct.pack("<4s5H3L2H", b"PK\x03\x04", 20, 0, *common) + n + data
        central += struct.pack("<4s6H3L5H2L", b"PK\x01\x02", 20, 20, 0, *common, 0, 0, 0, 0, offset) + n
    end = (0, 0, len(members), len(members), len(central), len(out), 0)
    return bytes(out + central + struct.pack("<4s4H2LH", b"PK\x05\x06", *end))


def deflate_zeros(head: bytes, zero_mib: int) -> bytes:
    """A raw deflate stream of ``head`` and then ``zero_mib`` MiB of zeros, built in milliseconds: after a
    full flush the compressor's output for the next MiB of zeros is the same bytes again."""
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    first = c.compress(head) + c.flush(zlib.Z_FULL_FLUSH)
    mib = c.compress(bytes(1 << 20)) + c.flush(zlib.Z_FULL_FLUSH)
    return first + mib * zero_mib + c.flush()


def lying_member(method: int, real_mib: int, declared: int) -> bytes:
    """A .npz of one member: a .npy of 37 x 3 float64 whose data goes on with ``real_mib`` MiB of zeros,
    declared ``declared`` bytes uncompressed (the header and the 37 rows: the truth before the lie)."""
    head, zero = npy_head((37, 3)), bytes(1 << 20)
    if method == zipfile.ZIP_DEFLATED:
        data = deflate_zeros(head, real_mib)
    else:
        if method == zipfile.ZIP_BZIP2:
            c, data = bz2.BZ2Compressor(9), b""
        else:  # a zip's LZMA member: version 9.4, the 5-byte properties (lc 3, lp 0, pb 2, 1 MiB), raw
            lzma1 = {"id": lzma.FILTER_LZMA1, "preset": 0, "dict_size": 1 << 20, "lc": 3, "lp": 0, "pb": 2}
            c = lzma.LZMACompressor(lzma.FORMAT_RAW, filters=[lzma1])
            data = struct.pack("<BBHBL", 9, 4, 5, (2 * 5 + 0) * 9 + 3, 1 << 20)
        data += c.compress(head) + b"".join(c.compress(zero) for _ in range(real_mib)) + c.flush()
    return zip_bytes([("arr_0.npy", method, data, declared, zlib.crc32(head))])


@pytest.fixture(scope="module")
def lying_npz() -> dict[str, bytes]:
    """Members declaring 1,016 bytes (1 KiB) that inflate to 512 MiB (deflate) or 128 MiB (bzip2, lzma:
    slower to craft, and still far past the 100 MB a request may cost)."""
    declared = len(npy_head((37, 3))) + 37 * 24
    assert declared == 1016
    return {
        "deflated": lying_member(zipfile.ZIP_DEFLATED, 512, declared),
        "bzip2": lying_member(zipfile.ZIP_BZIP2, 128, declared),
        "lzma": lying_member(zipfile.ZIP_LZMA, 128, declared),
    }


# ---- 1: an .npz of more members than a window holds


def test_npz_member_count_is_checked_before_any_member_is_decoded(live_server, band_clouds):
    """150 deflated members of 250,000 x 3 zeros (6 MB each, 900 MB decoded): 422 naming T from the
    central directory, without decoding one."""
    member = npy_head((250_000, 3)) + bytes(250_000 * 24)
    data, crc = zlib.compress(member, 9)[2:-4], zlib.crc32(member)
    body = zip_bytes([(f"arr_{i}.npy", zipfile.ZIP_DEFLATED, data, len(member), crc) for i in range(150)])
    assert len(body) < 1 << 20
    with live_server(max_points=250_000) as srv, httpx.Client(base_url=srv.url, timeout=30) as http:
        r = hostile(http, "POST", "/v1/reconstruct", body, NPZ)
        check_problem(r, 422, "invalid-window", "150 arrays", f"T = {T}")
        # thousands of empty members: refused from the end record, before the directory is parsed
        many = zip_bytes([(f"{i}", zipfile.ZIP_STORED, b"", 0, 0) for i in range(10_000)])
        check_problem(
            hostile(http, "POST", "/v1/reconstruct", many, NPZ), 422, "invalid-window", "10000 arrays"
        )
        ok = io.BytesIO()
        np.savez(ok, *band_clouds[:T])
        r = http.post("/v1/reconstruct", content=ok.getvalue(), headers={"content-type": NPZ})
        assert r.status_code == 200, r.text


def test_npz_member_sizes_are_checked_from_the_directory(server, band_clouds):
    """A member declaring more than a cloud of max_points points needs: 413 before it is inflated; a
    .npy header that disagrees with its member's size, or data past it: 400."""
    member = npy_head((250_000, 3)) + bytes(250_000 * 24)
    body = zip_bytes([("arr_0.npy", zipfile.ZIP_DEFLATED, zlib.compress(member)[2:-4], len(member), 0)])
    with httpx.Client(base_url=server.url, timeout=30) as http:
        check_problem(
            hostile(http, "POST", "/v1/reconstruct", body, NPZ), 413, "too-many-points", "4000 points"
        )
        small = npy_bytes(band_clouds[0][:100])
        packed, crc = zlib.compress(small)[2:-4], zlib.crc32(small)
        for size in (len(small) - 24, len(small) + 24):  # the .npy header says 100 rows
            body = zip_bytes([("arr_0.npy", zipfile.ZIP_DEFLATED, packed, size, crc)])
            check_problem(
                hostile(http, "POST", "/v1/reconstruct", body, NPZ), 400, "malformed-npz", "declare"
            )
        stored = zip_bytes([("arr_0.npy", zipfile.ZIP_STORED, small, len(small) + 24, crc)])
        check_problem(hostile(http, "POST", "/v1/reconstruct", stored, NPZ), 400, "malformed-npz", "declare")
        bad_crc = zip_bytes([("arr_0.npy", zipfile.ZIP_STORED, small, len(small), crc ^ 1)])
        check_problem(hostile(http, "POST", "/v1/reconstruct", bad_crc, NPZ), 400, "malformed-npz", "CRC")
        pose = npy_bytes(np.zeros((500, 3)))
        body = zip_bytes([("sensor_pose.npy", zipfile.ZIP_STORED, pose, len(pose), zlib.crc32(pose))])
        r = hostile(http, "POST", "/v1/reconstruct", body, NPZ)
        check_problem(r, 422, "invalid-sensor-pose", "'sensor_pose'", f"{len(pose)} bytes")


# ---- 2: members that lie about their uncompressed size


@pytest.mark.parametrize(
    ("kind", "status", "slug", "words"),
    [
        ("deflated", 400, "malformed-npz", "1016 bytes it declares"),
        ("bzip2", 415, "unsupported-compression", "bzip2"),
        ("lzma", 415, "unsupported-compression", "lzma"),
    ],
)
def test_npz_members_inflate_no_further_than_they_declare(server, lying_npz, kind, status, slug, words):
    body = lying_npz[kind]
    assert len(body) < 600_000
    with httpx.Client(base_url=server.url, timeout=30) as http:
        check_problem(hostile(http, "POST", "/v1/reconstruct", body, NPZ), status, slug, words)


def test_a_deflated_member_is_cut_at_its_declared_size(server):
    """Compressed as small as it declares (so only inflating tells), 512 KiB behind 1,016 declared
    bytes: refused at the first byte past them."""
    head = npy_head((37, 3))
    data = zlib.compress(head + bytes(1 << 19), 9)[2:-4]
    assert len(data) < 1016
    body = zip_bytes([("arr_0.npy", zipfile.ZIP_DEFLATED, data, len(head) + 37 * 24, zlib.crc32(head))])
    with httpx.Client(base_url=server.url, timeout=30) as http:
        r = hostile(http, "POST", "/v1/reconstruct", body, NPZ)
    check_problem(r, 400, "malformed-npz", "past its declared size of 1016 bytes")


# ---- 3: large JSON bodies


def readyz_latency(url: str, stop: threading.Event, out: list[float]) -> None:
    with httpx.Client(base_url=url, timeout=30) as http:
        while not stop.is_set():
            t0 = time.monotonic()
            http.get("/readyz")
            out.append(time.monotonic() - t0)
            time.sleep(0.02)


def test_large_json_is_refused_from_its_size_and_structure_off_the_event_loop(live_server):
    """Under max_body_bytes (64 MiB) but larger than a JSON cloud of max_points points can be (56 MiB;
    40 MB at most), or within that size but with far more arrays than points (30 MB of [0,0,0] rows):
    413 before json.loads, with /readyz answering meanwhile."""
    big = b'{"points": [' + b"[0,0,0]," * (7 << 20) + b"[0,0,0]]}"  # 56 MiB
    rows = b'{"points": [' + b"[0,0,0]," * 3_750_000 + b"[0,0,0]]}"  # 30 MB
    with live_server(max_points=250_000, max_body_bytes=64 << 20) as srv:
        with httpx.Client(base_url=srv.url, timeout=30) as http:
            sid = http.post("/v1/sessions").json()["id"]
            before = info(srv.url, sid)
            stop, latencies = threading.Event(), []
            probe = threading.Thread(target=readyz_latency, args=(srv.url, stop, latencies))
            probe.start()
            try:
                time.sleep(0.2)
                r = hostile(http, "POST", f"/v1/sessions/{sid}/frames", big, J)
                check_problem(r, 413, "body-too-large", "JSON body of at most 250000 points", str(len(big)))
                r = hostile(http, "POST", f"/v1/sessions/{sid}/frames", rows, J)
                check_problem(r, 413, "too-many-points", "arrays", "250000 points")
                r = hostile(http, "POST", "/v1/reconstruct", b"[" + rows + b"]", J)
                check_problem(r, 413, "too-many-points", "arrays")
            finally:
                stop.set()
                probe.join()
            assert info(srv.url, sid) == before
    assert latencies and max(latencies) < 1.5, f"/readyz took up to {max(latencies):.2f} s"


def test_json_over_the_cloud_bound_is_refused_from_content_length(server, sid):
    """A JSON frame of 120,000 rows (960 KB, under the 1 MiB max_body_bytes; a cloud of 4,000 points is
    at most 644 KB of JSON): 413 naming the bound, not a parse and a count."""
    body = b'{"points": [' + b"[0,0,0]," * 120_000 + b"[0,0,0]]}"
    before = info(server.url, sid)
    with httpx.Client(base_url=server.url, timeout=30) as http:
        r = hostile(http, "POST", f"/v1/sessions/{sid}/frames", body, J)
    check_problem(r, 413, "body-too-large", "JSON body of at most 4000 points", str(len(body)))
    assert info(server.url, sid) == before


def test_session_create_reads_a_bounded_body(server):
    """POST /v1/sessions with 2 MiB of JSON (over max_body_bytes): 413, not a parse of it."""
    body = b"[" + b"0," * (1 << 20) + b"0]"
    with httpx.Client(base_url=server.url, timeout=30) as http:
        check_problem(hostile(http, "POST", "/v1/sessions", body, J), 413, "body-too-large", "at most")


# ---- 4: JSON nested 100,000 deep

DEEP = b'{"points": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"


@pytest.mark.parametrize("where", ["frames", "sdf", "reconstruct"])
def test_deep_json_is_refused_before_parsing(server, sid, where):
    path = "/v1/reconstruct" if where == "reconstruct" else f"/v1/sessions/{sid}/{where}"
    before = info(server.url, sid)
    with httpx.Client(base_url=server.url, timeout=30) as http:
        check_problem(hostile(http, "POST", path, DEEP, J), 422, "too-deep", "nesting depth", "at most 8")
        # brackets inside a string are no nesting
        strings = b'{"points": [[0, 0, 0.1]], "frame_idx": "]]]]' + b"[" * 5000 + b'"}'
        r = http.post(path, content=strings, headers={"content-type": J})
        assert r.status_code == 422 and "too-deep" not in r.json()["type"], r.text
        # an escaped quote does not end a string: its 5000 ']' do not hide the 5000 '[' after it
        hidden = b'{"points": "\\"' + b"]" * 5000 + b'", "x": ' + b"[" * 5000 + b"]" * 5000 + b"}"
        check_problem(
            http.post(path, content=hidden, headers={"content-type": J}), 422, "too-deep", "nesting"
        )
    assert info(server.url, sid) == before


# ---- 5: coordinates that overflow the field


@pytest.mark.parametrize("x", [1e300, 3e38, -1e7])
@pytest.mark.parametrize("form", ["json", "npy"])
def test_sdf_at_far_points_is_refused_or_finite(server, sid, x, form):
    before = info(server.url, sid)
    points = np.array([[x, 0.0, 0.0], [0.0, 0.0, 0.1]])
    with httpx.Client(base_url=server.url, timeout=30) as http:
        if form == "json":
            body, ctype = json.dumps({"points": points.tolist()}).encode(), J
        else:
            body, ctype = npy_bytes(points.astype(np.float32 if x == 3e38 else np.float64)), NPY
        r = http.post(f"/v1/sessions/{sid}/sdf", content=body, headers={"content-type": ctype})
        if r.status_code == 200:  # a finite answer is as good as a refusal; NaN is not JSON
            doc = json.loads(r.text, parse_constant=lambda c: pytest.fail(f"non-JSON number {c}"))
            assert all(math.isfinite(v) for v in doc["sdf"])
        else:
            check_problem(r, 422, "invalid-points", "within 1e+06 m")
        r = http.post(f"/v1/sessions/{sid}/frames", content=body, headers={"content-type": ctype})
        check_problem(r, 422, "invalid-points", "within 1e+06 m")
    assert info(server.url, sid) == before


def test_sdf_just_inside_the_coordinate_bound_is_finite(server, sid):
    """The bound leaves the field finite: queries at 0.99e6 m in every direction answer finite JSON
    (extrapolated, outside the model domain: not distances)."""
    points = np.vstack([np.eye(3), -np.eye(3)]) * 0.99e6
    r = httpx.post(f"{server.url}/v1/sessions/{sid}/sdf", json={"points": points.tolist()}, timeout=30)
    assert r.status_code == 200, r.text
    doc = json.loads(r.text, parse_constant=lambda c: pytest.fail(f"non-JSON number {c}"))
    assert doc["outside_domain"] == 6 and all(math.isfinite(v) for v in doc["sdf"])


# ---- 6: a PLY whose header lies about its vertices


def ascii_ply(declared: int, rows: np.ndarray) -> bytes:
    head = f"ply\nformat ascii 1.0\nelement vertex {declared}\nproperty float x\nproperty float y\n"
    head += "property float z\nend_header\n"
    return (head + "".join(f"{x} {y} {z}\n" for x, y, z in rows)).encode()


def test_ply_vertex_count_must_be_within_limits_and_true(server, sid, band_clouds):
    cloud = band_clouds[2][:300]
    before = info(server.url, sid)
    path = f"/v1/sessions/{sid}/frames"
    with httpx.Client(base_url=server.url, timeout=30) as http:
        r = hostile(http, "POST", path, ascii_ply(10**9, cloud[:30]), PLY)
        check_problem(r, 413, "too-many-points", "1000000000 vertices", "at most 4000")
        r = hostile(http, "POST", path, ascii_ply(40, cloud[:30]), PLY)
        check_problem(r, 422, "invalid-ply", "declares 40 vertices", "holds 30")
        binary = ascii_ply(300, cloud).replace(b"ascii", b"binary_little_endian").split(b"end_header\n")[0]
        binary += b"end_header\n" + cloud[:30].astype("<f4").tobytes()
        r = hostile(http, "POST", path, binary, PLY)
        check_problem(r, 422, "invalid-ply", "declares 300 vertices", "holds 30 ")
        faces = ascii_ply(30, cloud[:30]).replace(
            b"end_header", b"element face 999999999\nproperty list uchar int vertex_indices\nend_header"
        )
        check_problem(hostile(http, "POST", path, faces, PLY), 422, "invalid-ply", "999999999 face")
        assert info(server.url, sid) == before
        r = http.post(path, content=ascii_ply(len(cloud), cloud), headers={"content-type": PLY})
        assert r.status_code == 200, r.text


# ---- 7: a giant upload without the API key


def raw_post(url: str, path: str, head: dict[str, str], sent: bytes, timeout: float) -> tuple[int, float]:
    """Send the request line, ``head`` and only ``sent`` of the declared body; (status, seconds to it)."""
    host, port = url.removeprefix("http://").split(":")
    lines = [f"POST {path} HTTP/1.1", f"Host: {host}", *(f"{k}: {v}" for k, v in head.items()), "", ""]
    t0 = time.monotonic()
    with socket.create_connection((host, int(port)), timeout=timeout) as s:
        s.sendall("\r\n".join(lines).encode() + sent)
        answer = b""
        with contextlib.suppress(TimeoutError):
            while b"\r\n" not in answer:
                chunk = s.recv(4096)
                if not chunk:
                    break
                answer += chunk
    status = int(answer.split(b" ")[1]) if answer.startswith(b"HTTP/1.1 ") else 0
    return status, time.monotonic() - t0


AUTH_PATHS = ["/v1/reconstruct", "/v1/sessions/nope/frames", "/v1/sessions"]


@pytest.mark.parametrize("path", AUTH_PATHS)
def test_a_giant_unauthenticated_upload_gets_401_before_its_body(live_server, path):
    """150 MiB declared, 4 KB sent, a wrong key, the server's default max_body_bytes (64 MiB): the 401
    comes at once; the server neither waits for nor reads the rest."""
    head = {"Content-Type": J, "Content-Length": str(150 << 20), "Authorization": "Bearer wrong"}
    with live_server(api_key="right", max_body_bytes=64 << 20) as srv, rss_growth() as g:
        status, seconds = raw_post(srv.url, path, head, b"[" * 4096, timeout=5)
    assert (status, g.mb < MAX_RSS_GROWTH_MB) == (401, True) and seconds < 5


def test_session_create_body_of_non_json_whitespace_is_refused(server):
    """Found by the longer schemathesis run: a body of b"\\x0b" was taken for an empty body (201)."""
    for body in (b"\x0b", b"\x0c", b"\xa0"):
        r = httpx.post(
            f"{server.url}/v1/sessions", content=body, headers={"Content-Type": "application/json"}
        )
        assert 400 <= r.status_code < 500 and r.headers["content-type"].startswith("application/problem+json")
    r = httpx.post(
        f"{server.url}/v1/sessions", content=b" \r\n\t", headers={"Content-Type": "application/json"}
    )
    assert r.status_code == 201  # JSON's own whitespace is still an empty body: every default
