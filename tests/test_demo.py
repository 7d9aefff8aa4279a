"""``parco demo``: it serves, streams a generated held-out sequence into a session, prints a viewer URL
that answers while it runs, and with ``--frames N`` exits 0 after N frames."""

from __future__ import annotations

import re
import subprocess
import sys
import time

import httpx

from parco.cli import COMMANDS, build_parser


def test_demo_is_a_parco_command():
    assert COMMANDS["demo"] == "parco.demo"
    args = build_parser(["demo"]).parse_args(["demo", "--frames", "3", "--port", "0"])
    assert (args.frames, args.port, args.fps, args.loop) == (3, 0, 2.0, False)


def test_demo_streams_frames_and_prints_a_viewer_url_that_answers(tmp_path):
    cmd = [sys.executable, "-m", "parco", "demo", "--port", "0", "--frames", "4", "--length", "4"]
    cmd += ["--fps", "1", "--data", str(tmp_path / "data")]
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    try:
        deadline = time.monotonic() + 240
        url = None
        for line in proc.stdout:
            lines.append(line)
            m = re.match(r"viewer: (http://127\.0\.0\.1:\d+/viewer\?session=(\w+))$", line.strip())
            if m:
                url, sid = m.groups()
                break
            assert time.monotonic() < deadline, "".join(lines)
        assert url is not None, "".join(lines)
        page = httpx.get(url, timeout=10)
        assert page.status_code == 200 and "parcoViewer" not in page.text  # the page; its module has it
        assert "viewer.js" in page.text
        base = url.split("/viewer")[0]
        seen = 0
        while seen == 0 and time.monotonic() < deadline:
            seen = httpx.get(f"{base}/v1/sessions/{sid}", timeout=10).json()["frames_seen"]
            time.sleep(0.2)
        assert seen >= 1
        lines += proc.stdout.readlines()
        assert proc.wait(timeout=60) == 0, "".join(lines)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    frames = [line for line in lines if line.startswith("frame ")]
    assert len(frames) == 4 and frames[-1].startswith("frame 3:"), "".join(lines)
