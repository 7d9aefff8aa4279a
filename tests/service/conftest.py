"""Fixtures of the service tests: a small exported bundle, a tiny simulated sequence seen by the depth
camera, a controllable clock, a real uvicorn server on 127.0.0.1 (in a thread) around ``create_app``, and
a throwaway ``redis-server`` for the Redis session store (skipped where none is installed).

Torch builds the bundle here, in the test process; the server code under test never imports it
(``test_torch_free_service`` runs it in a subprocess with torch blocked).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from parco.service.app import create_app
from parco.service.engine import Engine, EngineConfig
from parco.service.server import BackgroundServer
from parco.service.settings import Settings
from tests.support import SCALE_BOUNDS, SMALL_MODEL

# A small random-init model whose field has a surface (sphere init) and depends visibly on its frames
# (modulators' last layers at 0.3 instead of 1e-3).
SMALL = [
    *SMALL_MODEL,
    "decoder.init=sphere",
    "decoder.sphere_fit_steps=100",
    "decoder.mod_init_scale=0.3",
]


@pytest.fixture(scope="session")
def service_bundle(tmp_path_factory) -> Path:
    """An exported bundle of the small model (window T = 4)."""
    import torch

    from parco.core.frames import ModelFrame
    from parco.export.onnx_export import export_model
    from parco.model.config import apply_overrides, cpu
    from parco.model.network import build_model

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small matrices: a second thread only adds contention on this machine
    try:
        torch.manual_seed(0)
        cfg = apply_overrides(cpu(), SMALL)
        model = build_model(cfg, fit_init=True).eval()
        out = tmp_path_factory.mktemp("service_bundle")
        export_model(model, cfg, ModelFrame(), out)
    finally:
        torch.set_num_threads(threads)
    return out


@pytest.fixture(scope="session")
def service_engine(service_bundle) -> Iterator[Engine]:
    # The small model's refinements are undone by the guard; the shorter refinements it tries first
    # (tested in test_refine.py) would triple the guard's time in every request of the API tests.
    # One test-time view: the API tests are about the API; test_views.py tests the views.
    refine = dataclasses.replace(EngineConfig.refine, fallback_steps=())
    e = Engine.load(service_bundle, EngineConfig(workers=1, encoder_threads=1, refine=refine, views=1))
    yield e
    e.close()


@pytest.fixture(scope="session")
def band_clouds(tmp_path_factory) -> list[np.ndarray]:
    """The depth camera's partial clouds (world meters) of a tiny simulated sequence, 8 frames."""
    from parco.model.data.dataset import BandDataset, GenerateConfig, generate

    root = tmp_path_factory.mktemp("band_data")
    generate(
        root,
        GenerateConfig(sequences=2, frames=8, surface_points=256, workers=1, camera="held_out"),
        progress=False,
    )
    seq = BandDataset(root).split("val")[0]
    return [seq.camera_points(f).astype(np.float64) for f in range(len(seq))]


@pytest.fixture(scope="session")
def scaled_bundle(service_bundle, service_engine, band_clouds, tmp_path_factory) -> Path:
    """The test bundle with a scale frame (``Manifest.scale_reference``) whose reference makes the test
    window's (``band_clouds[:3]``) scale 1.2, bounds ``SCALE_BOUNDS`` (only the manifest differs: the
    graphs, and their sha256, are the same)."""
    from parco.core.metrics import principal_size

    newest = service_engine.prepare_window(band_clouds[:3])[-1]
    size = principal_size(np.unique(newest.kept_points, axis=0))
    out = tmp_path_factory.mktemp("scaled_bundle")
    shutil.copytree(service_bundle, out, dirs_exist_ok=True)
    m = json.loads((out / "manifest.json").read_text())
    m["scale_reference"], m["scale_bounds"] = size / 1.2, list(SCALE_BOUNDS)
    (out / "manifest.json").write_text(json.dumps(m))
    return out


class FakeClock:
    """Epoch seconds that only move when told to."""

    def __init__(self, t: float = 1_800_000_000.0):
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


def test_settings(bundle: Path, **overrides) -> Settings:
    """Small limits and resolutions so every test stays fast."""
    base = dict(
        model_dir=bundle,
        min_resolution=16,
        max_resolution=64,
        default_resolution=32,
        max_sdf_resolution=32,
        max_points=4000,
        max_query_points=20000,
        max_body_bytes=1 << 20,
        workers=2,
        max_in_flight=32,
        max_pending_per_session=64,
        engine_threads=1,
        encoder_threads=1,
    )
    return Settings(**{**base, **overrides})


test_settings.__test__ = False  # not a test, despite the name


class LiveServer(BackgroundServer):
    """uvicorn serving an app on a free 127.0.0.1 port, in a thread (``config``: uvicorn's options)."""

    def __init__(self, app, **config):
        super().__init__(app, "127.0.0.1", 0, **{"log_level": "warning", **config})

    @property
    def service(self):
        return self.app.state.service


_SHARED = object()


@pytest.fixture
def live_server(service_bundle, service_engine):
    """``live_server(engine=..., **settings)``: a context manager running a fresh app on a ``FakeClock``
    (``server.clock``). ``engine`` defaults to the shared test engine; None loads ``model_dir``."""

    def make(engine=_SHARED, **overrides) -> LiveServer:
        settings = test_settings(service_bundle, **overrides)
        clock = FakeClock()
        app = create_app(settings, engine=service_engine if engine is _SHARED else engine, clock=clock)
        srv = LiveServer(app)
        srv.clock = clock
        return srv

    return make


@pytest.fixture(scope="module")
def server(service_bundle, service_engine) -> Iterator[LiveServer]:
    """One server per test module with the test settings and a fake clock (time stands still)."""
    clock = FakeClock()
    app = create_app(test_settings(service_bundle), engine=service_engine, clock=clock)
    with LiveServer(app) as s:
        s.clock = clock
        yield s


@pytest.fixture(scope="session")
def redis_server(tmp_path_factory) -> Iterator[str]:
    """A ``redis-server`` of this session on a free port, nothing persisted; its URL. Skipped where the
    server or the client is missing (CI installs both)."""
    pytest.importorskip("redis", reason="the Redis store needs the client: pip install -e '.[redis]'")
    exe = shutil.which("redis-server")
    if exe is None:
        pytest.skip(
            "redis-server is not installed (apt-get install redis-server); the Redis store tests need it"
        )
    import redis

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    folder = tmp_path_factory.mktemp("redis")
    argv = [exe, "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no"]
    proc = subprocess.Popen(
        [*argv, "--dir", str(folder)], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, cwd=folder
    )
    url = f"redis://127.0.0.1:{port}/0"
    client = redis.Redis.from_url(url)
    deadline = time.monotonic() + 20
    while True:
        try:
            client.ping()
            break
        except redis.ConnectionError:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                raise RuntimeError(f"redis-server did not start on port {port}") from None
            time.sleep(0.05)
    try:
        yield url
    finally:
        client.close()
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture
def redis_url(redis_server) -> str:
    """The session's Redis, emptied for this test."""
    import redis

    with redis.Redis.from_url(redis_server) as r:
        r.flushall()
    return redis_server


class _WithRedis(Settings):
    """``Settings`` with ``redis_url`` (PARCO_REDIS_URL), for as long as the service's own lack it."""

    redis_url: str | None = None


@pytest.fixture
def redis_settings(redis_url, service_bundle):
    """``redis_settings(**overrides)``: the test settings, sessions in this test's Redis."""

    def make(**overrides) -> Settings:
        if "redis_url" in Settings.model_fields:
            return test_settings(service_bundle, redis_url=redis_url, **overrides)
        return _WithRedis(**test_settings(service_bundle, **overrides).model_dump(), redis_url=redis_url)

    return make
