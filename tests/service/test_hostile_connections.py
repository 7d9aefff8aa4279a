"""Hostile connections (issue 11, rows 3, 5, 9, 11 and 12), with raw sockets against uvicorn as ``parco
serve`` runs it (``parco.service.server.uvicorn_options``): slow uploads hold no admission slot and
are cut off at the body deadline (408); a lying Content-Length, an idle connection and a slow request
head are answered or closed within seconds; Content-Length with chunked framing is refused; the API
key is checked before a byte of the body is read; frame indices have an upper bound.
"""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time
from collections.abc import Iterator

import httpx
import numpy as np
import pytest

from parco.clients import ParcoClient
from parco.service.app import create_app
from parco.service.routes.limits import MAX_FRAME_IDX
from parco.service.server import uvicorn_options
from tests.service.conftest import FakeClock, LiveServer, test_settings

PROBLEM = "application/problem+json"


class GuardedServer(LiveServer):
    """A ``LiveServer`` running uvicorn with ``parco serve``'s options (protocol, timeouts)."""

    def __init__(self, app, settings):
        options = {k: v for k, v in uvicorn_options(settings).items() if k not in ("host", "port")}
        super().__init__(app, **{**options, "log_level": "warning"})


@pytest.fixture
def guarded(service_bundle, service_engine):
    """``guarded(**settings)``: a context manager serving a fresh app the way ``parco serve`` does."""

    def make(**overrides) -> GuardedServer:
        settings = test_settings(service_bundle, **overrides)
        return GuardedServer(create_app(settings, engine=service_engine, clock=FakeClock()), settings)

    return make


def connect(srv: LiveServer) -> socket.socket:
    host, port = srv.url.removeprefix("http://").split(":")
    return socket.create_connection((host, int(port)), timeout=10)


def head(method: str, path: str, **headers: str | int) -> bytes:
    lines = [
        f"{method} {path} HTTP/1.1",
        "Host: test",
        *(f"{k.replace('_', '-')}: {v}" for k, v in headers.items()),
    ]
    return ("\r\n".join(lines) + "\r\n\r\n").encode()


def read_response(sock: socket.socket, timeout: float = 10.0) -> tuple[int | None, dict[str, str], bytes]:
    """(status, headers, body) of the next response; status None if the connection closed first."""
    sock.settimeout(timeout)
    buf = b""
    try:
        while b"\r\n\r\n" not in buf:
            chunk = sock.recv(65536)
            if not chunk:
                return None, {}, buf
            buf += chunk
        top, _, body = buf.partition(b"\r\n\r\n")
        lines = top.decode("latin-1").split("\r\n")
        headers = {k.strip().lower(): v.strip() for k, _, v in (x.partition(":") for x in lines[1:])}
        while len(body) < int(headers.get("content-length", 0)):
            chunk = sock.recv(65536)
            if not chunk:
                break
            body += chunk
    except (ConnectionResetError, BrokenPipeError):
        return None, {}, buf
    return int(lines[0].split()[1]), headers, body


def closed(sock: socket.socket, timeout: float) -> bool:
    """Whether the server closes the connection within ``timeout`` seconds (reading whatever it sends)."""
    sock.settimeout(timeout)
    try:
        while sock.recv(65536):
            pass
    except (ConnectionResetError, BrokenPipeError):
        pass
    except TimeoutError:
        return False
    return True


def problem(status: int | None, headers: dict, body: bytes, expected: int, words: str) -> dict:
    assert status == expected, (status, body)
    assert headers["content-type"] == PROBLEM
    p = json.loads(body)
    assert p["status"] == expected and words in p["detail"], p
    return p


class Trickle:
    """Sockets sending a request head, then its body one byte every ``every`` seconds (until closed)."""

    def __init__(self, socks: list[socket.socket], every: float = 0.5):
        self.socks, self.every, self.stop = socks, every, threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        alive = list(self.socks)
        while alive and not self.stop.wait(self.every):
            for s in list(alive):
                try:
                    s.send(b"\0")
                except OSError:  # the server closed it
                    alive.remove(s)

    def __enter__(self) -> Trickle:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join(5)


@contextlib.contextmanager
def sockets(srv: LiveServer, n: int) -> Iterator[list[socket.socket]]:
    socks = [connect(srv) for _ in range(n)]
    try:
        yield socks
    finally:
        for s in socks:
            s.close()


def test_slow_uploads_hold_no_admission_slot_and_end_in_408(guarded, band_clouds):
    """Row 3: as many 1-byte-a-second uploads as there are admission slots; another client's push and
    /readyz still succeed, the uploads hold no slot, and each is answered 408 at the body deadline."""
    n = 4
    with guarded(max_in_flight=n, body_timeout_s=2.0) as srv, ParcoClient(srv.url, max_retries=0) as c:
        session = c.create_session()
        path = f"/v1/sessions/{session.id}/frames"
        t0 = time.monotonic()
        with sockets(srv, n) as slow:
            for s in slow:
                s.sendall(head("POST", path, content_type="application/x-npy", content_length=20_000))
            with Trickle(slow):
                time.sleep(0.5)  # the uploads are in
                assert srv.service.pool.in_flight == 0  # reading a body holds no admission slot
                assert httpx.get(f"{srv.url}/readyz", timeout=5).status_code == 200
                assert session.push(band_clouds[0]).frame_idx == 0
                for s in slow:
                    problem(*read_response(s, 10), 408, "did not arrive in time")
                    assert closed(s, 5)
        assert time.monotonic() - t0 < 8  # cut off at the deadline (2 s), not when the bodies end (20,000 s)
        assert session.info().frames_held == 1  # the timed-out uploads changed nothing
        assert srv.service.pool.in_flight == 0


def test_a_lying_content_length_is_answered_or_closed_within_seconds(guarded):
    """Row 5: a body that never comes (more declared than sent), under and over the body limit."""
    with guarded(body_timeout_s=1.5) as srv:
        sid = httpx.post(f"{srv.url}/v1/sessions").json()["id"]
        path = f"/v1/sessions/{sid}/frames"
        with sockets(srv, 2) as (under, over):
            t0 = time.monotonic()
            under.sendall(head("POST", path, content_type="application/octet-stream", content_length=48_000))
            under.sendall(b"\0" * 20_000)  # 4000 points declared (the most accepted), 1667 sent
            problem(*read_response(under, 10), 408, "20000 bytes of 48000")
            assert closed(under, 5) and time.monotonic() - t0 < 5

            t0 = time.monotonic()  # 200 MB declared: 413 from the header, closed (too much to discard)
            over.sendall(
                head("POST", path, content_type="application/octet-stream", content_length=200_000_000)
            )
            over.sendall(b"\0" * 20_000)
            status, headers, body = read_response(over, 10)
            problem(status, headers, body, 413, "at most 1048576 bytes")
            assert headers["connection"] == "close" and closed(over, 5) and time.monotonic() - t0 < 5
        assert httpx.get(f"{srv.url}/v1/sessions/{sid}").json()["frames_seen"] == 0


def test_idle_and_slow_header_connections_are_closed(guarded):
    """Row 5: a fresh connection that sends nothing, one whose request head trickles in, and one idle
    after a response are all closed (the keep-alive and header timeouts)."""
    with guarded(keep_alive_timeout_s=1.0, header_timeout_s=2.0) as srv:
        with sockets(srv, 1) as (idle,):
            t0 = time.monotonic()
            assert closed(idle, 5) and time.monotonic() - t0 < 4

        with sockets(srv, 1) as (slow,):
            t0 = time.monotonic()
            slow.sendall(b"GET /healthz HTTP/1.1\r\nHost: test\r\n")
            with Trickle([slow], every=0.3):  # a header byte every 0.3 s: never a complete head
                problem(*read_response(slow, 10), 408, "did not arrive within 2 s")
                assert closed(slow, 5) and time.monotonic() - t0 < 6

        with sockets(srv, 1) as (used,):
            used.sendall(head("GET", "/healthz"))
            status, headers, _ = read_response(used)
            assert status == 200 and headers.get("connection") != "close"
            t0 = time.monotonic()
            assert closed(used, 5) and time.monotonic() - t0 < 4  # idle after its answer: keep-alive timeout


def test_an_oversized_request_head_is_a_400_problem(guarded):
    """A head still incomplete past max_header_bytes is refused before more of it is buffered."""
    with guarded(max_header_bytes=4096) as srv, sockets(srv, 1) as (s,):
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: test\r\nX-Filler: " + b"a" * 8000)
        problem(*read_response(s), 400, "not valid HTTP/1.1")
        assert closed(s, 5)


@pytest.mark.parametrize("kind", ["guarded", "plain"])
def test_content_length_with_chunked_framing_is_refused(guarded, live_server, kind):
    """Row 11: both framings on one request is request smuggling behind a proxy that reads the other
    one: 400, the connection closed, and what was smuggled inside the body never runs."""
    with guarded() if kind == "guarded" else live_server() as srv, sockets(srv, 1) as (s,):
        before = srv.service.metrics.requests.value(route="/v1/sessions", method="POST", status="201")
        smuggled = head("POST", "/v1/sessions", content_length=0)
        body = b"0\r\n\r\n" + smuggled
        s.sendall(head("POST", "/v1/sessions", content_length=len(body), transfer_encoding="chunked") + body)
        status, headers, payload = read_response(s)
        problem(status, headers, payload, 400, "Content-Length together with Transfer-Encoding")
        assert headers["connection"] == "close" and closed(s, 5)
        after = srv.service.metrics.requests.value(route="/v1/sessions", method="POST", status="201")
        assert after == before  # no session was created, by either request


def test_the_api_key_is_checked_before_the_body_is_read(guarded):
    """Row 12: a wrong key with a 150 MiB body declared (a few KB sent): 401 at once, on every body
    route, including POST /v1/sessions (whose body FastAPI would read before any dependency)."""
    big = 150 * 2**20
    settings = dict(api_key="s3cret", max_body_bytes=64 * 2**20, body_timeout_s=30.0)
    with guarded(**settings) as srv:
        paths = ["/v1/sessions", "/v1/sessions/nope/frames", "/v1/sessions/nope/sdf", "/v1/reconstruct"]
        with sockets(srv, len(paths)) as socks:
            for s, path in zip(socks, paths, strict=True):
                t0 = time.monotonic()
                auth = {"authorization": "Bearer wrong", "content_type": "application/json"}
                s.sendall(head("POST", path, content_length=big, **auth) + b"[" * 4096)
                status, headers, body = read_response(s, 10)
                problem(status, headers, body, 401, "API key")
                assert time.monotonic() - t0 < 3, path  # not at the body deadline (30 s)
        ok = {"authorization": "Bearer s3cret", "content_type": "application/json"}
        with sockets(srv, 1) as (s,):  # the right key: the size is refused from the header, as quickly
            t0 = time.monotonic()
            s.sendall(head("POST", "/v1/sessions", content_length=big, **ok) + b"{" * 4096)
            problem(*read_response(s, 10), 413, "at most 65536 bytes")
            assert time.monotonic() - t0 < 3


def test_the_rest_of_an_unread_body_is_discarded_for_a_bounded_time(guarded):
    """An early answer leaves the connection open while the body's rest is discarded (so a client still
    uploading reads the answer), but no longer than the body deadline."""
    with guarded(max_body_bytes=64 * 2**20, body_timeout_s=1.5) as srv, sockets(srv, 1) as (s,):
        t0 = time.monotonic()
        s.sendall(
            head("POST", "/v1/sessions/nope/frames", content_type="application/x-npy", content_length=10**8)
        )
        status, headers, _ = read_response(s, 10)
        assert status == 404 and headers.get("connection") != "close"
        with Trickle([s], every=0.2):  # 5 bytes a second: far under body_min_rate
            assert closed(s, 10)
        assert 1.0 < time.monotonic() - t0 < 6


def test_frame_idx_has_an_upper_bound(server, band_clouds):
    """Row 9: an index past 2^53 - 1, in the query or the body, is refused and changes nothing (it would
    make every later real index stale); the bound itself is a valid index."""
    cloud = band_clouds[0]
    with httpx.Client(base_url=server.url, timeout=30) as http, ParcoClient(server.url) as c:
        s = c.create_session()
        path = f"/v1/sessions/{s.id}/frames"
        r = http.post(path, json={"points": cloud.tolist()}, params={"frame_idx": str(10**30)})
        assert r.status_code == 422 and "query parameter 'frame_idx'" in r.json()["detail"]
        r = http.post(path, json={"points": cloud.tolist(), "frame_idx": 10**30})
        assert r.status_code == 422 and r.json()["type"].endswith("invalid-frame-idx")
        assert "at most 9007199254740991" in r.json()["detail"]
        r = http.post(path, json={"points": cloud.tolist()}, params={"frame_idx": MAX_FRAME_IDX + 1})
        assert r.status_code == 422
        assert s.info().frames_seen == 0
        assert s.push(cloud, frame_idx=3).frame_idx == 3  # a real index still works after the refusals
        assert s.push(np.asarray(cloud), frame_idx=MAX_FRAME_IDX).frame_idx == MAX_FRAME_IDX
