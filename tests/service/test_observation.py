"""Where the surface is and how well it explains what was seen, through the server: clouds sent in a
sensor's frame with their pose, the observation residual and domain centre on every surface and SDF
response, the settings behind them, and the canonical (observed-median) frame of a session."""

from __future__ import annotations

import dataclasses
import io

import httpx
import numpy as np
import pytest

from parco.clients import InvalidRequestError, MeshInfo, ParcoClient
from parco.service.app import engine_config
from parco.service.engine import Engine, EngineConfig
from parco.service.settings import Settings

OBS = ("parco-observation-residual-mm", "parco-observation-residual-p90-mm", "parco-observation-fit")


def rigid(angle: float = 0.7, axis=(0.3, -0.5, 0.8), t=(0.05, -0.12, 0.3)) -> np.ndarray:
    """A 4x4 world-from-sensor rigid transform (Rodrigues)."""
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    out = np.eye(4)
    out[:3, :3] = np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx
    out[:3, 3] = t
    return out


def to_sensor(world: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World points -> the sensor's frame of ``pose`` (world = R p + t)."""
    return (np.asarray(world, float) - pose[:3, 3]) @ pose[:3, :3]


def pose_text(pose: np.ndarray) -> str:
    return ",".join(repr(float(v)) for v in pose.ravel())


def npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def queries() -> np.ndarray:
    return np.random.default_rng(5).uniform(-0.15, 0.15, (200, 3)) + np.array([0.0, 0.0, 0.12])


def observed(headers: httpx.Headers) -> tuple[float, float, bool, list[float]]:
    """(median mm, p90 mm, fits, domain centre) from a response's headers, checking their form."""
    med, p90, fit = (headers[k] for k in OBS)
    assert fit in ("true", "false")
    for v in (med, p90):
        assert len(v.split(".")[1]) == 3, v  # three decimals
    center = [float(v) for v in headers["parco-domain-center"].split(",")]
    assert len(center) == 3
    return float(med), float(p90), fit == "true", center


@pytest.fixture(scope="module")
def canonical_engine(service_bundle):
    """The test model served as a canonical model: each window centred on its newest cloud's median."""
    e = Engine.load(service_bundle, EngineConfig(workers=1, encoder_threads=1))
    e.anchor_mode = "observed_median"
    yield e
    e.close()


def push_npy(http: httpx.Client, sid: str, cloud: np.ndarray, **params) -> None:
    r = http.post(
        f"/v1/sessions/{sid}/frames",
        content=npy(cloud),
        params=params,
        headers={"content-type": "application/x-npy"},
    )
    assert r.status_code == 200, r.text


@pytest.mark.parametrize("canonical", [False, True], ids=["fixed", "observed_median"])
def test_a_cloud_sent_in_the_sensor_frame_gives_the_world_clouds_surface(
    live_server, canonical_engine, service_engine, band_clouds, canonical
):
    """Each way of sending a pose gives exactly the surface of its cloud mapped to the world, and that
    mapping is the world cloud. (The reference is the mapped cloud sent losslessly as float64, not
    the original world cloud: a float32 rounding of the input, ~1e-8 m, can flip a near-tie in the
    encoder's k-NN and move the SDF by ~1e-4 m, which would say nothing about the poses.)"""
    engine = canonical_engine if canonical else service_engine
    pose, other = rigid(), rigid(-1.1, (1.0, 0.2, 0.1), (-0.2, 0.4, 0.05))
    world = band_clouds[:3]
    q = queries()
    with (
        live_server(engine=engine) as srv,
        ParcoClient(srv.url) as c,
        httpx.Client(base_url=srv.url, timeout=60) as http,
    ):
        cases = []  # (session, [(cloud the server receives, its pose)])
        # the client (float32 .npy): the session's default pose, overridden for the last frame
        s = c.create_session(sensor_pose=pose)
        sent = [
            (to_sensor(w, p).astype(np.float32), p) for w, p in zip(world, (pose, pose, other), strict=True)
        ]
        s.push(sent[0][0])
        s.push(sent[1][0])
        s.push(sent[2][0], sensor_pose=other)
        cases.append((s, sent))
        # a JSON body's sensor_pose field (float64)
        sid = http.post("/v1/sessions").json()["id"]
        sent = [(to_sensor(w, pose), pose) for w in world]
        for cloud, _ in sent:
            body = {"points": cloud.tolist(), "sensor_pose": pose.tolist()}
            assert http.post(f"/v1/sessions/{sid}/frames", json=body).status_code == 200
        cases.append((c.session(sid), sent))
        # a float64 .npy body with the query parameter
        sid = http.post("/v1/sessions").json()["id"]
        sent = [(to_sensor(w, other), other) for w in world]
        for cloud, _ in sent:
            push_npy(http, sid, cloud, sensor_pose=pose_text(other))
        cases.append((c.session(sid), sent))

        for s, sent in cases:
            mapped = [engine.to_world(cloud, p) for cloud, p in sent]
            for m, w in zip(mapped, world, strict=True):
                np.testing.assert_allclose(m, w, atol=1e-6)  # world = R p + t
            ref = http.post("/v1/sessions").json()["id"]
            for m in mapped:
                push_npy(http, ref, m)  # float64, exactly what the posed session mapped
            ref = c.session(ref)
            d = ref.query(q)
            assert np.ptp(d) > 1e-3  # the field varies: the comparison means something
            np.testing.assert_allclose(s.query(q), d, atol=1e-6)
            (mesh, info), (ref_mesh, ref_info) = s.mesh_with_info("ply", 32), ref.mesh_with_info("ply", 32)
            assert mesh == ref_mesh and info == dataclasses.replace(ref_info, timings=info.timings)
            assert s.info().center == ref.info().center
        np.testing.assert_allclose(cases[0][0].info().sensor_pose, pose)
        assert cases[1][0].info().sensor_pose is None

        # stateless: the query parameter (client, float32 .npz), the JSON field and the .npz array
        sensor = [to_sensor(w, pose) for w in world]
        for clouds in (sensor, [x.astype(np.float32) for x in sensor]):
            mapped = [engine.to_world(x, pose) for x in clouds]
            want = http.post(
                "/v1/reconstruct",
                json=[m.tolist() for m in mapped],
                params={"format": "ply", "resolution": 32},
            )
            assert want.status_code == 200, want.text
            if clouds[0].dtype == np.float32:
                got = [c.reconstruct_with_info(clouds, format="ply", resolution=32, sensor_pose=pose)]
            else:
                r = http.post(
                    "/v1/reconstruct",
                    json={"clouds": [x.tolist() for x in clouds], "sensor_pose": pose.tolist()},
                    params={"format": "ply", "resolution": 32},
                )
                buf = io.BytesIO()
                np.savez(buf, *clouds, sensor_pose=pose)
                r2 = http.post(
                    "/v1/reconstruct",
                    content=buf.getvalue(),
                    params={"format": "ply", "resolution": 32},
                    headers={"content-type": "application/x-npz"},
                )
                got = [(x.content, MeshInfo.from_headers(x.headers)) for x in (r, r2)]
            expected = MeshInfo.from_headers(want.headers)
            for data, info in got:
                assert data == want.content
                assert info == dataclasses.replace(expected, timings=info.timings)


def test_residual_and_domain_centre_on_mesh_sdf_and_reconstruct(server, service_engine, band_clouds):
    clouds = [c.astype(np.float32) for c in band_clouds[:3]]  # what the client sends
    replica = service_engine.stream()
    for cloud in clouds:
        replica.add_frame(cloud)
    expected = replica.residual()
    alarm = service_engine.cfg.residual_alarm_mm
    p90_alarm = service_engine.cfg.residual_p90_alarm_mm
    assert expected.surface_variation is not None and expected.surface_variation < 0.1  # a band's surface
    layer = expected.surface_variation <= service_engine.cfg.volume_alarm
    with ParcoClient(server.url) as c, httpx.Client(base_url=server.url) as http:
        s = c.create_session()
        for cloud in clouds:
            s.push(cloud)
        center = s.info().center
        path = f"/v1/sessions/{s.id}"

        _, info = s.mesh_with_info("glb", 32)
        assert info.residual_median_mm == pytest.approx(expected.median_mm, abs=1e-3)
        assert info.residual_p90_mm == pytest.approx(expected.p90_mm, abs=1e-3)
        assert info.residual_p90_mm >= info.residual_median_mm > 0
        held_out = expected.held_out_median_mm <= alarm and expected.held_out_p90_mm <= p90_alarm
        assert info.fits is (
            info.residual_median_mm <= alarm and info.residual_p90_mm <= p90_alarm and held_out and layer
        )
        assert info.surface_variation == pytest.approx(expected.surface_variation, abs=1e-4)
        assert info.center == center
        assert info.refinement == expected.refinement and info.refinement in (
            "applied",
            "shortened",
            "reverted",
            "off",
        )

        answers = [
            http.get(f"{path}/mesh", params={"resolution": 16, "format": "ply"}),
            http.get(f"{path}/sdf", params={"resolution": 16}),
            http.get(f"{path}/sdf", params={"resolution": 16, "format": "json"}),
            http.post(f"{path}/sdf", json={"points": clouds[0][:20].tolist()}),
            http.post(
                f"{path}/sdf",
                params={"format": "npy"},
                content=npy(clouds[0][:20]),
                headers={"content-type": "application/x-npy"},
            ),
        ]
        for r in answers:
            assert r.status_code == 200, r.text
            med, p90, fits, got_center = observed(r.headers)
            assert (med, p90, fits) == (info.residual_median_mm, info.residual_p90_mm, info.fits)
            assert got_center == center
            assert r.headers["parco-refinement"] == info.refinement
            assert r.headers["parco-view"] == "0" and info.view == 0  # one view: the window as sent
            assert float(r.headers["parco-observation-surface-variation"]) == info.surface_variation
            assert int(r.headers["parco-refine-frames"]) == info.refine_frames == expected.refine_frames
            assert r.headers["parco-scale"] == "1" and info.scale == 1.0  # no rescaling by default
            assert r.headers["parco-companion"] == "off" and info.companion == "off"  # no companion
        for r in (answers[2], answers[3]):  # the JSON forms carry the same facts
            doc = r.json()
            assert doc["center"] == center
            assert expected.held_out_median_mm is not None  # the camera's clouds hold more than N points
            assert doc["residual"] == {
                "median_mm": info.residual_median_mm,
                "p90_mm": info.residual_p90_mm,
                "held_out_median_mm": round(expected.held_out_median_mm, 3),
                "held_out_p90_mm": round(expected.held_out_p90_mm, 3),
                "surface_variation": round(expected.surface_variation, 4),
                "fits": info.fits,
                "feedforward_median_mm": info.feedforward_residual_mm,
                "refinement": info.refinement,
                "view": 0,
                "blend": 1,
                "views": 1,
                "refine_frames": expected.refine_frames,
                "scale": 1.0,
                "companion": "off",
            }

        _, rec = c.reconstruct_with_info(clouds, format="ply", resolution=32)
        assert rec.center == list(service_engine.frame.center)  # a fixed-anchor model
        assert rec.residual_median_mm == pytest.approx(expected.median_mm, abs=1e-3)
        assert rec.fits is (
            rec.residual_median_mm <= alarm and rec.residual_p90_mm <= p90_alarm and held_out and layer
        )
        assert rec.surface_variation == pytest.approx(expected.surface_variation, abs=1e-4)
        r = http.post("/v1/reconstruct", json=[cl.tolist() for cl in clouds], params={"resolution": 16})
        assert observed(r.headers)[0] == pytest.approx(expected.median_mm, abs=1e-3)


def test_the_residual_is_computed_once_per_window(server, service_engine, band_clouds, monkeypatch):
    calls = []
    original = Engine.residual
    monkeypatch.setattr(Engine, "residual", lambda self, *a, **k: calls.append(1) or original(self, *a, **k))
    # Per window: the window's residual, and (when the server refines) the feed-forward one refinement
    # reports, both computed once.
    per_window = 1 + (service_engine.cfg.refine.steps > 0)
    with ParcoClient(server.url) as c, c.create_session() as s:
        s.push(band_clouds[0])
        s.mesh(resolution=16)
        s.mesh(resolution=32)
        s.sdf_grid(16)
        s.query(band_clouds[0][:5])
        assert len(calls) == per_window
        s.push(band_clouds[1])
        s.query(band_clouds[0][:5])
        s.mesh(resolution=16)
        assert len(calls) == 2 * per_window


def test_model_info_and_session_info_report_the_frame(server, service_engine, band_clouds):
    with ParcoClient(server.url) as c:
        m = c.model()
        assert m["anchor"] == "fixed" and m["residual_alarm_mm"] == 5.0 and m["reanchor_m"] == 0.01
        assert (m["refine_fallback_steps"], m["refine_open_ratio"]) == ([], 0.5)  # the fixture's engine
        assert m["refine_window_below"] == service_engine.window_below == service_engine.points_per_frame
        assert m["refine_reference_points"] > 0
        assert (EngineConfig.refine.fallback_steps, Settings().refine_fallback_steps) == ((20, 10), [20, 10])
        assert (m["views"], EngineConfig.views, Settings().views) == (1, 5, 5)  # the fixture's, the default
        with c.create_session() as s:
            info = s.info()
            assert (info.center_mode, info.reanchors, info.sensor_pose) == ("fixed", 0, None)
            assert info.center == list(m["frame"]["center"])
        with c.create_session(center=[0.01, 0.0, 0.1], sensor_pose=rigid()) as s:
            s.push(to_sensor(band_clouds[0], rigid()))
            info = s.info()
            assert (info.center, info.center_mode, info.reanchors) == ([0.01, 0.0, 0.1], "fixed", 0)
            np.testing.assert_allclose(info.sensor_pose, rigid())
            assert s.mesh_with_info("ply", 16)[1].center == [0.01, 0.0, 0.1]


def test_settings_set_the_alarm_and_the_reanchor_distance(
    live_server, service_bundle, band_clouds, monkeypatch
):
    monkeypatch.setenv("PARCO_RESIDUAL_ALARM_MM", "2.5")
    monkeypatch.setenv("PARCO_REANCHOR_M", "0.03")
    monkeypatch.setenv("PARCO_RESIDUAL_P90_ALARM_MM", "6")
    monkeypatch.setenv("PARCO_REFINE_STEPS", "7")
    monkeypatch.setenv("PARCO_REFINE_FALLBACK_STEPS", "[3]")
    monkeypatch.setenv("PARCO_REFINE_OPEN_RATIO", "0.25")
    monkeypatch.setenv("PARCO_REFINE_WINDOW_BELOW", "300")
    monkeypatch.setenv("PARCO_VOLUME_ALARM", "0.2")
    cfg = engine_config(Settings())
    assert cfg.volume_alarm == 0.2
    assert (cfg.residual_alarm_mm, cfg.reanchor_m) == (2.5, 0.03)
    assert (cfg.residual_p90_alarm_mm, cfg.refine.steps) == (6.0, 7)
    assert (cfg.refine.fallback_steps, cfg.refine.open_ratio, cfg.refine.window_below) == ((3,), 0.25, 300)
    for name in (
        "RESIDUAL_P90_ALARM_MM",
        "REFINE_STEPS",
        "REFINE_FALLBACK_STEPS",
        "REFINE_OPEN_RATIO",
        "REFINE_WINDOW_BELOW",
        "VOLUME_ALARM",
    ):
        monkeypatch.delenv("PARCO_" + name)
    with pytest.raises(ValueError, match="residual_alarm_mm"):
        Settings(residual_alarm_mm=0)
    with pytest.raises(ValueError, match="volume_alarm"):
        Settings(volume_alarm=0.5)  # above 1/3, the most a neighbourhood's surface variation can be
    monkeypatch.delenv("PARCO_RESIDUAL_ALARM_MM")
    monkeypatch.delenv("PARCO_REANCHOR_M")

    # the service builds its engine from the settings: an alarm nothing can meet flags every surface
    with live_server(engine=None, residual_alarm_mm=1e-9, reanchor_m=0.02) as srv, ParcoClient(srv.url) as c:
        c.wait_ready(timeout=60)
        m = c.model()
        assert (m["residual_alarm_mm"], m["reanchor_m"]) == (1e-9, 0.02)
        assert m["volume_alarm"] == EngineConfig.volume_alarm
        with c.create_session() as s:
            s.push(band_clouds[0])
            info = s.mesh_with_info("ply", 16)[1]
            assert info.fits is False and info.residual_median_mm > 0
            r = httpx.post(f"{srv.url}/v1/sessions/{s.id}/sdf", json={"points": band_clouds[0][:3].tolist()})
            assert r.headers["parco-observation-fit"] == "false" and r.json()["residual"]["fits"] is False
    lenient = Engine.load(
        service_bundle,
        EngineConfig(workers=1, encoder_threads=1, residual_alarm_mm=1e9, residual_p90_alarm_mm=1e9),
    )
    blob = np.random.default_rng(0).normal(lenient.frame.center, 0.03, (2000, 3))  # the README's example
    try:
        with live_server(engine=lenient) as srv, ParcoClient(srv.url) as c:
            with c.create_session() as s:
                s.push(band_clouds[0])
                info = s.mesh_with_info("ply", 16)[1]
                assert info.fits is True and info.surface_variation < lenient.cfg.volume_alarm
            # residual alarms nothing fails, yet a volume of points is still flagged: not a band
            with c.create_session() as s:
                s.push(blob)
                info = s.mesh_with_info("ply", 16)[1]
                assert info.fits is False and info.surface_variation > lenient.cfg.volume_alarm
    finally:
        lenient.close()


def test_an_observed_session_follows_the_band(live_server, canonical_engine, band_clouds):
    cloud = band_clouds[0].astype(np.float32)
    moved = cloud + np.float32([0.05, 0.0, 0.0])  # 5 cm: beyond reanchor_m = 1 cm
    nudged = moved + np.float32([0.001, 0.0, 0.0])  # 1 mm: within it
    q = queries()
    with live_server(engine=canonical_engine) as srv, ParcoClient(srv.url) as c:
        assert c.model()["anchor"] == "observed_median"
        s = c.create_session()
        info = s.info()
        assert (info.center_mode, info.reanchors) == ("observed", 0)
        assert info.center == list(canonical_engine.frame.center)  # before the first frame

        s.push(cloud)
        info = s.info()
        np.testing.assert_allclose(info.center, np.median(cloud.astype(np.float64), axis=0), atol=1e-9)
        assert info.reanchors == 0 and s.mesh_with_info("ply", 16)[1].center == info.center

        s.push(moved)
        info = s.info()
        np.testing.assert_allclose(info.center, np.median(moved.astype(np.float64), axis=0), atol=1e-9)
        assert info.reanchors == 1
        _, mesh = s.mesh_with_info("ply", 16)
        assert mesh.center == info.center

        s.push(nudged)
        after = s.info()
        assert after.center == info.center and after.reanchors == 1

        # a rejected push (bad pose) changes nothing: frames, centre, re-anchors, distances
        d_before = s.query(q)
        bad = np.eye(4)
        bad[0, 0] = 2.0
        with pytest.raises(InvalidRequestError, match="rotation"):
            s.push(moved + np.float32([0.1, 0.0, 0.0]), sensor_pose=bad)
        with pytest.raises(InvalidRequestError, match="at least"):  # a valid pose, a bad cloud
            s.push(to_sensor(moved[:5], rigid()), sensor_pose=rigid())
        assert s.info() == after
        np.testing.assert_array_equal(s.query(q), d_before)

        # the server's distances are the engine's, in the stream's moving frame
        replica = canonical_engine.stream()
        for frame in (cloud, moved, nudged):
            replica.add_frame(frame)
        np.testing.assert_allclose(d_before, replica.field().sdf_world(q, replica.center), atol=1e-6)

        # a client's centre pins the domain
        with c.create_session(center=[0.0, 0.0, 0.1]) as pinned:
            pinned.push(cloud)
            pinned.push(moved)
            info = pinned.info()
            assert (info.center, info.center_mode, info.reanchors) == ([0.0, 0.0, 0.1], "fixed", 0)
        s.close()


def test_openapi_documents_poses_and_observation_headers(server):
    doc = httpx.get(f"{server.url}/openapi.json").json()
    paths = doc["paths"]
    names = set(OBS) | {"parco-domain-center"}
    for path, method in (
        ("/v1/sessions/{session_id}/mesh", "get"),
        ("/v1/reconstruct", "post"),
        ("/v1/sessions/{session_id}/sdf", "get"),
        ("/v1/sessions/{session_id}/sdf", "post"),
    ):
        headers = {h.lower() for h in paths[path][method]["responses"]["200"]["headers"]}
        assert names <= headers, path
    for path in ("/v1/sessions/{session_id}/frames", "/v1/reconstruct"):
        assert "sensor_pose" in [p["name"] for p in paths[path]["post"]["parameters"]], path
    frames = paths["/v1/sessions/{session_id}/frames"]["post"]["requestBody"]["content"]["application/json"]
    assert "sensor_pose" in frames["schema"]["properties"]
    schemas = doc["components"]["schemas"]
    assert "sensor_pose" in schemas["SessionCreate"]["properties"]
    assert "follows the observations" in schemas["SessionCreate"]["properties"]["center"]["description"]
    assert {"center_mode", "reanchors", "sensor_pose"} <= set(schemas["SessionInfo"]["properties"])
    assert {"center", "residual"} <= set(schemas["SdfGrid"]["properties"]) & set(
        schemas["SdfQuery"]["properties"]
    )
    assert {"anchor", "residual_alarm_mm"} <= set(schemas["ModelInfo"]["properties"])
