"""The container image, tested without a container engine: every ``COPY`` source exists and survives
``.dockerignore``, and exactly those files, installed the way the Dockerfile installs them into a clean
virtual environment, give a ``parco serve`` that answers ``/readyz`` without torch."""

from __future__ import annotations

import fnmatch
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def copy_sources() -> list[str]:
    """The source paths of the Dockerfile's ``COPY`` instructions (the last word is the destination)."""
    sources = []
    for line in (ROOT / "Dockerfile").read_text().splitlines():
        if re.match(r"^\s*COPY\s", line):
            words = [w for w in line.split()[1:] if not w.startswith("--")]
            sources += [w.rstrip("/") for w in words[:-1]]
    return sources


def ignore_patterns() -> list[tuple[str, bool]]:
    """(pattern, is_exception) of ``.dockerignore``, in order."""
    out = []
    for line in (ROOT / ".dockerignore").read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        exception = line.startswith("!")
        out.append((line.lstrip("!").strip("/"), exception))
    return out


def _matches(pattern: str, path: str) -> bool:
    """Docker's rule: a pattern matches a path or any folder above it; ``**`` spans folders."""
    parts = path.split("/")
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    rx = re.escape(pattern).replace(r"\*\*/", "(.*/)?").replace(r"\*\*", ".*").replace(r"\*", "[^/]*")
    rx = rx.replace(r"\?", "[^/]")
    return any(re.fullmatch(rx, p) for p in prefixes)


def excluded(path: str, patterns: list[tuple[str, bool]]) -> bool:
    """Whether ``.dockerignore`` keeps ``path`` (relative to the context) out of the build context."""
    out = False
    for pattern, exception in patterns:
        if _matches(pattern, path):
            out = not exception
    return out


def context_files(source: str) -> list[str]:
    """The tracked files under a COPY source that the build context keeps."""
    listed = subprocess.run(
        ["git", "ls-files", "--", source], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    patterns = ignore_patterns()
    return [f for f in listed if not excluded(f, patterns)]


def test_the_ignore_matcher_follows_docker_rules():
    pats = [("**/__pycache__", False), ("*.pt", False), ("tests", False), ("docs", False)]
    pats.append(("docs/a.md", True))
    assert excluded("service/__pycache__/x.pyc", pats) and excluded("model/weights/a.pt", pats) is False
    assert excluded("a.pt", pats) and excluded("tests/x.py", pats) and not excluded("docs/a.md", pats)
    assert not excluded("service/app.py", pats)


def test_every_copy_source_exists_and_is_in_the_build_context():
    sources = copy_sources()
    assert {"pyproject.toml", "parco", "core", "service", "clients", "proto"} <= set(sources)
    patterns = ignore_patterns()
    for source in sources:
        assert (ROOT / source).exists(), f"Dockerfile copies {source}, which does not exist"
        assert not excluded(source, patterns), f".dockerignore excludes {source}, which the Dockerfile copies"
        assert context_files(source), f"nothing of {source} reaches the build context"
    # The bundled model travels (it is package data), the training weights do not.
    kept = [f for s in sources for f in context_files(s)]
    assert "service/bundled/manifest.json" in kept and "service/bundled/decoder.onnx" in kept
    assert not [f for f in kept if f.endswith(".pt")]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_the_image_install_serves_without_torch(tmp_path):
    """``pip install .`` of exactly the build context into a clean venv, run from elsewhere (as the image
    does after ``rm -rf /app``): ``parco serve`` starts and reports ready, on HTTP and on gRPC (one
    process, one session store: a session made over HTTP takes frames over gRPC); torch is not even
    installed."""
    app = tmp_path / "app"
    for source in copy_sources():
        for f in context_files(source):
            (app / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / f, app / f)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    py = venv / "bin" / "python"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV", "PARCO_"))}
    install = subprocess.run(
        [str(py), "-m", "pip", "install", "--quiet", f"{app}[redis]"], env=env, capture_output=True, text=True
    )
    assert install.returncode == 0, install.stderr[-3000:]
    shutil.rmtree(app)  # the image deletes its build folder: the install must not need it
    code = (
        "import parco.service.app, parco.clients, sys; assert 'torch' not in sys.modules; "
        "import importlib.util as u; print(u.find_spec('torch') is None)"
    )
    check = subprocess.run([str(py), "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert check.returncode == 0 and check.stdout.strip() == "True", check.stderr
    top = {p.name for p in (venv / "lib").glob("python3*/site-packages/*")}
    assert "parco" in top and not top & {"model", "service", "export", "clients", "bench", "core"}
    port, grpc_port = _free_port(), _free_port()
    proc = subprocess.Popen(
        [str(venv / "bin" / "parco"), "serve"],
        cwd=tmp_path,
        env={**env, "PARCO_PORT": str(port), "PARCO_HOST": "127.0.0.1", "PARCO_GRPC_PORT": str(grpc_port)},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        deadline = time.monotonic() + 90
        while True:
            assert proc.poll() is None, proc.stdout.read()
            try:
                if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "parco serve did not become ready in 90 s"
            time.sleep(0.5)
        info = httpx.get(f"http://127.0.0.1:{port}/v1/model", timeout=5).json()
        assert info["method"] == "parco" and info["window"] >= 1
        # the pages' static files are package data: every vendored file, and the viewer's own
        installed = next((venv / "lib").glob("python3*/site-packages/parco/service/static"))
        vendor = json.loads((installed / "vendor" / "VENDOR.json").read_text())
        files = [f"vendor/{p['folder']}/{rel}" for p in vendor["packages"] for rel in p["files"]]
        for rel in [*files, "viewer/index.html", "viewer/viewer.js"]:
            assert (installed / rel).is_file(), f"{rel} is not installed"
            assert httpx.get(f"http://127.0.0.1:{port}/static/{rel}", timeout=5).status_code == 200, rel
        assert httpx.get(f"http://127.0.0.1:{port}/viewer", timeout=5).status_code == 200
        assert httpx.get(f"http://127.0.0.1:{port}/docs", timeout=5).status_code == 200
        from parco.clients import ParcoClient, ParcoGrpcClient

        with ParcoClient(f"http://127.0.0.1:{port}") as h, ParcoGrpcClient(f"127.0.0.1:{grpc_port}") as g:
            assert g.health() == {"status": "SERVING"} and g.model()["model_id"] == info["model_id"]
            session = h.create_session()
            t = np.linspace(0, 2 * np.pi, 400, endpoint=False)
            ring = np.stack([0.04 * np.cos(t), 0.03 * np.sin(t), np.full_like(t, 0.01)], axis=1)
            assert g.session(session.id).push(ring, frame_idx=0).frames_held == 1
            assert h.session(session.id).info().last_frame_idx == 0
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_fnmatch_is_not_what_docker_uses():
    """Why ``_matches`` exists: fnmatch's ``*`` crosses folders, Docker's does not."""
    assert fnmatch.fnmatch("a/b.pt", "*.pt") and not _matches("*.pt", "a/b.pt")
