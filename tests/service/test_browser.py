"""The live viewer in a real browser: headless Chromium (Debian's, through Playwright) opens
``/viewer?session=ID`` against a live service with the bundled model, and the page shows the band (the
canvas is not blank: pixel statistics of a screenshot), the genus the mesh headers report, a newer frame
once one is pushed, and a clear message for an unknown session.

Chromium renders WebGL without a GPU with SwiftShader. Where Chromium or Playwright is missing the test
is skipped, unless ``PARCO_REQUIRE_BROWSER=1`` (CI sets it, and installs Chromium): then it fails. The
screenshots are kept in ``tests/artifacts/`` (ignored by git): ``viewer.png`` (the canvas) and
``viewer_page.png`` (the page, as ``docs/viewer.png`` shows it).
"""

from __future__ import annotations

import io
import os
import shutil
from pathlib import Path

import httpx
import numpy as np
import pytest

from parco.service.app import create_app
from parco.service.engine import DEFAULT_MODEL_DIR, Engine, EngineConfig
from tests.service.conftest import FakeClock, LiveServer, test_settings
from tests.service.test_fuzz import npy

ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"
BACKGROUND = np.array([0x15, 0x18, 0x1D])
"""The viewer's scene background (index.html's --bg)."""
CHROMIUM_ARGS = [
    "--use-angle=swiftshader",  # WebGL on the CPU: no GPU here
    "--enable-unsafe-swiftshader",
    "--disable-gpu-sandbox",
    "--no-sandbox",  # root in a container
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def chromium() -> tuple[object, str]:
    """Playwright's sync API and Debian's chromium, or skip (fail with PARCO_REQUIRE_BROWSER=1)."""
    missing = []
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        sync_playwright = None
        missing.append("playwright (pip install -e '.[dev]')")
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        missing.append("chromium (apt-get install chromium)")
    if missing:
        reason = "the browser test needs " + " and ".join(missing)
        if os.environ.get("PARCO_REQUIRE_BROWSER") == "1":
            pytest.fail(reason + " (PARCO_REQUIRE_BROWSER=1)")
        pytest.skip(reason)
    return sync_playwright, exe


RECONSTRUCTION_MS = 180_000
"""How long the page may wait for a reconstruction of the bundled model (five views and a blend, one
worker): about 5 s on the AVX-512 hosts of earlier sessions, more than 30 s on a 2-core AVX2 host,
where a 30 s wait timed out before the first mesh came. A wait, not a speed target (bench/ has those)."""


@pytest.fixture(scope="module")
def bundled_server(service_bundle):
    """A live service on the bundled model (a real band, genus 1) with the tests' small limits."""
    chromium()  # skip (or fail) before loading a model for nothing
    engine = Engine.load(DEFAULT_MODEL_DIR, EngineConfig(workers=1, encoder_threads=1))
    settings = test_settings(DEFAULT_MODEL_DIR)
    with LiveServer(create_app(settings, engine=engine, clock=FakeClock())) as srv:
        yield srv
    engine.close()


def push(url: str, sid: str, cloud: np.ndarray, frame_idx: int) -> None:
    r = httpx.post(
        f"{url}/v1/sessions/{sid}/frames",
        content=npy(cloud),
        params={"frame_idx": frame_idx},
        headers={"content-type": "application/x-npy"},
        timeout=60,
    )
    assert r.status_code == 200, r.text


def canvas_statistics(png: bytes) -> dict[str, float]:
    """Shares of pixels unlike the background, of mesh-coloured (orange) and point-coloured (cyan)
    pixels, and the spread of brightness."""
    from PIL import Image

    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int32)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    return {
        "not_background": float((np.abs(rgb - BACKGROUND).sum(-1) > 40).mean()),
        "mesh": float(((r > 90) & (r > g + 15) & (g > b + 10)).mean()),
        "points": float(((b > r + 60) & (g > r + 60)).mean()),
        "brightness_std": float(rgb.mean(-1).std()),
    }


def test_the_viewer_shows_the_band_and_follows_the_session(bundled_server, band_clouds):
    sync_playwright, exe = chromium()
    url = bundled_server.url
    sid = httpx.post(f"{url}/v1/sessions").json()["id"]
    for f in range(3):
        push(url, sid, band_clouds[f], f)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1000, "height": 640})
            off_server = []
            page.on("request", lambda req: None if req.url.startswith(url) else off_server.append(req.url))
            errors = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(f"{url}/viewer?session={sid}&resolution=64")
            page.wait_for_function(
                "window.parcoViewer && window.parcoViewer.state !== 'loading'", timeout=RECONSTRUCTION_MS
            )
            viewer = page.evaluate("window.parcoViewer")
            assert viewer["state"] == "ready" and viewer["meshes"] >= 1, (viewer, errors)
            assert viewer["lastFrame"] == 2 and viewer["points"] > 0
            page.wait_for_timeout(200)  # the first frame drawn after the mesh came
            shot = page.locator("#canvas").screenshot()
            ARTIFACTS.mkdir(exist_ok=True)
            (ARTIFACTS / "viewer.png").write_bytes(shot)
            page.screenshot(path=ARTIFACTS / "viewer_page.png")  # with the facts panel (docs/viewer.png)
            print(f"viewer screenshots: {ARTIFACTS / 'viewer.png'}, {ARTIFACTS / 'viewer_page.png'}")
            stats = canvas_statistics(shot)
            assert stats["not_background"] > 0.03, stats
            assert stats["mesh"] > 0.01 and stats["points"] > 0.0005, stats
            assert stats["brightness_std"] > 5, stats

            # the facts are the mesh's own headers
            mesh = httpx.get(
                f"{url}/v1/sessions/{sid}/mesh",
                params={"format": "glb", "resolution": 64},
                timeout=RECONSTRUCTION_MS / 1000,
            )
            assert page.text_content("#fact-genus") == mesh.headers["parco-genus"]
            assert page.text_content("#fact-components") == mesh.headers["parco-components"]
            assert page.text_content("#fact-frame") == "2"
            views = f"{mesh.headers['parco-views']} ({mesh.headers['parco-blend']})"
            assert page.text_content("#fact-views") == views
            assert page.text_content("#fact-mesh-ms").endswith(" ms")
            frames = int(mesh.headers["parco-refine-frames"])
            refinement = mesh.headers["parco-refinement"]
            shown = (
                refinement if frames == 0 else f"{refinement} ({frames} frame{'' if frames == 1 else 's'})"
            )
            assert page.text_content("#fact-refinement") == shown
            scale = mesh.headers["parco-scale"]
            s = float(scale)
            side = "as sent" if s == 1 else ("shown smaller" if s > 1 else "shown larger")
            assert page.text_content("#fact-scale") == f"{scale} ({side})"
            assert page.text_content("#fact-residual").endswith(" mm")
            variation = mesh.headers["parco-observation-surface-variation"]
            assert page.text_content("#fact-variation") == variation
            assert (
                page.text_content("#fact-fit")
                == {"true": "yes", "false": "no"}[mesh.headers["parco-observation-fit"]]
            )

            # a new frame is announced over the event stream, and the page fetches and shows it
            push(url, sid, band_clouds[3], 3)
            page.wait_for_function("window.parcoViewer.lastFrame === 3", timeout=RECONSTRUCTION_MS)
            assert page.text_content("#fact-frame") == "3"
            assert page.evaluate("window.parcoViewer.events") >= 1

            # the end of the session is said, and the last mesh stays
            httpx.delete(f"{url}/v1/sessions/{sid}")
            page.wait_for_function("window.parcoViewer.state === 'ended'", timeout=10_000)
            assert "deleted" in page.text_content("#status")

            # the page's views / blend go with its mesh requests (a quicker surface)
            sid = httpx.post(f"{url}/v1/sessions").json()["id"]
            push(url, sid, band_clouds[0], 0)
            asked = []
            page.on("request", lambda req: asked.append(req.url) if "/mesh?" in req.url else None)
            page.goto(f"{url}/viewer?session={sid}&resolution=32&views=1&blend=1")
            page.wait_for_function("window.parcoViewer.state === 'ready'", timeout=RECONSTRUCTION_MS)
            assert asked and all("views=1" in u and "blend=1" in u for u in asked), asked
            assert page.text_content("#fact-views") == "1 (1)"

            # an unknown session gets a clear message, not a blank page
            page.goto(f"{url}/viewer?session=no-such-session")
            page.wait_for_function("window.parcoViewer.state === 'error'", timeout=10_000)
            assert "Session not found" in page.text_content("#message")
            assert not off_server, off_server
            assert not errors, errors
        finally:
            browser.close()


def test_docs_load_in_the_browser_without_leaving_the_server(bundled_server):
    """Swagger UI renders the operations from the vendored assets alone."""
    sync_playwright, exe = chromium()
    url = bundled_server.url
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, headless=True, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            off_server = []
            page.on("request", lambda req: None if req.url.startswith(url) else off_server.append(req.url))
            page.goto(f"{url}/docs")
            page.get_by_text("/v1/sessions/{session_id}/events", exact=True).first.wait_for(timeout=20_000)
            assert not off_server, off_server
        finally:
            browser.close()
