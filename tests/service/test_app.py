"""The app around the routes: torch-free serving (``parco serve`` in a subprocess with torch blocked),
settings from environment and flags, the OpenAPI document, and the Prometheus metrics."""

from __future__ import annotations

import argparse
import os
import re
import socket
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families
from pydantic import ValidationError

from parco.clients import ParcoClient
from parco.service.cli import add_parser, settings_from_args
from parco.service.settings import Settings
from tests.support import BLOCK_TORCH, run_without_torch


def test_service_and_client_import_without_torch():
    out = run_without_torch("""
        import importlib
        for name in ["parco.service.app", "parco.service.cli", "parco.service.routes", "parco.service.bodies",
                     "parco.service.session", "parco.service.store", "parco.service.workers",
                     "parco.service.state", "parco.service.work", "parco.service.server",
                     "parco.clients", "parco.clients.cli", "parco.clients.client"]:
            importlib.import_module(name)
        from parco.service.app import create_app
        create_app()
        assert "torch" not in sys.modules
        print("ok")
    """)
    assert out.stdout.strip() == "ok"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_parco_serve_runs_torch_free_end_to_end(service_bundle, band_clouds):
    port = free_port()
    argv = [
        "parco",
        "serve",
        "--model-dir",
        str(service_bundle),
        "--port",
        str(port),
        "--max-resolution",
        "64",
        "--default-resolution",
        "32",
        "--engine-threads",
        "1",
        "--log-level",
        "warning",
    ]
    code = (
        BLOCK_TORCH
        + f"import runpy; sys.argv = {argv!r}; runpy.run_module('parco.service.cli', run_name='__main__')"
    )
    env = {**os.environ, "PARCO_MAX_SESSIONS": "3"}
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True
    )
    try:
        with ParcoClient(f"http://127.0.0.1:{port}", timeout=30) as c:
            deadline = time.monotonic() + 60
            while not c.ready():
                assert proc.poll() is None, proc.communicate()[1]
                assert time.monotonic() < deadline, "parco serve did not become ready"
                time.sleep(0.1)
            assert c.model()["limits"]["max_sessions"] == 3 and c.model()["limits"]["max_resolution"] == 64
            with c.create_session() as s:
                for cloud in band_clouds[:4]:
                    s.push(cloud)
                data, info = s.mesh_with_info("glb", 32)
                assert data[:4] == b"glTF" and info.n_faces > 0 and info.frame_idx == 3
                assert s.query(band_clouds[0][:10]).shape == (10,)
            text = httpx.get(f"http://127.0.0.1:{port}/metrics").text
            assert 'parco_frames_total{result="accepted"} 4' in text
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=30)
    assert "torch is blocked" not in err and "Traceback" not in err, err


def test_parco_serve_refuses_a_missing_bundle_and_bad_settings(tmp_path):
    cmd = [sys.executable, "-m", "parco.service.cli", "serve", "--model-dir", str(tmp_path)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and "no model bundle" in out.stderr and "Traceback" not in out.stderr
    out = subprocess.run([*cmd, "--max-resolution", "64"], capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and "invalid settings" in out.stderr and "default_resolution=128" in out.stderr


def serve_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="parco")
    add_parser(p.add_subparsers(dest="command"))
    return p


def test_serve_flags_cover_every_setting_and_beat_the_environment(monkeypatch, capsys):
    p = serve_parser()
    with pytest.raises(SystemExit):
        p.parse_args(["serve", "--help"])
    help_text = capsys.readouterr().out
    for name in Settings.model_fields:
        assert "--" + name.replace("_", "-") in help_text and f"PARCO_{name.upper()}" in help_text
    monkeypatch.setenv("PARCO_PORT", "9001")
    monkeypatch.setenv("PARCO_MAX_SESSIONS", "5")
    s = settings_from_args(p.parse_args(["serve", "--max-sessions", "7", "--log-level", "debug"]))
    assert (s.port, s.max_sessions, s.log_level) == (9001, 7, "debug")
    with pytest.raises(SystemExit):
        p.parse_args(["serve", "--log-level", "loud"])
    with pytest.raises(ValidationError, match="default_resolution"):
        Settings(default_resolution=600)
    with pytest.raises(ValidationError, match="backend"):
        Settings(backend="cuda")
    with pytest.raises(ValidationError, match="idle_ttl_s"):
        Settings(idle_ttl_s=100, max_idle_ttl_s=10)
    with pytest.raises(ValidationError, match="refine_guard_resolution=4 must be 0"):
        Settings(refine_guard_resolution=4)
    assert Settings(refine_guard_resolution=0).refine_guard_resolution == 0
    with pytest.raises(ValidationError, match=r"refine_fallback_steps=\[0\] must be positive"):
        Settings(refine_fallback_steps=[0])
    with pytest.raises(ValidationError, match="refine_open_ratio"):
        Settings(refine_open_ratio=1.5)
    with pytest.raises(ValidationError, match="refine_reference_points"):
        Settings(refine_reference_points=8)
    with pytest.raises(ValidationError, match="refine_window_below"):
        Settings(refine_window_below=-1)
    from parco.service.app import engine_config
    from parco.service.engine import EngineConfig

    s = settings_from_args(p.parse_args(["serve", "--refine-reference-points", "256"]))
    assert engine_config(s).refine.reference_points == 256
    s = settings_from_args(p.parse_args(["serve", "--refine-window-below", "200"]))
    assert engine_config(s).refine.window_below == 200
    assert engine_config(Settings()).refine == EngineConfig.refine  # the defaults are the engine's
    s = settings_from_args(
        p.parse_args(["serve", "--refine-fallback-steps", "[30, 5]", "--refine-open-ratio", "0"])
    )
    assert (s.refine_fallback_steps, s.refine_open_ratio) == ([30, 5], 0.0)
    monkeypatch.setenv("PARCO_REFINE_FALLBACK_STEPS", "[]")
    assert Settings().refine_fallback_steps == []
    monkeypatch.delenv("PARCO_REFINE_FALLBACK_STEPS")
    monkeypatch.setenv("PARCO_WORKERS", "0")
    with pytest.raises(ValidationError, match="workers"):
        Settings()


def test_openapi_documents_every_body_format_and_error(server):
    doc = httpx.get(f"{server.url}/openapi.json").json()
    paths = doc["paths"]
    frames = paths["/v1/sessions/{session_id}/frames"]["post"]
    assert set(frames["requestBody"]["content"]) == {
        "application/json",
        "application/x-npy",
        "application/octet-stream",
        "application/ply",
        "model/ply",
    }
    for code in ("400", "404", "409", "410", "413", "415", "422", "429", "503"):
        assert "application/problem+json" in frames["responses"][code]["content"], code
    assert (
        frames["summary"] == "Push one partial point cloud (N x 3, world meters) into the session's window."
    )
    mesh = paths["/v1/sessions/{session_id}/mesh"]["get"]
    assert {"model/gltf-binary", "application/ply", "model/obj"} <= set(mesh["responses"]["200"]["content"])
    assert "Parco-Genus" in mesh["responses"]["200"]["headers"]
    assert set(paths["/v1/reconstruct"]["post"]["requestBody"]["content"]) == {
        "application/json",
        "application/x-npz",
    }
    assert "application/x-npy" in paths["/v1/sessions/{session_id}/sdf"]["post"]["requestBody"]["content"]
    for path in (
        "/v1/sessions",
        "/v1/sessions/{session_id}",
        "/v1/model",
        "/healthz",
        "/readyz",
        "/metrics",
        "/v1/sessions/{session_id}/sdf",
    ):
        assert path in paths
    for path, ops in paths.items():
        for op in ops.values():
            assert op.get("summary") and op.get("tags"), path
    assert httpx.get(f"{server.url}/docs").status_code == 200


def test_openapi_states_the_running_limits(server, service_engine):
    """Every limit the server enforces is in /openapi.json, from the running settings and model (issue
    11, row 10): resolutions, window, point counts, frame indices, idle TTLs and body sizes."""
    doc = httpx.get(f"{server.url}/openapi.json").json()
    s, paths = server.service.settings, doc["paths"]

    def query(path: str, method: str, name: str) -> dict:
        return next(p["schema"] for p in paths[path][method]["parameters"] if p["name"] == name)

    def json_body(path: str) -> dict:
        return paths[path]["post"]["requestBody"]["content"]["application/json"]["schema"]

    session = "/v1/sessions/{session_id}"
    mesh = query(f"{session}/mesh", "get", "resolution")
    limits = (s.min_resolution, s.max_resolution, s.default_resolution)
    assert (mesh["minimum"], mesh["maximum"], mesh["default"]) == limits == (16, 64, 32)
    assert query("/v1/reconstruct", "post", "resolution")["maximum"] == s.max_resolution
    assert query(f"{session}/sdf", "get", "resolution")["maximum"] == s.max_sdf_resolution == 32
    frame_idx = query(f"{session}/frames", "post", "frame_idx")
    assert (frame_idx["minimum"], frame_idx["maximum"]) == (0, 2**53 - 1)
    frames = json_body(f"{session}/frames")["properties"]
    assert (frames["points"]["minItems"], frames["points"]["maxItems"]) == (service_engine.min_points, 4000)
    assert frames["frame_idx"]["maximum"] == 2**53 - 1
    points = json_body(f"{session}/sdf")["properties"]["points"]
    assert (points["minItems"], points["maxItems"]) == (1, s.max_query_points)
    listed, wrapped = json_body("/v1/reconstruct")["oneOf"]
    for clouds in (listed, wrapped["properties"]["clouds"]):
        assert (clouds["minItems"], clouds["maxItems"]) == (1, service_engine.window)
        assert clouds["items"]["maxItems"] == 4000
    assert json_body("/v1/sessions") == {"$ref": "#/components/schemas/SessionCreate"}
    create = doc["components"]["schemas"]["SessionCreate"]["properties"]
    window = next(b for b in create["window"]["anyOf"] if b.get("type") == "integer")
    assert (window["minimum"], window["maximum"]) == (1, service_engine.window)
    ttl = next(b for b in create["idle_ttl_s"]["anyOf"] if b.get("type") == "number")
    assert (ttl["minimum"], ttl["maximum"]) == (1, s.max_idle_ttl_s)
    assert "At most 1048576 bytes" in paths[f"{session}/frames"]["post"]["requestBody"]["description"]
    assert "At most 65536 bytes" in paths["/v1/sessions"]["post"]["requestBody"]["description"]


def test_openapi_follows_the_settings_of_each_app(service_bundle, service_engine):
    from parco.service.app import create_app
    from tests.service.conftest import test_settings

    a = create_app(test_settings(service_bundle, max_resolution=48), engine=service_engine).openapi()
    b = create_app(test_settings(service_bundle, max_resolution=40), engine=service_engine).openapi()
    for doc, hi in ((a, 48), (b, 40)):
        params = doc["paths"]["/v1/sessions/{session_id}/mesh"]["get"]["parameters"]
        assert next(p for p in params if p["name"] == "resolution")["schema"]["maximum"] == hi


def test_uvicorn_runs_with_the_connection_settings():
    from parco.service.server import GuardedH11Protocol, uvicorn_options

    s = Settings(
        header_timeout_s=3,
        keep_alive_timeout_s=2,
        body_timeout_s=4,
        body_min_rate=1000,
        max_header_bytes=8192,
    )
    o = uvicorn_options(s)
    assert (o["timeout_keep_alive"], o["h11_max_incomplete_event_size"]) == (2, 8192)
    protocol = o["http"]
    assert issubclass(protocol, GuardedH11Protocol)
    assert (protocol.header_timeout_s, protocol.body_timeout_s, protocol.body_min_rate) == (3, 4, 1000)
    assert protocol.max_drain_bytes == s.max_drain_bytes == 4 * s.max_body_bytes


def test_metrics_exposition(server, band_clouds):
    with ParcoClient(server.url) as c, c.create_session() as s:
        s.push(band_clouds[0])
        s.mesh(resolution=16)
    assert httpx.request("BREW", f"{server.url}/v1/sessions").status_code == 405
    text = httpx.get(f"{server.url}/metrics")
    assert text.headers["content-type"].startswith("text/plain; version=0.0.4")
    body = text.text
    # label order inside the braces is free in the format: compare samples as (name, labels) -> value
    samples = {
        (x.name, tuple(sorted(x.labels.items()))): x.value
        for family in text_string_to_metric_families(body)
        for x in family.samples
    }

    def sample(name: str, **labels: str) -> float | None:
        return samples.get((name, tuple(sorted(labels.items()))))

    for stage in ("parse", "encode", "aggregate", "mesh", "serialize"):
        assert sample("parco_stage_seconds_count", stage=stage) >= 1, stage
    frames = "/v1/sessions/{session_id}/frames"
    assert sample("parco_requests_total", method="POST", route=frames, status="200") >= 1
    assert sample("parco_stage_seconds_bucket", stage="encode", le="+Inf") is not None
    active = sample("parco_sessions_active")
    assert active is not None and active == int(active) and "# TYPE parco_sessions_active gauge" in body
    # an unknown method is counted as "other" (label values stay a bounded set), the route as its template
    assert sample("parco_requests_total", method="other", route="/v1/sessions", status="405") == 1
    assert "BREW" not in body and "/v1/sessions/" + s.id not in body
    # every sample line parses as name{labels} value
    for line in body.splitlines():
        if line and not line.startswith("#"):
            assert re.fullmatch(
                r'[a-z_]+(\{[a-z_]+="[^"]*"(,[a-z_]+="[^"]*")*\})? [0-9.e+-]+|.*\+Inf"\} \d+', line
            ), line


def test_request_id_is_echoed(server):
    r = httpx.get(f"{server.url}/healthz", headers={"X-Request-ID": "abc-123"})
    assert r.headers["x-request-id"] == "abc-123"
    assert len(httpx.get(f"{server.url}/healthz").headers["x-request-id"]) == 32


def test_a_large_rejected_upload_still_gets_its_answer(server):
    """The body is drained before an early 413 / 404, so a client still sending it reads the answer."""
    body = np.zeros((300_000, 3), np.float32).tobytes()  # 3.6 MB, over the 1 MiB test limit
    t0 = time.monotonic()
    with httpx.Client(base_url=server.url) as http:
        for path in ("/v1/sessions/nope/frames", "/v1/sessions/nope/sdf"):
            r = http.post(path, content=body, headers={"content-type": "application/octet-stream"})
            assert r.status_code == 404
        sid = http.post("/v1/sessions").json()["id"]
        r = http.post(
            f"/v1/sessions/{sid}/frames", content=body, headers={"content-type": "application/octet-stream"}
        )
        assert r.status_code == 413 and "at most 1048576 bytes" in r.json()["detail"]
        r = http.post(f"/v1/sessions/{sid}/frames", content=body, headers={"content-type": "text/plain"})
        assert r.status_code == 415
    assert time.monotonic() - t0 < 10
