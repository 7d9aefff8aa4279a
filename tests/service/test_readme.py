"""The README's Python client example runs as written against a live service."""

from pathlib import Path

import numpy as np

from parco.clients import write_recording

README = Path(__file__).resolve().parents[2] / "README.md"


def readme_python_example() -> str:
    section = README.read_text().split("### Python client", 1)[1]
    return section.split("```python\n", 1)[1].split("```", 1)[0]


def test_readme_python_example_runs(live_server, band_clouds, tmp_path, monkeypatch):
    code = readme_python_example()
    assert "http://127.0.0.1:8000" in code
    monkeypatch.chdir(tmp_path)
    write_recording("recording.npz", band_clouds)
    ns: dict = {}
    with live_server(max_resolution=128, max_sdf_resolution=64) as server:  # the example's resolutions
        exec(compile(code.replace("http://127.0.0.1:8000", server.url), str(README), "exec"), ns)
    assert ns["n"] == len(band_clouds) and len(ns["clouds"]) == len(band_clouds)
    np.testing.assert_array_equal(ns["clouds"][-1], band_clouds[-1])
    assert ns["ack"].frame_idx == len(band_clouds) - 1
    assert ns["glb"][:4] == b"glTF" and ns["data"].startswith(b"ply") and ns["preview"][:4] == b"glTF"
    assert ns["info"].frame_idx == len(band_clouds) - 1 and ns["info"].genus >= 0
    assert ns["grid"].shape == (64, 64, 64) and ns["d"].shape == (1,)


def test_readme_settings_table_lists_every_setting():
    from parco.service.settings import Settings

    text = README.read_text()
    missing = [
        n for n in Settings.model_fields if f"| `PARCO_{n.upper()}` | `--{n.replace('_', '-')}` |" not in text
    ]
    assert not missing, f"README settings table lacks {missing}"


def test_readme_curl_examples_run(live_server, tmp_path):
    """The Endpoints (curl) block as written: every command succeeds against a live service."""
    import shutil
    import subprocess
    import sys

    import pytest

    if shutil.which("curl") is None:
        pytest.skip("curl is not installed")
    block = README.read_text().split("### Endpoints (curl)", 1)[1].split("```bash\n", 1)[1].split("```", 1)[0]
    assert block.startswith("B=localhost:8000\n")
    with live_server(max_resolution=128, max_sdf_resolution=64) as server:
        script = f"set -euo pipefail\nB={server.url}\n" + block.split("\n", 1)[1]
        script = script.replace("python -c", f"{sys.executable} -c")
        script = script.replace("curl -s", "curl -sf")  # an HTTP error fails the command
        out = subprocess.run(
            ["bash", "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=300
        )
    assert out.returncode == 0, out.stderr[-2000:]
    for name in ("cloud.ply", "band.glb", "sdf.npy", "recon.glb"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert (tmp_path / "band.glb").read_bytes()[:4] == b"glTF"
