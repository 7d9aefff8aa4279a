"""Two service processes sharing one Redis, as a load balancer would see them: frames pushed to A are
B's window (the mesh from B is byte for byte the single-process mesh of the same frames); A killed with
SIGKILL in the middle of a push, the client carries on against B and no acknowledged frame is lost; a
replica restarted keeps its sessions. Each replica is ``parco serve`` (torch blocked) once ``Settings``
has ``redis_url``; until then the same app and uvicorn call with a ``Settings`` that has it."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from parco.clients import APIConnectionError, ParcoClient
from parco.service.settings import Settings
from tests.support import BLOCK_TORCH

SETTINGS = dict(
    min_resolution=16,
    max_resolution=64,
    default_resolution=32,
    max_sdf_resolution=32,
    max_points=4000,
    workers=2,
    engine_threads=1,
    encoder_threads=1,
    log_level="warning",
)
"""The replicas' settings (PARCO_* variables), and the single-process reference engine's."""

SERVE = (
    [sys.executable, "-c", BLOCK_TORCH + "import runpy; sys.argv = ['parco', 'serve']; "
     "runpy.run_module('parco.service.cli', run_name='__main__')"]
    if "redis_url" in Settings.model_fields
    else [sys.executable, "-c", BLOCK_TORCH + """
import uvicorn
from parco.service.app import create_app
from parco.service.settings import Settings

class ReplicaSettings(Settings):  # PARCO_REDIS_URL, until Settings has it
    redis_url: str | None = None

s = ReplicaSettings()
uvicorn.run(create_app(s), host=s.host, port=s.port, log_level=s.log_level, timeout_graceful_shutdown=10)
"""]
)  # fmt: skip
"""How a replica process starts."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Replica:
    """One service process on a fixed port (so a restart is the same address), sessions in Redis."""

    def __init__(self, name: str, env: dict[str, str], log_dir):
        self.name, self.port, self.grpc_port = name, free_port(), free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = {**env, "PARCO_PORT": str(self.port), "PARCO_GRPC_PORT": str(self.grpc_port)}
        self.log = log_dir / f"replica-{name}.log"
        self.proc: subprocess.Popen | None = None

    def start(self) -> Replica:
        with open(self.log, "a") as log:
            self.proc = subprocess.Popen(SERVE, env=self.env, stdout=log, stderr=subprocess.STDOUT)
        with ParcoClient(self.url, timeout=5, max_retries=0) as c:
            deadline = time.monotonic() + 90
            while not c.ready():
                assert self.proc.poll() is None, f"replica {self.name} exited:\n{self.log.read_text()}"
                assert time.monotonic() < deadline, f"replica {self.name} did not become ready"
                time.sleep(0.1)
        return self

    def kill(self) -> None:
        """SIGKILL: no shutdown, no flush, whatever was in flight is cut off."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(30)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        log = self.log.read_text() if self.log.exists() else ""
        assert "Traceback" not in log and "torch is blocked" not in log, log


@pytest.fixture
def replica(redis_url, service_bundle, tmp_path):
    """``replica(name)``: a started service process sharing the test's Redis; stopped after the test."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PARCO_")}
    env |= {f"PARCO_{k.upper()}": str(v) for k, v in SETTINGS.items()}
    env |= {"PARCO_MODEL_DIR": str(service_bundle), "PARCO_REDIS_URL": redis_url, "PARCO_HOST": "127.0.0.1"}
    started: list[Replica] = []

    def start(name: str) -> Replica:
        started.append(Replica(name, env, tmp_path).start())
        return started[-1]

    yield start
    for r in started:
        r.stop()


REFERENCE = (
    BLOCK_TORCH
    + """
import numpy as np
from parco.service.app import engine_config
from parco.service.engine import Engine
from parco.service.settings import Settings

bundle, settings, clouds, out = sys.argv[1], eval(sys.argv[2]), np.load(sys.argv[3]), sys.argv[4]
engine = Engine.load(bundle, engine_config(Settings(model_dir=bundle, **settings)))
stream = engine.stream()
for k in sorted(clouds.files):
    stream.add_frame(clouds[k])
rec = stream.mesh(32)
for fmt in ("ply", "glb"):
    open(f"{out}.{fmt}", "wb").write(rec.to_bytes(fmt))
"""
)
"""A single process's meshes of a window: the same engine and settings as a replica's, in a process of
its own (a fresh one, as a replica is: the test process has run other engines and tests before)."""


@pytest.fixture
def reference(service_bundle, tmp_path):
    """``reference(clouds, fmt="ply")``: the mesh one service process makes of these frames."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PARCO_")}

    def mesh(clouds, fmt: str = "ply") -> bytes:
        key = f"ref-{len(clouds)}"
        out = tmp_path / key
        if not out.with_suffix(".ply").exists():
            frames = tmp_path / f"{key}.npz"
            np.savez(frames, **{f"frame_{i:04d}": c for i, c in enumerate(clouds)})
            args = [str(service_bundle), repr(SETTINGS), str(frames), str(out)]
            subprocess.run([sys.executable, "-c", REFERENCE, *args], env=env, check=True, timeout=120)
        return out.with_suffix(f".{fmt}").read_bytes()

    return mesh


def test_a_replica_killed_mid_stream_loses_no_acknowledged_frame(replica, reference, band_clouds):
    clouds = [np.asarray(c, np.float32) for c in band_clouds]  # as the client sends them
    a, b = replica("a"), replica("b")
    with ParcoClient(a.url, max_retries=0) as ca, ParcoClient(b.url) as cb:
        sid = ca.create_session().id  # window T = 4
        acked = [ca.session(sid).push(clouds[f], frame_idx=f).frame_idx for f in range(5)]
        assert cb.session(sid).mesh("ply", 32) == reference(clouds[:5])

        with ThreadPoolExecutor(1) as pool:  # frame 5 is on its way to A when A dies
            in_flight = pool.submit(ca.session(sid).push, clouds[5], frame_idx=5)
            time.sleep(0.01)
            a.kill()
            try:
                acked.append(in_flight.result().frame_idx)  # A answered first
            except APIConnectionError:
                pass  # no answer: not acknowledged, so the client sends it again

        sb = cb.session(sid)
        again = sb.push(clouds[5], frame_idx=5)  # a replay if A stored it before dying
        assert again.frame_idx == 5 and again.frames_seen == 6
        assert sb.push(clouds[6], frame_idx=6).frames_seen == 7
        info = sb.info()
        assert info.frames_seen == 7 and info.last_frame_idx == 6 and info.frame_indices == [3, 4, 5, 6]
        assert set(acked) <= set(range(7))
        # frames 3 and 4, acknowledged by A alone, are in B's window: the same mesh as one process's
        assert sb.mesh("ply", 32) == reference(clouds[:7])
        assert sb.mesh("glb", 32) == reference(clouds[:7], "glb")


def test_a_restarted_replica_keeps_its_sessions(replica, reference, band_clouds):
    clouds = [np.asarray(c, np.float32) for c in band_clouds]
    a = replica("a")
    with ParcoClient(a.url) as c:
        s = c.create_session(window=3)
        for f in range(3):
            s.push(clouds[f], frame_idx=10 + f)
        before = s.info()
        a.stop()
        a.start()  # the same address, a new process: nothing of the old one but what Redis holds
        assert s.info() == before  # reading is not activity: the times are the same too
        assert s.mesh("ply", 32) == reference(clouds[:3])
        assert s.push(clouds[2], frame_idx=12).replayed  # a held frame is still replayed
        assert s.push(clouds[3], frame_idx=13).frames_seen == 4
        assert s.info().frame_indices == [11, 12, 13]


def test_grpc_on_one_replica_serves_a_session_made_over_http_on_another(replica, reference, band_clouds):
    """Each replica serves gRPC too, over the same shared store: a session made over HTTP on A takes
    frames over a gRPC stream on B, and either answers the same mesh as one process."""
    from parco.clients import ParcoGrpcClient

    clouds = [np.asarray(c, np.float32) for c in band_clouds]
    a, b = replica("a"), replica("b")
    with ParcoClient(a.url) as ca, ParcoGrpcClient(f"127.0.0.1:{b.grpc_port}") as gb:
        sid = ca.create_session().id
        ca.session(sid).push(clouds[0], frame_idx=0)
        with gb.session(sid).stream() as stream:
            assert stream.opened.frames_seen == 1
            assert [stream.push(clouds[f], frame_idx=f).frames_seen for f in (1, 2)] == [2, 3]
        assert ca.session(sid).info().frame_indices == [0, 1, 2]
        want = reference(clouds[:3])
        assert gb.session(sid).mesh("ply", 32) == want == ca.session(sid).mesh("ply", 32)
