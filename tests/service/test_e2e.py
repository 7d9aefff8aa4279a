"""End to end through a real uvicorn server, driven by the thin client: a simulated camera sequence
streamed into a session, its mesh, SDF grid and queries checked against each other and against the
engine run in-process; every body format; the stateless reconstruct; the client CLI."""

from __future__ import annotations

import io
import json

import httpx
import numpy as np
import pytest
import trimesh

from parco.clients import ConflictError, GoneError, ParcoClient
from parco.clients.cli import main as client_main
from parco.core.frames import ModelFrame
from parco.core.recording import read_recording
from parco.service.engine import Engine, load_bundle

FRAME = ModelFrame()
CENTER = np.array(FRAME.center)


@pytest.fixture(scope="module")
def client(server):
    with ParcoClient(server.url, timeout=60) as c:
        yield c


def expected_sdf(engine, clouds, query, window=None):
    """The engine in-process: the same frames, the same window -> the reference distances."""
    s = engine.stream(None, window)
    for c in clouds:
        s.add_frame(c)
    return s.field().sdf_world(query)


def test_stream_a_camera_sequence_end_to_end(client, server, service_engine, band_clouds):
    T = service_engine.window
    assert client.health() == {"status": "ok"} and client.ready()
    model = client.model()
    assert model["window"] == T == 4 and model["limits"]["max_points"] == 4000
    with client.create_session() as session:
        info = session.info()
        assert info.window == T and info.frames_held == 0 and info.last_frame_idx is None
        assert info.model_id == model["model_id"] and info.center == [0.0, 0.0, 0.12]
        for f, cloud in enumerate(band_clouds):
            ack = session.push(cloud, frame_idx=10 + f)
            assert (ack.frame_idx, ack.frames_held, ack.window) == (10 + f, min(f + 1, T), T)
            assert ack.points_received == len(cloud) == ack.points_inside and not ack.replayed
        info = session.info()
        assert info.frames_held == T and info.frames_seen == len(band_clouds)
        assert info.last_frame_idx == 17 and info.frame_indices == [14, 15, 16, 17]

        # The mesh: a GLB that trimesh reads, whose facts match the headers, in world meters.
        glb, facts = session.mesh_with_info("glb", 32)
        assert glb[:4] == b"glTF" and facts.frame_idx == 17 and facts.resolution == 32 and not facts.empty
        tm = session.mesh(format="glb", resolution=32, as_trimesh=True)
        assert isinstance(tm, trimesh.Trimesh)
        assert (len(tm.vertices), len(tm.faces)) == (facts.n_vertices, facts.n_faces) and facts.n_faces > 100
        lo, hi = np.array(model["domain_world"]["min"]), np.array(model["domain_world"]["max"])
        assert np.all(tm.vertices >= lo - 1e-6) and np.all(tm.vertices <= hi + 1e-6)
        for fmt, magic in (("ply", b"ply"), ("obj", b"")):
            data, f2 = session.mesh_with_info(fmt, 32)
            assert data.startswith(magic) and f2.n_faces == facts.n_faces
        assert len(session.mesh(format="obj", resolution=32, as_trimesh=True).faces) == facts.n_faces

        # Queries: the surface is the zero set (|sdf| at mesh vertices under a voxel, away from the domain
        # boundary, where the mesher closes surfaces that leave the domain), and the distances equal the
        # engine's on the same window.
        voxel = 2 * 0.24 / 31
        d = session.query(tm.vertices)
        assert d.dtype == np.float32 and d.shape == (len(tm.vertices),)
        inner = np.all((tm.vertices > lo + 1.5 * voxel) & (tm.vertices < hi - 1.5 * voxel), axis=1)
        assert inner.sum() > 100 and np.abs(d[inner]).max() < voxel
        rng = np.random.default_rng(0)
        q = rng.uniform(lo, hi, (500, 3))
        np.testing.assert_allclose(
            session.query(q), expected_sdf(service_engine, band_clouds[-T:], q), atol=1e-6
        )

        # The grid: origin and voxel size, and values equal to queries at the lattice points.
        grid, origin, vox = session.sdf_grid(16)
        assert grid.shape == (16, 16, 16) and grid.dtype == np.float32
        np.testing.assert_allclose(origin, [-0.24, -0.24, -0.12], atol=1e-12)
        assert vox == pytest.approx(0.48 / 15)
        ijk = rng.integers(0, 16, (50, 3))
        np.testing.assert_allclose(session.query(origin + vox * ijk), grid[tuple(ijk.T)], atol=1e-6)
        r = httpx.get(
            f"{server.url}/v1/sessions/{session.id}/sdf", params={"resolution": 16, "format": "json"}
        )
        doc = r.json()
        assert (
            doc["shape"] == [16, 16, 16]
            and doc["frame_idx"] == 17
            and doc["voxel_size"] == pytest.approx(vox)
        )
        np.testing.assert_allclose(np.array(doc["sdf"]).reshape(16, 16, 16), grid, atol=1e-7)
        sid = session.id
    with pytest.raises(GoneError) as e:  # the context manager deleted it
        client.session(sid).info()
    assert e.value.status_code == 410 and e.value.reason == "deleted" and "deleted" in e.value.message
    client.session(sid).close()  # deleting again is fine (204)


def test_server_numbers_frames_and_a_repeat_is_replayed(client, band_clouds):
    with client.create_session(window=2) as s:
        assert [s.push(c).frame_idx for c in band_clouds[:3]] == [0, 1, 2]
        before = s.info()
        ack = s.push(band_clouds[2], frame_idx=2)  # a repeat: the original answer, nothing changes
        assert ack.replayed and ack.frame_idx == 2 and ack.frames_seen == 3
        assert s.info() == before
        with pytest.raises(ConflictError, match="other points"):  # the same index with other points
            s.push(band_clouds[0], frame_idx=2)
        assert s.info() == before
        assert s.push(band_clouds[3]).frame_idx == 3
        assert s.info().frame_indices == [2, 3]


def _ply(points: np.ndarray, binary: bool) -> bytes:
    pc = trimesh.PointCloud(points)
    return trimesh.exchange.ply.export_ply(pc, encoding="binary" if binary else "ascii")


def test_every_body_format_gives_the_same_field(server, band_clouds, service_engine):
    cloud = band_clouds[3].astype(np.float32).astype(np.float64)  # exactly representable in every format
    q = np.random.default_rng(1).uniform(-0.2, 0.2, (200, 3)) + CENTER
    ref = expected_sdf(service_engine, [cloud], q, window=1)

    def npy(a):
        buf = io.BytesIO()
        np.save(buf, a)
        return buf.getvalue()

    bodies = {
        "json": ("application/json", json.dumps({"points": cloud.tolist()}).encode()),
        "json+charset": ("application/json; charset=utf-8", json.dumps({"points": cloud.tolist()}).encode()),
        "npy f64": ("application/x-npy", npy(cloud)),
        "npy f32": ("application/x-npy", npy(cloud.astype(np.float32))),
        "npy big-endian": ("application/x-npy", npy(cloud.astype(">f8"))),
        "raw": ("application/octet-stream", cloud.astype("<f4").tobytes()),
        "ply ascii": ("application/ply", _ply(cloud, False)),
        "ply binary": ("model/ply", _ply(cloud, True)),
    }
    with httpx.Client(base_url=server.url) as http:
        for name, (ctype, body) in bodies.items():
            sid = http.post("/v1/sessions", json={"window": 1}).json()["id"]
            r = http.post(
                f"/v1/sessions/{sid}/frames",
                content=body,
                headers={"content-type": ctype},
                params={"frame_idx": 5},
            )
            assert r.status_code == 200, (name, r.text)
            assert r.json()["points_received"] == len(cloud) and r.json()["frame_idx"] == 5, name
            # query points in the same formats too
            r = http.post(f"/v1/sessions/{sid}/sdf", json={"points": q.tolist()})
            got = np.array(r.json()["sdf"], np.float32)
            if name == "ply ascii":  # written with 8 decimals: the cloud is not bit-identical
                np.testing.assert_allclose(got, ref, atol=1e-6, err_msg=name)
            else:
                np.testing.assert_array_equal(got, ref, err_msg=name)
            r = http.post(
                f"/v1/sessions/{sid}/sdf",
                params={"format": "npy"},
                content=q.astype("<f4").tobytes(),
                headers={"content-type": "application/octet-stream"},
            )
            assert r.headers["content-type"] == "application/x-npy"
            np.testing.assert_allclose(np.load(io.BytesIO(r.content)), ref, atol=1e-6, err_msg=name)
            assert http.delete(f"/v1/sessions/{sid}").status_code == 204


def test_json_frame_idx_in_body(server, band_clouds):
    with httpx.Client(base_url=server.url) as http:
        sid = http.post("/v1/sessions").json()["id"]
        r = http.post(f"/v1/sessions/{sid}/frames", json={"points": band_clouds[0].tolist(), "frame_idx": 17})
        assert r.status_code == 200 and r.json()["frame_idx"] == 17 and r.headers["parco-replayed"] == "false"
        r = http.post(f"/v1/sessions/{sid}/frames", json={"points": band_clouds[0].tolist(), "frame_idx": 17})
        assert r.status_code == 200 and r.headers["parco-replayed"] == "true"
        assert r.headers["x-request-id"]
        http.delete(f"/v1/sessions/{sid}")


def test_reconstruct_equals_a_session_on_the_same_window(client, server, band_clouds):
    window = band_clouds[2:6]
    with client.create_session() as s:
        for c in window:
            s.push(c)
        want, want_facts = s.mesh_with_info("ply", 32)
    got, facts = client.reconstruct_with_info(window, format="ply", resolution=32)
    assert got == want and facts.frame_idx is None
    assert (facts.n_faces, facts.genus, facts.components) == (
        want_facts.n_faces,
        want_facts.genus,
        want_facts.components,
    )
    r = httpx.post(
        f"{server.url}/v1/reconstruct",
        params={"format": "ply", "resolution": 32},
        json={"clouds": [c.tolist() for c in window], "center": [0.0, 0.0, 0.12]},
    )
    assert r.status_code == 200 and r.content == want
    r = httpx.post(
        f"{server.url}/v1/reconstruct",
        params={"format": "ply", "resolution": 32},
        json=[c.tolist() for c in window],
    )
    assert r.status_code == 200 and r.content == want
    # a different centre moves the whole surface: the same clouds shifted give the shifted mesh
    shift = np.array([0.05, -0.02, 0.01])
    moved = client.reconstruct(
        [c + shift for c in window],
        format="ply",
        resolution=32,
        center=np.array([0, 0, 0.12]) + shift,
        as_trimesh=True,
    )
    base = trimesh.load(io.BytesIO(want), file_type="ply", process=False)
    np.testing.assert_allclose(moved.vertices, base.vertices + shift, atol=1e-5)
    # too long a window is refused
    r = httpx.post(f"{server.url}/v1/reconstruct", json=[c.tolist() for c in band_clouds[:5]])
    assert r.status_code == 422 and "at most T = 4" in r.json()["detail"]


def test_client_cli_replays_a_recording(server, band_clouds, tmp_path, capsys):
    rec = tmp_path / "rec.npz"
    np.savez(
        rec,
        **{f"frame_{i:04d}": c for i, c in enumerate(band_clouds[:5])},
        frame_idx=np.arange(100, 105),
        center=np.array([0.0, 0.0, 0.12]),
    )
    idx, clouds, center, n = read_recording(rec)
    assert idx == [100, 101, 102, 103, 104] and n == 5 and center == [0.0, 0.0, 0.12]
    np.testing.assert_array_equal(next(clouds), band_clouds[0])
    out = tmp_path / "out"
    client_main(
        [
            "--url",
            server.url,
            "stream",
            str(rec),
            "--out",
            str(out),
            "--resolution",
            "16",
            "--every",
            "2",
            "--format",
            "ply",
            "--quiet",
        ]
    )
    printed = json.loads(capsys.readouterr().out)
    assert printed["frames"] == 5 and printed["meshes"] == 3
    assert sorted(p.name for p in out.glob("*.ply")) == [
        "mesh_000101.ply",
        "mesh_000103.ply",
        "mesh_000104.ply",
    ]
    summary = json.loads((out / "stream.json").read_text())
    assert [r["frame_idx"] for r in summary["records"]] == idx
    assert all(r["faces"] > 0 for r in summary["records"] if "file" in r)
    m = trimesh.load(out / "mesh_000104.ply", process=False)
    assert len(m.faces) == summary["records"][-1]["faces"]
    with pytest.raises(SystemExit, match="no frames"):
        client_main(["--url", server.url, "stream", str(rec), "--out", str(out), "--start", "9", "--quiet"])
    # --views / --blend go with every mesh request (this server has one view: two are refused)
    argv = ["--url", server.url, "stream", str(rec), "--out", str(out), "--resolution", "16", "--quiet"]
    client_main([*argv, "--views", "1", "--blend", "1"])
    capsys.readouterr()
    records = json.loads((out / "stream.json").read_text())["records"]
    assert {(r["views"], r["blend"]) for r in records if "file" in r} == {(1, 1)}
    with pytest.raises(SystemExit, match="views must be a whole number between 1 and 1"):
        client_main([*argv, "--views", "2"])


def test_client_cli_replays_a_recording_in_a_sensor_frame(server, band_clouds, tmp_path, capsys):
    """Clouds in a sensor's frame with their poses (per frame in the .npz, or one --sensor-pose) are
    replayed with those poses: the records equal a client's replay of the same clouds and poses, and
    carry the observation residual and the domain centre."""

    def pose(angle: float, t: tuple[float, float, float]) -> np.ndarray:
        out = np.eye(4)
        out[:2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
        out[:3, 3] = t
        return out

    clouds = band_clouds[:3]
    poses = np.stack([pose(0.4 * i, (0.1 * i, -0.2, 0.5)) for i in range(3)])
    runs = {  # name: (sensor clouds, the pose of each)
        "per_frame": ([(c - t[:3, 3]) @ t[:3, :3] for c, t in zip(clouds, poses, strict=True)], list(poses)),
        "flag": ([(c - poses[1][:3, 3]) @ poses[1][:3, :3] for c in clouds], [poses[1]] * 3),
    }
    with ParcoClient(server.url) as c:
        for name, (sensor, sensor_poses) in runs.items():
            rec = tmp_path / f"{name}.npz"
            extra = {"sensor_pose": poses} if name == "per_frame" else {}
            np.savez(rec, **{f"frame_{i:04d}": x for i, x in enumerate(sensor)}, **extra)
            argv = [
                "--url",
                server.url,
                "stream",
                str(rec),
                "--out",
                str(tmp_path / name),
                "--resolution",
                "16",
            ]
            if name == "flag":
                argv += ["--sensor-pose", ",".join(repr(float(v)) for v in poses[1].ravel())]
            client_main([*argv, "--format", "ply", "--quiet"])
            printed = json.loads(capsys.readouterr().out)
            records = json.loads((tmp_path / name / "stream.json").read_text())["records"]
            assert printed["unfit_meshes"] == sum(r["fits"] is False for r in records)
            with c.create_session() as s:
                for r, x, p in zip(records, sensor, sensor_poses, strict=True):
                    s.push(x, sensor_pose=p)
                    _, info = s.mesh_with_info("ply", 16)
                    assert (r["residual_median_mm"], r["residual_p90_mm"]) == (
                        info.residual_median_mm,
                        info.residual_p90_mm,
                    )
                    assert (r["fits"], r["center"], r["faces"]) == (info.fits, info.center, info.n_faces)
                    assert r["residual_median_mm"] > 0 and r["center"] == list(CENTER)
    with pytest.raises(SystemExit, match="16 comma-separated numbers, got 3"):
        client_main(
            [
                "--url",
                server.url,
                "stream",
                str(tmp_path / "flag.npz"),
                "--out",
                str(tmp_path / "x"),
                "--sensor-pose",
                "1,2,3",
                "--quiet",
            ]
        )


class NoSurfaceEngine(Engine):
    """A field that is positive everywhere: no zero crossing, so no surface."""

    def field(self, z, center=None, view=0):
        f = super().field(z, center, view)
        f.sdf = f.sdf_local = lambda p: np.ones(len(p), np.float32)
        return f


def test_a_field_without_surface_gives_an_empty_mesh_not_an_error(live_server, service_bundle, band_clouds):
    engine = NoSurfaceEngine(load_bundle(service_bundle))
    with live_server(engine=engine) as srv, ParcoClient(srv.url) as c, c.create_session() as s:
        s.push(band_clouds[0])
        for fmt in ("glb", "ply", "obj"):
            data, info = s.mesh_with_info(fmt, 16)
            assert info.empty and info.n_faces == 0 and info.frame_idx == 0 and data
            assert len(s.mesh(format=fmt, resolution=16, as_trimesh=True).faces) == 0
        assert c.reconstruct_with_info([band_clouds[0]], resolution=16)[1].empty
    engine.close()
