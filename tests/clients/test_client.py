"""The client against ``httpx.MockTransport``: what goes on the wire, the error mapping, and retries
(only idempotent calls, bounded, honouring Retry-After)."""

from __future__ import annotations

import io
import json

import httpx
import numpy as np
import pytest

from parco.clients import (
    APIConnectionError,
    APIStatusError,
    APITimeoutError,
    AuthenticationError,
    ConflictError,
    GoneError,
    InvalidRequestError,
    NotFoundError,
    OverloadedError,
    ParcoClient,
    ParcoError,
    ServerError,
    TooLargeError,
    __version__,
)
from parco.clients.cli import parse_pose
from parco.clients.client import MeshInfo, pose_param
from parco.core.recording import read_poses, read_recording

INFO = {
    "id": "abc",
    "window": 4,
    "frames_held": 0,
    "frames_seen": 0,
    "last_frame_idx": None,
    "frame_indices": [],
    "center": [0, 0, 0.12],
    "idle_ttl_s": 300,
    "created_at": "t",
    "last_used_at": "t",
    "expires_at": "t",
    "model_id": "m",
    "added_in_a_later_version": True,
}
ACK = {
    "session_id": "abc",
    "frame_idx": 3,
    "frames_held": 1,
    "window": 4,
    "frames_seen": 1,
    "points_received": 5,
    "points_inside": 5,
}


def npy(a) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def problem(status: int, detail: str, headers=None, **extra) -> httpx.Response:
    body = {
        "type": "urn:parco:problem:x",
        "title": "T",
        "status": status,
        "detail": detail,
        "instance": "/p",
        "request_id": "rid-body",
        **extra,
    }
    return httpx.Response(
        status,
        json=body,
        headers={"content-type": "application/problem+json", "x-request-id": "rid-1", **(headers or {})},
    )


class Recorder:
    """A mock server: answers from a list, records requests."""

    def __init__(self, *responses):
        self.responses = list(responses)
        self.requests: list[httpx.Request] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        r = self.responses.pop(0)
        if isinstance(r, Exception):
            raise r
        return r


def client(rec: Recorder, **kw) -> tuple[ParcoClient, list[float]]:
    c = ParcoClient("http://parco.test", transport=httpx.MockTransport(rec), **kw)
    sleeps: list[float] = []
    c._sleep = sleeps.append
    return c, sleeps


@pytest.mark.parametrize(
    "status,cls",
    [
        (400, InvalidRequestError),
        (401, AuthenticationError),
        (404, NotFoundError),
        (409, ConflictError),
        (410, GoneError),
        (413, TooLargeError),
        (415, InvalidRequestError),
        (422, InvalidRequestError),
        (429, OverloadedError),
        (500, ServerError),
        (502, ServerError),
        (503, OverloadedError),
        (418, APIStatusError),
    ],
)
def test_error_mapping_carries_the_server_message(status, cls):
    rec = Recorder(problem(status, f"the problem {status}", {"retry-after": "3"}, reason="idle_timeout"))
    c, _ = client(rec, max_retries=0)
    with pytest.raises(cls) as e:
        c.session("abc").info()
    err = e.value
    assert type(err) is cls and isinstance(err, APIStatusError) and isinstance(err, ParcoError)
    assert err.status_code == status and err.message == f"the problem {status}" and err.request_id == "rid-1"
    assert err.problem["instance"] == "/p" and err.type == "urn:parco:problem:x" and err.retry_after == 3.0
    assert str(err) == f"{status}: the problem {status} (request rid-1)"
    if cls is GoneError:
        assert err.reason == "idle_timeout"


def test_error_without_problem_body():
    rec = Recorder(httpx.Response(502, text="bad gateway from the proxy"))
    c, _ = client(rec, max_retries=0)
    with pytest.raises(ServerError) as e:
        c.model()
    assert e.value.message == "bad gateway from the proxy" and e.value.request_id is None


def test_headers_body_and_parsing_on_the_wire(monkeypatch):
    monkeypatch.setenv("PARCO_URL", "http://from-env:9000")
    monkeypatch.setenv("PARCO_API_KEY", "k3y")
    grid = np.arange(8, dtype=np.float32).reshape(2, 2, 2)
    rec = Recorder(
        httpx.Response(201, json=INFO),
        httpx.Response(200, json=ACK, headers={"parco-replayed": "true"}),
        httpx.Response(
            200, content=npy(grid), headers={"parco-origin": "-0.24,-0.24,-0.12", "parco-voxel-size": "0.48"}
        ),
        httpx.Response(200, content=npy(np.array([0.5, -0.25], np.float32))),
        httpx.Response(
            200,
            content=b"glTF....",
            headers={
                "parco-empty": "false",
                "parco-genus": "1",
                "parco-components": "1",
                "parco-watertight": "true",
                "parco-vertices": "10",
                "parco-faces": "16",
                "parco-resolution": "64",
                "parco-method": "sparse",
                "parco-frame-index": "3",
                "server-timing": "mesh;dur=12.5, serialize;dur=1.0",
            },
        ),
        httpx.Response(200, json=INFO),
        httpx.Response(204),
    )
    c = ParcoClient(transport=httpx.MockTransport(rec))
    assert c.base_url == "http://from-env:9000"
    with c.create_session(window=2, center=np.array([0.0, 0.1, 0.12])) as s:
        ack = s.push(np.ones((5, 3)), frame_idx=3)
        grid_back, origin, voxel = s.sdf_grid(2)
        d = s.query([[0, 0, 0.1], [0, 0, 0.2]])
        data, info = s.mesh_with_info("glb", 64)
        assert s.info().window == 4
    create, push, sdf, query, mesh, _, delete = rec.requests
    assert all(r.headers["authorization"] == "Bearer k3y" for r in rec.requests)
    assert all(r.headers["user-agent"].startswith(f"parco-client/{__version__} httpx/") for r in rec.requests)
    assert json.loads(create.content) == {"window": 2, "center": [0.0, 0.1, 0.12]}
    assert push.url.path == "/v1/sessions/abc/frames" and push.url.params["frame_idx"] == "3"
    assert push.headers["content-type"] == "application/x-npy"
    sent = np.load(io.BytesIO(push.content))
    assert sent.dtype == np.float32 and sent.shape == (5, 3)
    assert ack.replayed and ack.frame_idx == 3
    assert sdf.url.params["resolution"] == "2" and sdf.url.params["format"] == "npy"
    np.testing.assert_array_equal(grid_back, grid)
    np.testing.assert_array_equal(origin, [-0.24, -0.24, -0.12])
    assert voxel == 0.48
    assert query.method == "POST" and query.url.params["format"] == "npy"
    np.testing.assert_array_equal(d, [0.5, -0.25])
    assert mesh.url.params["format"] == "glb" and mesh.url.params["resolution"] == "64"
    assert data == b"glTF...." and info.genus == 1 and info.watertight and info.frame_idx == 3
    assert info.timings == {"mesh": 0.0125, "serialize": 0.001} and not info.empty
    assert delete.method == "DELETE" and delete.url.path == "/v1/sessions/abc"
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        s.push(np.ones((4, 2)))  # checked before anything is sent
    assert len(rec.requests) == 7


def test_idempotent_calls_retry_on_503_honouring_retry_after():
    rec = Recorder(
        problem(503, "busy", {"retry-after": "2"}),
        problem(429, "session busy", {"retry-after": "1"}),
        httpx.Response(200, json=INFO),
    )
    c, sleeps = client(rec)
    assert c.session("abc").info().id == "abc"
    assert sleeps == [2.0, 1.0] and len(rec.requests) == 3


def test_retries_are_bounded():
    rec = Recorder(*[problem(503, "still busy", {"retry-after": "1"})] * 3)
    c, sleeps = client(rec, max_retries=2)
    with pytest.raises(OverloadedError, match="still busy"):
        c.session("abc").mesh()
    assert len(rec.requests) == 3 and sleeps == [1.0, 1.0]
    rec = Recorder(problem(503, "busy", {"retry-after": "3600"}), httpx.Response(200, json=INFO))
    c, sleeps = client(rec)
    c.session("abc").info()
    assert sleeps == [30.0]  # a long Retry-After is capped


def test_non_idempotent_calls_are_not_retried():
    for call in (lambda c: c.create_session(), lambda c: c.session("abc").push(np.ones((5, 3)))):
        rec = Recorder(problem(503, "busy", {"retry-after": "1"}), httpx.Response(200, json=ACK))
        c, sleeps = client(rec)
        with pytest.raises(OverloadedError):
            call(c)
        assert len(rec.requests) == 1 and sleeps == []
    rec = Recorder(httpx.ConnectError("refused"), httpx.Response(201, json=INFO))
    c, _ = client(rec)
    with pytest.raises(APIConnectionError, match="refused"):
        c.create_session()
    assert len(rec.requests) == 1


def test_push_with_frame_idx_is_retried_on_connection_errors():
    rec = Recorder(httpx.ConnectError("refused"), httpx.ReadError("reset"), httpx.Response(200, json=ACK))
    c, sleeps = client(rec)
    assert c.session("abc").push(np.ones((5, 3)), frame_idx=3).frame_idx == 3
    assert len(rec.requests) == 3 and len(sleeps) == 2 and 0 < sleeps[0] < sleeps[1] < 1


def test_connection_and_timeout_errors_after_retries():
    rec = Recorder(*[httpx.ReadTimeout("slow")] * 3)
    c, _ = client(rec, max_retries=2)
    with pytest.raises(APITimeoutError, match="no answer within the timeout"):
        c.session("abc").info()
    assert len(rec.requests) == 3
    rec = Recorder(httpx.ConnectError("refused"))
    c, _ = client(rec, max_retries=0)
    with pytest.raises(APIConnectionError) as e:
        c.model()
    assert not isinstance(e.value, APITimeoutError) and "http://parco.test/v1/model" in e.value.message
    assert not ParcoClient("http://127.0.0.1:9", timeout=1).ready()  # nothing listens on port 9


def test_session_context_manager_does_not_hide_the_error():
    rec = Recorder(httpx.Response(201, json=INFO), problem(409, "stale"), httpx.ConnectError("down"))
    c, _ = client(rec, max_retries=0)
    with pytest.raises(ConflictError, match="stale"), c.create_session() as s:
        s.push(np.ones((5, 3)), frame_idx=1)
    # closing a session that already ended is not an error
    rec = Recorder(problem(410, "gone"))
    c, _ = client(rec)
    c.session("abc").close()


def test_reconstruct_sends_an_npz_in_order():
    rec = Recorder(httpx.Response(200, content=b"ply\n", headers={"parco-faces": "0", "parco-empty": "true"}))
    c, _ = client(rec)
    frames = [np.full((5, 3), i, np.float32) for i in range(12)]
    data, info = c.reconstruct_with_info(frames, format="ply", resolution=32, center=[0, 0, 0.1])
    assert data == b"ply\n" and info.empty and info.frame_idx is None
    req = rec.requests[0]
    assert req.headers["content-type"] == "application/x-npz" and req.url.params["format"] == "ply"
    with np.load(io.BytesIO(req.content)) as z:
        names = [n for n in z.files if n != "center"]
        assert [int(z[n][0, 0]) for n in names] == list(range(12))  # archive order = time order
        np.testing.assert_array_equal(z["center"], [0, 0, 0.1])


def test_read_recording_npz(tmp_path):
    clouds = [np.full((4, 3), i, np.float64) for i in range(12)]
    path = tmp_path / "rec.npz"
    np.savez(path, **{f"frame_{i:04d}": c for i, c in reversed(list(enumerate(clouds)))})
    idx, it, center, n = read_recording(path, start=2, stop=11)
    assert idx == list(range(2, 11)) and n == 9 and center is None
    assert [int(c[0, 0]) for c in it] == list(range(2, 11))  # sorted by name, not archive order
    np.savez(path, frame_0=clouds[0], frame_1=clouds[1], frame_idx=np.array([7]))
    with pytest.raises(ValueError, match="frame_idx has 1 entries for 2 clouds"):
        read_recording(path)


def rigid(t=(0.1, -0.2, 0.3)) -> np.ndarray:
    """A quarter turn about z and a translation: a 4x4 world-from-sensor transform."""
    pose = np.eye(4)
    pose[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    pose[:3, 3] = t
    return pose


OBSERVED = {
    "parco-observation-residual-mm": "1.234",
    "parco-observation-residual-p90-mm": "3.500",
    "parco-observation-fit": "true",
    "parco-domain-center": "0.01,-0.02,0.125",
}


def test_sensor_poses_and_observation_facts_on_the_wire():
    pose, other = rigid(), rigid((1 / 3, 0.0, -0.7))
    info = {**INFO, "center_mode": "observed", "reanchors": 2, "sensor_pose": pose.tolist()}
    rec = Recorder(
        httpx.Response(201, json=info),
        httpx.Response(200, json=ACK),
        httpx.Response(200, content=b"ply\n", headers=OBSERVED),
        httpx.Response(200, json=info),
        httpx.Response(200, content=b"ply\n", headers={**OBSERVED, "parco-observation-fit": "false"}),
    )
    c, _ = client(rec)
    s = c.create_session(sensor_pose=pose)
    s.push(np.ones((5, 3)), frame_idx=3, sensor_pose=other)
    _, mesh = s.mesh_with_info("ply")
    si = s.info()
    _, recon = c.reconstruct_with_info([np.ones((5, 3))], format="ply", sensor_pose=pose.tolist())
    create, push, _, _, post = rec.requests
    assert json.loads(create.content) == {"sensor_pose": pose.tolist()}
    sent = [float(v) for v in push.url.params["sensor_pose"].split(",")]
    assert sent == other.ravel().tolist()  # 16 numbers, row-major, exactly (1/3 survives the trip)
    assert push.headers["content-type"] == "application/x-npy" and push.url.params["frame_idx"] == "3"
    assert (mesh.residual_median_mm, mesh.residual_p90_mm, mesh.fits) == (1.234, 3.5, True)
    assert mesh.center == [0.01, -0.02, 0.125]
    assert (si.center_mode, si.reanchors, si.sensor_pose) == ("observed", 2, pose.tolist())
    assert post.url.params["sensor_pose"] == pose_param(pose) and recon.fits is False
    assert recon.residual_median_mm == 1.234 and recon.center == [0.01, -0.02, 0.125]
    # a pose that is not 16 numbers is refused before anything is sent
    with pytest.raises(ValueError, match="4x4"):
        c.create_session(sensor_pose=np.eye(3))
    with pytest.raises(ValueError, match="4x4"):
        s.push(np.ones((5, 3)), sensor_pose=[1.0, 2.0])
    with pytest.raises(ValueError, match="4x4"):
        c.reconstruct([np.ones((5, 3))], sensor_pose=np.eye(4)[:3])
    assert len(rec.requests) == 5


def test_facts_an_older_server_does_not_send_are_none():
    info = MeshInfo.from_headers(httpx.Headers({"parco-faces": "3"}))
    assert info.n_faces == 3
    assert (info.residual_median_mm, info.residual_p90_mm, info.fits, info.center) == (None,) * 4
    rec = Recorder(httpx.Response(200, json=INFO))  # no center_mode / reanchors / sensor_pose
    c, _ = client(rec)
    si = c.session("abc").info()
    assert (si.center_mode, si.reanchors, si.sensor_pose) == ("fixed", 0, None)


def test_read_recording_sensor_poses(tmp_path):
    clouds = [np.full((4, 3), i, np.float64) for i in range(3)]
    per_frame = np.stack([rigid((float(i), 0.0, 0.0)) for i in range(3)])
    path = tmp_path / "rec.npz"
    np.savez(path, **{f"frame_{i:04d}": c for i, c in enumerate(clouds)}, sensor_pose=per_frame)
    idx, it, _, n = read_recording(path, start=1)
    assert idx == [1, 2] and n == 2 and [int(c[0, 0]) for c in it] == [1, 2]  # the pose is not a cloud
    np.testing.assert_array_equal(read_poses(path, start=1), per_frame[1:])
    np.savez(path, frame_0=clouds[0], frame_1=clouds[1], sensor_pose=rigid())
    np.testing.assert_array_equal(read_poses(path), rigid())
    np.savez(path, frame_0=clouds[0], frame_1=clouds[1], sensor_pose=per_frame)
    with pytest.raises(ValueError, match=r"\(4, 4\) or \(2, 4, 4\), got \(3, 4, 4\)"):
        read_poses(path)
    np.savez(path, frame_0=clouds[0])
    assert read_poses(path) is None
    with pytest.raises(ValueError, match="is a folder, not a recording"):
        read_poses(tmp_path)  # a folder is not a recording: it names `parco data recording`
    np.testing.assert_array_equal(parse_pose(pose_param(rigid())), rigid())
    with pytest.raises(ValueError, match="16 comma-separated numbers, got 2"):
        parse_pose("1,2")
    with pytest.raises(ValueError, match="16 comma-separated"):
        parse_pose("a,b")
