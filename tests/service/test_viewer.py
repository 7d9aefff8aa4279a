"""The live viewer's server side: the vendored assets (their hashes, and no URL off the server in the
pages that load them), Swagger UI from those assets, the session event stream (frames, the end of a
session, its limit, ownership, disconnects and shutdown) and the newest observed points."""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import queue
import re
import socket
import threading
import time
from pathlib import Path

import httpx
import numpy as np
from scipy.spatial import cKDTree

from parco.service.keys import entry
from parco.service.routes import events
from parco.service.routes.pages import STATIC
from tests.service.test_fuzz import npy, torus

VENDOR = STATIC / "vendor"
EXTERNAL = re.compile(r"""https?://[^\s"'<>)]+""")


def test_every_vendored_file_matches_its_sha256_in_vendor_json():
    doc = json.loads((VENDOR / "VENDOR.json").read_text())
    names = {p["name"]: p for p in doc["packages"]}
    assert set(names) == {"three", "swagger-ui-dist"}
    total = 0
    for p in doc["packages"]:
        assert p["folder"] == f"{p['name']}@{p['version']}" and p["integrity"].startswith("sha512-")
        assert "LICENSE" in p["files"]
        for rel, digest in p["files"].items():
            path = VENDOR / p["folder"] / rel
            assert hashlib.sha256(path.read_bytes()).hexdigest() == digest, f"{p['folder']}/{rel} changed"
            total += path.stat().st_size
    vendored = {f for f in VENDOR.rglob("*") if f.is_file()} - {VENDOR / "VENDOR.json"}
    listed = {VENDOR / p["folder"] / rel for p in doc["packages"] for rel in p["files"]}
    assert vendored == listed, f"files not in VENDOR.json: {sorted(map(str, vendored - listed))}"
    assert total < 5e6  # only the files the pages use


def module_imports(path: Path) -> set[str]:
    """The specifiers a JavaScript module imports statically (``import ... from '...'``)."""
    text = path.read_text()
    return set(re.findall(r"""^\s*(?:import|export)\b[^;]*?\bfrom\s*['"]([^'"]+)['"]""", text, re.M | re.S))


def test_the_viewer_page_loads_only_vendored_modules_from_this_server(server):
    """The page, its module and every module they import (through the page's import map, then relative
    imports) are on this server: followed statically, each resolves to a file that is served."""
    page = httpx.get(f"{server.url}/viewer").text
    assert not EXTERNAL.findall(page)
    imports = json.loads(re.search(r'<script type="importmap">(.*?)</script>', page, re.S).group(1))[
        "imports"
    ]
    base = f"{server.url}/viewer"
    todo, seen = [httpx.URL(base).join("static/viewer/viewer.js")], set()
    while todo:
        url = todo.pop()
        if url in seen:
            continue
        seen.add(url)
        r = httpx.get(url)
        assert r.status_code == 200, url
        assert "javascript" in r.headers["content-type"]
        path = STATIC / url.path.removeprefix("/static/")
        if (
            "vendor" not in url.path
        ):  # ours: no URL off the server at all (vendored code has them in comments)
            assert not EXTERNAL.findall(r.text), url
        for spec in module_imports(path):
            if spec in imports:
                target = httpx.URL(base).join(imports[spec])
            elif any(spec.startswith(p) for p in imports if p.endswith("/")):
                prefix = next(p for p in imports if p.endswith("/") and spec.startswith(p))
                target = httpx.URL(base).join(imports[prefix] + spec[len(prefix) :])
            else:
                assert spec.startswith("."), f"{url} imports {spec}, which the import map does not name"
                target = url.join(spec)
            todo.append(target)
    names = {u.path.rsplit("/", 1)[1] for u in seen}
    assert {"viewer.js", "three.module.js", "three.core.js", "OrbitControls.js", "GLTFLoader.js"} <= names


def test_the_viewer_page_has_the_facts_panel(server):
    page = httpx.get(f"{server.url}/viewer", params={"session": "x"}).text
    for fact in (
        "frame",
        "genus",
        "components",
        "watertight",
        "residual",
        "variation",
        "fit",
        "refinement",
        "scale",
        "mesh-ms",
    ):
        assert f'id="fact-{fact}"' in page
    assert 'id="status"' in page and 'id="canvas"' in page


def test_docs_is_swagger_ui_from_this_server(server):
    r = httpx.get(f"{server.url}/docs")
    assert r.status_code == 200 and "SwaggerUIBundle" in r.text
    assert [u for u in EXTERNAL.findall(r.text) if not u.startswith(server.url)] == []
    assets = re.findall(r"""(?:src|href)=["']([^"']+)["']""", r.text)
    assert len(assets) == 3  # the bundle, its stylesheet and the icon
    for url in assets:
        assert url.startswith("/static/vendor/swagger-ui-dist@"), url
        assert httpx.get(server.url + url).status_code == 200, url
    assert "'/openapi.json'" in r.text and '"validatorUrl": null' in r.text
    assert httpx.get(f"{server.url}/redoc").status_code == 404


# ---- the event stream ---------------------------------------------------------------------------


class EventReader:
    """Reads a server-sent event stream on a thread: ``next()`` gives (event, data) in order, comments as
    ("comment", text), and ("closed", None) once the stream ends."""

    def __init__(self, url: str, headers: dict[str, str] | None = None):
        self.queue: queue.Queue = queue.Queue()
        self.client = httpx.Client(timeout=httpx.Timeout(30, read=None))
        self.response = self.client.send(self.client.build_request("GET", url, headers=headers), stream=True)
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        block: list[str] = []
        try:
            for line in self.response.iter_lines():
                if line:
                    block.append(line)
                    continue
                fields = dict(x.split(": ", 1) if ": " in x else (x.rstrip(":"), "") for x in block)
                if block and block[0].startswith(":"):
                    self.queue.put(("comment", block[0][1:].strip()))
                elif "event" in fields:
                    self.queue.put((fields["event"], json.loads(fields["data"])))
                block = []
        except (httpx.HTTPError, RuntimeError):
            pass
        self.queue.put(("closed", None))

    def next(self, timeout: float = 10.0) -> tuple[str, object]:
        return self.queue.get(timeout=timeout)

    def close(self) -> None:
        """Go away as a closed browser tab does: the connection is shut (httpx closing a response that
        another thread reads leaves its socket open)."""
        stream = self.response.extensions.get("network_stream")
        sock = stream.get_extra_info("socket") if stream is not None else None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
        self.response.close()
        self.client.close()


def push(url: str, sid: str, frame_idx: int, seed: int = 0, headers: dict | None = None) -> np.ndarray:
    """A band cloud pushed as frame ``frame_idx``; its points."""
    pts = torus(np.random.default_rng(seed), 800)
    r = httpx.post(
        f"{url}/v1/sessions/{sid}/frames",
        content=npy(pts),
        params={"frame_idx": frame_idx},
        headers={"content-type": "application/x-npy", **(headers or {})},
    )
    assert r.status_code == 200, r.text
    return pts


def test_events_announce_each_frame_and_the_end_of_the_session(server):
    sid = httpx.post(f"{server.url}/v1/sessions").json()["id"]
    reader = EventReader(f"{server.url}/v1/sessions/{sid}/events")
    try:
        assert reader.response.status_code == 200
        assert reader.response.headers["content-type"].startswith("text/event-stream")
        push(server.url, sid, 5)
        assert reader.next() == ("frame", {"frame_idx": 5, "frames_seen": 1, "frames_held": 1})
        push(server.url, sid, 9, seed=1)
        assert reader.next() == ("frame", {"frame_idx": 9, "frames_seen": 2, "frames_held": 2})
        assert httpx.delete(f"{server.url}/v1/sessions/{sid}").status_code == 204
        kind, data = reader.next()
        assert kind == "ended" and data["status"] == 410 and data["reason"] == "deleted"
        assert "deleted" in data["detail"]
        assert reader.next() == ("closed", None)
    finally:
        reader.close()
    # a stream opened now starts with the newest frame; Last-Event-ID skips what the client has seen
    sid = httpx.post(f"{server.url}/v1/sessions").json()["id"]
    push(server.url, sid, 0)
    push(server.url, sid, 1, seed=1)
    reader = EventReader(f"{server.url}/v1/sessions/{sid}/events")
    again = EventReader(f"{server.url}/v1/sessions/{sid}/events", headers={"Last-Event-ID": "2"})
    try:
        assert reader.next() == ("frame", {"frame_idx": 1, "frames_seen": 2, "frames_held": 2})
        push(server.url, sid, 2, seed=2)
        assert again.next() == ("frame", {"frame_idx": 2, "frames_seen": 3, "frames_held": 3})
    finally:
        reader.close()
        again.close()


def test_events_of_an_unknown_or_ended_session_are_problems(server):
    r = httpx.get(f"{server.url}/v1/sessions/nope/events")
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
    assert r.json()["type"].endswith("unknown-session")
    sid = httpx.post(f"{server.url}/v1/sessions").json()["id"]
    httpx.delete(f"{server.url}/v1/sessions/{sid}")
    r = httpx.get(f"{server.url}/v1/sessions/{sid}/events")
    assert r.status_code == 410 and r.json()["reason"] == "deleted"


def test_events_keep_the_session_owners_rule(live_server):
    keys = {"alice": "alice-key-0123456789", "bob": "bob-key-0123456789"}
    listed = ",".join(entry(n, "client", k).replace(" ", ":") for n, k in keys.items())
    alice, bob = ({"Authorization": f"Bearer {keys[n]}"} for n in ("alice", "bob"))
    with live_server(api_keys=listed) as srv:
        sid = httpx.post(f"{srv.url}/v1/sessions", headers=alice).json()["id"]
        assert httpx.get(f"{srv.url}/v1/sessions/{sid}/events").status_code == 401
        r = httpx.get(f"{srv.url}/v1/sessions/{sid}/events", headers=bob)
        assert r.status_code == 404 and r.json()["type"].endswith("unknown-session")
        reader = EventReader(f"{srv.url}/v1/sessions/{sid}/events", headers=alice)
        try:
            push(srv.url, sid, 0, headers=alice)
            assert reader.next()[0] == "frame"
        finally:
            reader.close()


def test_event_streams_are_bounded_apart_from_compute(live_server):
    """max_event_streams streams at once (503 + Retry-After past it, before any stream starts); open
    streams hold no max_in_flight slot; a client that goes away frees its stream."""
    with live_server(max_event_streams=2, max_in_flight=1) as srv:
        sid = httpx.post(f"{srv.url}/v1/sessions").json()["id"]
        push(srv.url, sid, 0)
        readers = [EventReader(f"{srv.url}/v1/sessions/{sid}/events") for _ in range(2)]
        try:
            for r in readers:
                assert r.next()[0] == "frame"
            third = httpx.get(f"{srv.url}/v1/sessions/{sid}/events")
            assert third.status_code == 503 and third.headers["retry-after"] == "1"
            assert third.json()["type"].endswith("event-streams-busy")
            assert "max_event_streams=2" in third.json()["detail"]
            mesh = httpx.get(f"{srv.url}/v1/sessions/{sid}/mesh", params={"resolution": 16})
            assert mesh.status_code == 200  # the one admission slot is free
            readers.pop().close()
            streams = srv.app.state.event_streams
            deadline = time.monotonic() + 5
            while len(streams) > 1:
                assert time.monotonic() < deadline, "a disconnected client's stream stayed open"
                time.sleep(0.05)
            last = EventReader(f"{srv.url}/v1/sessions/{sid}/events")
            readers.append(last)
            assert last.response.status_code == 200 and last.next()[0] == "frame"
        finally:
            for r in readers:
                r.close()


def test_event_streams_send_heartbeats(live_server, monkeypatch):
    monkeypatch.setattr(events, "HEARTBEAT_S", 0.3)
    with live_server() as srv:
        sid = httpx.post(f"{srv.url}/v1/sessions").json()["id"]
        reader = EventReader(f"{srv.url}/v1/sessions/{sid}/events")
        try:
            assert reader.next(5) == ("comment", "keep-alive")
        finally:
            reader.close()


def test_event_streams_end_when_the_server_shuts_down(live_server):
    srv = live_server()
    with srv:
        sid = httpx.post(f"{srv.url}/v1/sessions").json()["id"]
        push(srv.url, sid, 0)
        reader = EventReader(f"{srv.url}/v1/sessions/{sid}/events")
        assert reader.next()[0] == "frame"
        t0 = time.monotonic()
    try:
        assert not srv.thread.is_alive(), "uvicorn's shutdown waited on the event stream"
        assert time.monotonic() - t0 < 5
        assert reader.next(5) == ("closed", None)
    finally:
        reader.close()


def test_events_follow_frames_pushed_through_another_replica(redis_settings, service_engine):
    """With the Redis store, a stream on one replica announces frames pushed to another."""
    from parco.service.app import create_app
    from tests.service.conftest import LiveServer

    settings = redis_settings()
    a, b = (LiveServer(create_app(settings, engine=service_engine)) for _ in range(2))
    with a, b:
        sid = httpx.post(f"{a.url}/v1/sessions").json()["id"]
        reader = EventReader(f"{a.url}/v1/sessions/{sid}/events")
        try:
            push(b.url, sid, 3)
            assert reader.next() == ("frame", {"frame_idx": 3, "frames_seen": 1, "frames_held": 1})
            assert httpx.delete(f"{b.url}/v1/sessions/{sid}").status_code == 204
            kind, data = reader.next()
            assert (kind, data["reason"]) == ("ended", "deleted")
        finally:
            reader.close()


# ---- the newest observed points -----------------------------------------------------------------


def test_points_are_the_newest_frame_as_the_model_saw_it_in_world_meters(server, service_engine):
    sid = httpx.post(f"{server.url}/v1/sessions").json()["id"]
    r = httpx.get(f"{server.url}/v1/sessions/{sid}/points")
    assert r.status_code == 409 and r.json()["type"].endswith("no-frames")
    assert httpx.get(f"{server.url}/v1/sessions/nope/points").status_code == 404
    push(server.url, sid, 0, seed=3)
    pts = push(server.url, sid, 1, seed=4)
    r = httpx.get(f"{server.url}/v1/sessions/{sid}/points")
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-npy"
    got = np.load(io.BytesIO(r.content))
    assert got.dtype == np.float32 and got.shape == (service_engine.points_per_frame, 3)
    assert r.headers["parco-frame-index"] == "1" and r.headers["parco-points"] == str(len(got))
    assert "points;dur=" in r.headers["server-timing"]
    # a subset of what was pushed (the domain crop and resampling pick points, they move none)
    assert cKDTree(pts).query(got)[0].max() < 1e-5
    gaps = cKDTree(got).query(pts)[0]  # and it covers the band (a 20 cm ring), not one part of it
    assert np.median(gaps) < 0.015 and gaps.max() < 0.06
    assert np.linalg.norm(got.mean(0) - pts.mean(0)) < 0.02
    doc = httpx.get(f"{server.url}/v1/sessions/{sid}/points", params={"format": "json"}).json()
    assert doc["frame_idx"] == 1
    np.testing.assert_allclose(np.array(doc["points"]), got, atol=1e-7)
    assert httpx.get(f"{server.url}/v1/sessions/{sid}/points", params={"format": "ply"}).status_code == 422
