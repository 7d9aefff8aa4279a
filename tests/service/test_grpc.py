"""The gRPC front-end (issue 12): ``parco.v1.ReconstructionService`` beside HTTP in one process, over one
engine, one session store and one set of limits.

What is checked, against a live uvicorn server whose lifespan runs the gRPC server on a free port:
health (NOT_SERVING until the model loads, SERVING after) and reflection; every unary call gives what
its HTTP route gives for the same session (mesh facts and bytes, SDF grid, distances, a stateless
reconstruction, the model document); sessions cross protocols both ways; every error maps to its status
code with the HTTP problem in an ErrorInfo (and RetryInfo where HTTP sends Retry-After), and leaves the
session exactly as it was; message size limits; API keys and ownership; a deadline that passes before
the work starts leaves the session unchanged; the bidirectional stream (acks, meshes every N frames,
rejected messages answered in the stream, an ended session ending it); the client CLI over gRPC; the
metrics count gRPC calls.
"""

from __future__ import annotations

import json
import threading
import time

import grpc
import httpx
import numpy as np
import pytest
from google.rpc import error_details_pb2
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from grpc_status import rpc_status

from parco.clients import (
    AuthenticationError,
    ConflictError,
    GoneError,
    InvalidRequestError,
    NotFoundError,
    OverloadedError,
    ParcoClient,
    ParcoGrpcClient,
    PermissionDeniedError,
    TooLargeError,
)
from parco.clients.cli import main as client_main
from parco.core.mesh import load_trimesh
from parco.service.keys import entry, new_key
from parco.v1 import reconstruction_pb2 as pb
from parco.v1 import reconstruction_pb2_grpc as pb_grpc

NPY = "application/x-npy"


def target(srv) -> str:
    return f"127.0.0.1:{srv.app.state.grpc.port}"


@pytest.fixture(scope="module")
def both(service_bundle, service_engine):
    """One server with HTTP and gRPC on free ports (the shared test engine; time stands still)."""
    from parco.service.app import create_app
    from tests.service.conftest import FakeClock, LiveServer, test_settings

    app = create_app(
        test_settings(service_bundle, grpc=True, grpc_port=0), engine=service_engine, clock=FakeClock()
    )
    with LiveServer(app) as srv:
        yield srv


@pytest.fixture(scope="module")
def grpc_client(both):
    with ParcoGrpcClient(target(both), timeout=60, max_retries=0) as c:
        yield c


@pytest.fixture(scope="module")
def http_client(both):
    with ParcoClient(both.url, max_retries=0) as c:
        yield c


def raw_stub(srv, metadata=()):
    channel = grpc.insecure_channel(target(srv))
    return channel, pb_grpc.ReconstructionServiceStub(channel)


def details(e: grpc.RpcError) -> tuple[error_details_pb2.ErrorInfo, error_details_pb2.RetryInfo | None]:
    """The ErrorInfo (and RetryInfo, if any) a failed call carried."""
    status = rpc_status.from_call(e)
    assert status is not None, "the status carries no details"
    info, retry = None, None
    for d in status.details:
        if d.Is(error_details_pb2.ErrorInfo.DESCRIPTOR):
            info = error_details_pb2.ErrorInfo()
            d.Unpack(info)
        if d.Is(error_details_pb2.RetryInfo.DESCRIPTOR):
            retry = error_details_pb2.RetryInfo()
            d.Unpack(retry)
    assert info is not None and info.domain == "parco.v1"
    return info, retry


def cloud_msg(points: np.ndarray) -> pb.PointCloud:
    p = np.ascontiguousarray(points, "<f4")
    return pb.PointCloud(data=p.tobytes(), shape=list(p.shape))


# ---- standard services ---------------------------------------------------------------------------------


def test_health_is_serving_once_the_model_is_loaded_and_reflection_lists_the_services(both):
    channel = grpc.insecure_channel(target(both))
    health = health_pb2_grpc.HealthStub(channel)
    for name in ("", "parco.v1.ReconstructionService"):
        r = health.Check(health_pb2.HealthCheckRequest(service=name), timeout=10)
        assert r.status == health_pb2.HealthCheckResponse.SERVING
    refl = reflection_pb2_grpc.ServerReflectionStub(channel)
    answers = list(
        refl.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]))
    )
    names = {s.name for s in answers[0].list_services_response.service}
    assert {"parco.v1.ReconstructionService", "grpc.health.v1.Health"} <= names
    # and it describes our messages, so generic tools (grpcurl) can build requests
    req = reflection_pb2.ServerReflectionRequest(file_containing_symbol="parco.v1.ReconstructionService")
    (answer,) = refl.ServerReflectionInfo(iter([req]))
    assert answer.file_descriptor_response.file_descriptor_proto
    channel.close()


def test_not_serving_until_the_model_loads(live_server, tmp_path):
    """A bundle that cannot load: health stays NOT_SERVING and calls are UNAVAILABLE with the reason."""
    with live_server(engine=None, model_dir=tmp_path / "missing", grpc=True, grpc_port=0) as srv:
        deadline = time.monotonic() + 20
        while srv.service.load_error is None and time.monotonic() < deadline:
            time.sleep(0.05)
        channel, stub = raw_stub(srv)
        health = health_pb2_grpc.HealthStub(channel)
        r = health.Check(health_pb2.HealthCheckRequest(service=""), timeout=10)
        assert r.status == health_pb2.HealthCheckResponse.NOT_SERVING
        with pytest.raises(grpc.RpcError) as e:
            stub.CreateSession(pb.CreateSessionRequest(), timeout=10)
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE
        assert "failed to load" in e.value.details()
        info, retry = details(e.value)
        assert info.reason == "NOT_READY" and retry is not None
        channel.close()


# ---- the same answers as HTTP --------------------------------------------------------------------------


def test_unary_calls_answer_as_http_does_on_the_same_session(grpc_client, http_client, band_clouds):
    session = grpc_client.create_session()
    for f, c in enumerate(band_clouds[:5]):
        ack = session.push(c, frame_idx=10 + f)
        assert ack.frame_idx == 10 + f and ack.points_received == len(c)
    info = session.info()
    assert info == http_client.session(session.id).info()
    assert info.frames_seen == 5 and info.frame_indices == [11, 12, 13, 14] and info.last_frame_idx == 14

    data, facts = session.mesh_with_info("glb", 32)
    http_data, http_facts = http_client.session(session.id).mesh_with_info("glb", 32)
    assert data == http_data
    same = ("empty", "genus", "components", "watertight", "n_vertices", "n_faces", "resolution", "method")
    assert all(getattr(facts, k) == getattr(http_facts, k) for k in same)
    assert facts.frame_idx == 14 and facts.center == pytest.approx(http_facts.center)
    assert facts.residual_median_mm == pytest.approx(http_facts.residual_median_mm, abs=1e-3)
    assert (facts.fits, facts.view, facts.blend, facts.refinement, facts.refine_frames, facts.scale) == (
        http_facts.fits,
        http_facts.view,
        http_facts.blend,
        http_facts.refinement,
        http_facts.refine_frames,
        http_facts.scale,
    )
    assert http_facts.scale == 1.0
    assert facts.companion == http_facts.companion == "off"  # no companion model
    assert http_facts.refine_frames == (0 if http_facts.refinement in ("off", "reverted") else 1)
    assert http_facts.blend == 1  # the test server's setting: the served view alone
    assert http_facts.surface_variation is not None  # the newest cloud's: a band's surface
    assert facts.surface_variation == pytest.approx(http_facts.surface_variation, abs=1e-4)
    assert {"aggregate", "mesh", "serialize"} <= set(facts.timings)
    assert len(load_trimesh(data, "glb").faces) == facts.n_faces > 0
    for fmt in ("ply", "obj"):
        assert session.mesh(fmt, 32) == http_client.session(session.id).mesh(fmt, 32)

    grid, origin, voxel = session.sdf_grid(16)
    http_grid, http_origin, http_voxel = http_client.session(session.id).sdf_grid(16)
    np.testing.assert_array_equal(grid, http_grid)
    np.testing.assert_array_equal(origin, http_origin)
    assert voxel == http_voxel and grid.shape == (16, 16, 16)

    q = np.concatenate([band_clouds[4][:50], np.zeros((1, 3))])
    np.testing.assert_array_equal(session.query(q), http_client.session(session.id).query(q))
    assert session.info().frames_seen == 5  # reads changed nothing


def test_reconstruct_and_model_answer_as_http_does(grpc_client, http_client, band_clouds):
    window = band_clouds[:4]
    data, facts = grpc_client.reconstruct_with_info(window, format="ply", resolution=32)
    http_data, http_facts = http_client.reconstruct_with_info(window, format="ply", resolution=32)
    assert data == http_data and facts.genus == http_facts.genus and facts.frame_idx is None
    assert grpc_client.model() == http_client.model()


def test_a_session_crosses_protocols_both_ways(grpc_client, http_client, band_clouds):
    over_http = http_client.create_session(window=3)
    over_http.push(band_clouds[0], frame_idx=0)
    over_grpc = grpc_client.session(over_http.id)
    assert over_grpc.push(band_clouds[1], frame_idx=1).frames_held == 2
    assert over_http.push(band_clouds[2], frame_idx=2).frames_seen == 3
    assert over_grpc.info().frame_indices == [0, 1, 2]
    assert over_grpc.push(band_clouds[1], frame_idx=1).replayed  # a retry over the other protocol
    made = grpc_client.create_session(center=[0.0, 0.0, 0.1], sensor_pose=np.eye(4), idle_ttl_s=60)
    doc = http_client.session(made.id).info()
    assert doc.center_mode == "fixed" and doc.idle_ttl_s == 60 and doc.sensor_pose == np.eye(4).tolist()
    made.close()
    with pytest.raises(GoneError) as e:
        http_client.session(made.id).info()
    assert e.value.reason == "deleted"


# ---- errors --------------------------------------------------------------------------------------------


def test_rejected_messages_map_to_status_codes_and_change_nothing(both, grpc_client, band_clouds):
    session = grpc_client.create_session()
    session.push(band_clouds[0], frame_idx=5)
    before = session.info()
    channel, stub = raw_stub(both)
    good = cloud_msg(band_clouds[1])
    nan = band_clouds[1].copy()
    nan[3, 1] = np.nan
    cases = {
        "NON_FINITE_POINTS": (pb.PushFrameRequest(session_id=session.id, points=cloud_msg(nan)), 422),
        "INVALID_SHAPE": (
            pb.PushFrameRequest(session_id=session.id, points=pb.PointCloud(data=good.data, shape=[10, 2])),
            422,
        ),
        "TOO_MANY_POINTS": (
            pb.PushFrameRequest(session_id=session.id, points=cloud_msg(np.zeros((4001, 3)))),
            413,
        ),
        "INVALID_FRAME_IDX": (pb.PushFrameRequest(session_id=session.id, points=good, frame_idx=-1), 422),
        "INVALID_SENSOR_POSE": (
            pb.PushFrameRequest(session_id=session.id, points=good, sensor_pose=pb.Pose(matrix=[1.0] * 16)),
            422,
        ),
    }
    short = pb.PointCloud(data=good.data[:-4], shape=list(good.shape))
    cases["INVALID_SHAPE_BYTES"] = (pb.PushFrameRequest(session_id=session.id, points=short), 422)
    for name, (req, http) in cases.items():
        with pytest.raises(grpc.RpcError) as e:
            stub.PushFrame(req, timeout=30)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, name
        info, _ = details(e.value)
        assert info.reason == name.removesuffix("_BYTES") and info.metadata["http_status"] == str(http)
        assert session.info() == before, name

    with pytest.raises(grpc.RpcError) as e:
        stub.PushFrame(pb.PushFrameRequest(session_id=session.id, points=good, frame_idx=4), timeout=30)
    assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    info, _ = details(e.value)
    assert info.reason == "STALE_FRAME" and info.metadata["last_frame_idx"] == "5"
    assert "older than the session's last frame 5" in e.value.details()

    with pytest.raises(grpc.RpcError) as e:
        stub.GetMesh(pb.GetMeshRequest(session_id=session.id, resolution=1000), timeout=30)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "resolution must be in" in e.value.details()
    with pytest.raises(grpc.RpcError) as e:
        stub.GetSession(pb.GetSessionRequest(session_id="nope"), timeout=30)
    assert e.value.code() == grpc.StatusCode.NOT_FOUND and details(e.value)[0].reason == "UNKNOWN_SESSION"
    assert session.info() == before
    channel.close()

    # the client raises the HTTP client's exceptions
    with pytest.raises(InvalidRequestError, match="non-finite"):
        session.push(nan)
    with pytest.raises(TooLargeError):
        session.push(np.zeros((4001, 3)))
    with pytest.raises(ConflictError) as c:
        session.push(band_clouds[1], frame_idx=1)
    assert c.value.problem["last_frame_idx"] == 5 and c.value.type.endswith("stale-frame")
    empty = grpc_client.create_session()
    with pytest.raises(ConflictError, match="no frames yet"):
        empty.mesh()
    with pytest.raises(NotFoundError):
        grpc_client.session("nope").info()
    empty.close()
    with pytest.raises(GoneError) as g:
        empty.push(band_clouds[0])
    assert g.value.reason == "deleted" and g.value.problem["grpc_code"] == "NOT_FOUND"
    assert session.info() == before


def test_a_message_over_the_size_limit_is_refused_before_it_is_parsed(both, grpc_client):
    """max_body_bytes (1 MiB in the test settings) bounds every message in."""
    session = grpc_client.create_session()
    channel, stub = raw_stub(both)
    big = pb.PointCloud(data=bytes(12 * 90_000), shape=[90_000, 3])  # ~1.08 MB
    with pytest.raises(grpc.RpcError) as e:
        stub.PushFrame(pb.PushFrameRequest(session_id=session.id, points=big), timeout=30)
    assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    assert session.info().frames_seen == 0
    channel.close()


def test_a_saturated_server_is_resource_exhausted_with_a_retry_delay(both, grpc_client, band_clouds):
    session = grpc_client.create_session()
    pool = both.service.pool
    pool.admitted["frames"] += pool.limits["frames"]  # every slot of the push lane taken
    try:
        channel, stub = raw_stub(both)
        with pytest.raises(grpc.RpcError) as e:
            stub.PushFrame(
                pb.PushFrameRequest(session_id=session.id, points=cloud_msg(band_clouds[0])), timeout=30
            )
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        info, retry = details(e.value)
        assert info.reason == "SERVER_BUSY" and retry is not None and retry.retry_delay.seconds == 1
        channel.close()
        with pytest.raises(OverloadedError) as o:
            session.push(band_clouds[0])
        assert o.value.retry_after == 1.0
    finally:
        pool.admitted["frames"] -= pool.limits["frames"]
    assert session.info().frames_seen == 0


def test_a_deadline_that_passes_before_the_work_starts_changes_nothing(both, grpc_client, band_clouds):
    """Every frame worker busy: the push waits past its deadline, the client gets DEADLINE_EXCEEDED, and when
    a worker frees up the push is not run."""
    session = grpc_client.create_session()
    session.push(band_clouds[0], frame_idx=0)
    release = threading.Event()
    pool = both.service.pool
    lane = pool.executor("frames")
    blockers = [lane.submit(release.wait, 30) for _ in range(both.service.settings.frame_workers)]
    try:
        channel, stub = raw_stub(both)
        req = pb.PushFrameRequest(session_id=session.id, points=cloud_msg(band_clouds[1]), frame_idx=1)
        with pytest.raises(grpc.RpcError) as e:
            stub.PushFrame(req, timeout=0.5)
        assert e.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        channel.close()
    finally:
        release.set()
        for b in blockers:
            b.result(10)
    time.sleep(0.3)  # the refused push reaches a worker and is dropped there
    info = session.info()
    assert info.frames_seen == 1 and info.frame_indices == [0]


# ---- keys ----------------------------------------------------------------------------------------------


def test_api_keys_and_ownership_hold_over_grpc(live_server, tmp_path, band_clouds):
    plain = {n: new_key() for n in ("alice", "bob", "ops")}
    lines = [entry("alice", "client", plain["alice"]), entry("bob", "client", plain["bob"])]
    lines.append(entry("ops", "admin", plain["ops"]))
    path = tmp_path / "keys.txt"
    path.write_text("\n".join(lines) + "\n")
    with live_server(api_keys_file=path, grpc=True, grpc_port=0) as srv:
        t = target(srv)
        with pytest.raises(AuthenticationError, match="authorization: Bearer KEY"):
            ParcoGrpcClient(t, max_retries=0).create_session()
        with pytest.raises(AuthenticationError):
            ParcoGrpcClient(t, api_key="wrong", max_retries=0).model()
        alice = ParcoGrpcClient(t, api_key=plain["alice"], max_retries=0)
        bob = ParcoGrpcClient(t, api_key=plain["bob"], max_retries=0)
        ops = ParcoGrpcClient(t, api_key=plain["ops"], max_retries=0)
        assert alice.ready()  # health needs no key
        s = alice.create_session()
        s.push(band_clouds[0])
        with pytest.raises(NotFoundError):
            bob.session(s.id).push(band_clouds[1])
        with pytest.raises(NotFoundError):
            bob.session(s.id).close()
        with pytest.raises(PermissionDeniedError):
            alice.sessions()
        listed = ops.sessions()
        assert [(x.id, x.owner, x.frames_seen) for x in listed] == [(s.id, "alice", 1)]
        channel, stub = raw_stub(srv)
        opening = pb.StreamFramesRequest(open=pb.StreamOpen(session_id=s.id))
        with pytest.raises(grpc.RpcError) as e:  # a stream without a key ends at once
            list(stub.StreamFrames(iter([opening]), timeout=30))
        assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
        with pytest.raises(grpc.RpcError) as e:  # another client's session: as if it did not exist
            meta = (("authorization", f"Bearer {plain['bob']}"),)
            list(stub.StreamFrames(iter([opening]), timeout=30, metadata=meta))
        assert e.value.code() == grpc.StatusCode.NOT_FOUND
        channel.close()
        # the HTTP side sees the owner the gRPC side recorded
        r = httpx.get(f"{srv.url}/v1/sessions/{s.id}", headers={"Authorization": f"Bearer {plain['bob']}"})
        assert r.status_code == 404
        assert alice.session(s.id).info().frames_seen == 1
        for c in (alice, bob, ops):
            c.close()


# ---- the stream ----------------------------------------------------------------------------------------


def test_the_stream_acks_frames_sends_meshes_and_survives_rejected_messages(
    grpc_client, http_client, band_clouds
):
    session = grpc_client.create_session()
    with session.stream(mesh_every=2, format="ply", resolution=16) as stream:
        assert stream.opened.id == session.id and stream.opened.frames_seen == 0
        acks = [stream.push(c, frame_idx=f) for f, c in enumerate(band_clouds[:3])]
        assert [a.frame_idx for a in acks] == [0, 1, 2] and acks[-1].frames_held == 3
        before = http_client.session(session.id).info()
        bad = band_clouds[3].copy()
        bad[0, 0] = np.inf
        with pytest.raises(InvalidRequestError, match="non-finite"):
            stream.push(bad, frame_idx=3)
        with pytest.raises(ConflictError) as e:
            stream.push(band_clouds[3], frame_idx=1)
        assert e.value.problem["frame_idx"] == 1 and e.value.type.endswith("frame-conflict")
        assert http_client.session(session.id).info() == before  # rejected messages changed nothing
        assert stream.push(band_clouds[3], frame_idx=3).frames_seen == 4  # the stream goes on
        data, facts = stream.mesh_with_info("glb", 16)
        assert facts.frame_idx == 3 and len(load_trimesh(data, "glb").faces) == facts.n_faces
    # meshes every 2 accepted frames, the last one read while the stream closed
    assert [info.frame_idx for _, info in stream.meshes] == [1, 3]
    assert all(info.resolution == 16 for _, info in stream.meshes)
    assert http_client.session(session.id).info().frame_indices == [0, 1, 2, 3]


def test_a_stream_must_open_on_a_live_session_and_ends_with_it(both, grpc_client, band_clouds):
    channel, stub = raw_stub(both)
    frame = pb.StreamFramesRequest(frame=pb.PushFrameRequest(points=cloud_msg(band_clouds[0])))
    with pytest.raises(grpc.RpcError) as e:
        list(stub.StreamFrames(iter([frame]), timeout=30))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "first message" in e.value.details()
    with pytest.raises(grpc.RpcError) as e:
        list(
            stub.StreamFrames(
                iter([pb.StreamFramesRequest(open=pb.StreamOpen(session_id="nope"))]), timeout=30
            )
        )
    assert e.value.code() == grpc.StatusCode.NOT_FOUND
    channel.close()

    session = grpc_client.create_session()
    with session.stream() as stream:
        stream.push(band_clouds[0])
        grpc_client.session(session.id).close()  # ended by another call
        with pytest.raises(GoneError) as g:
            stream.push(band_clouds[1])
        assert g.value.reason == "deleted"


# ---- around the calls ----------------------------------------------------------------------------------


def test_client_cli_streams_a_recording_over_grpc(both, band_clouds, tmp_path, capsys):
    rec = tmp_path / "rec.npz"
    np.savez(rec, **{f"frame_{i:04d}": c for i, c in enumerate(band_clouds[:4])}, frame_idx=np.arange(7, 11))
    out = tmp_path / "out"
    argv = ["--grpc-target", target(both), "stream", str(rec), "--out", str(out), "--grpc"]
    client_main([*argv, "--resolution", "16", "--every", "2", "--format", "obj", "--quiet"])
    printed = json.loads(capsys.readouterr().out)
    assert printed["frames"] == 4 and printed["meshes"] == 2 and printed["transport"] == "grpc"
    assert sorted(p.name for p in out.glob("*.obj")) == ["mesh_000008.obj", "mesh_000010.obj"]


def test_grpc_calls_are_counted_in_the_metrics(both, grpc_client, http_client):
    grpc_client.model()
    with pytest.raises(NotFoundError):
        grpc_client.session("nope").info()
    text = httpx.get(f"{both.url}/metrics").text
    ok = 'parco_requests_total{method="GRPC",route="/parco.v1.ReconstructionService/GetModel",status="OK"}'
    missing = 'route="/parco.v1.ReconstructionService/GetSession",status="NOT_FOUND"'
    assert ok in text and missing in text


def test_readme_grpc_example_runs(both, band_clouds):
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    code = readme.split("### gRPC", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    assert "127.0.0.1:50051" in code
    ns: dict = {"clouds": band_clouds[:3], "more": band_clouds[3:8]}
    code = code.replace("127.0.0.1:50051", target(both)).replace('"glb", 128', '"glb", 32')
    code = code.replace("mesh_every=10", "mesh_every=2")
    exec(compile(code, "README.md", "exec"), ns)
    assert ns["glb"][:4] == b"glTF" and ns["info"].frame_idx == 2
    assert [info.frame_idx for _, info in ns["stream"].meshes] == [4, 6]


def test_calls_past_grpc_max_concurrent_rpcs_are_refused(live_server, band_clouds):
    """An open stream counts as a call: with one allowed, a second call is RESOURCE_EXHAUSTED while the
    stream lasts, and goes through once it ends."""
    with live_server(grpc=True, grpc_port=0, grpc_max_concurrent_rpcs=1) as srv:
        with ParcoGrpcClient(target(srv), max_retries=0) as c:
            session = c.create_session()
            with session.stream() as stream:
                stream.push(band_clouds[0])
                with pytest.raises(OverloadedError) as e:
                    c.session(session.id).info()
                assert e.value.problem["grpc_code"] == "RESOURCE_EXHAUSTED"
            deadline = time.monotonic() + 10
            while True:  # the server sees the stream end a moment after the client does
                try:
                    assert c.session(session.id).info().frames_seen == 1
                    break
                except OverloadedError:
                    assert time.monotonic() < deadline
                    time.sleep(0.05)
