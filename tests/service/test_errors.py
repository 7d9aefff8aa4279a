"""The bad-input matrix: every rejected request answers a problem+json naming the problem, and leaves
the session exactly as it was (its info, its mesh and its distances)."""

from __future__ import annotations

import io
import json
import logging

import httpx
import numpy as np
import pytest

from parco.clients import InvalidRequestError, ParcoClient, ServerError, TooLargeError
from parco.service.engine import Engine, load_bundle

MAX_POINTS, MAX_BODY = 4000, 1 << 20


def npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def npy_header_only(shape: tuple[int, ...], dtype: str = "<f4") -> bytes:
    """The header of a .npy claiming ``shape`` with no data after it."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buf.getvalue()


CLOUD = np.random.default_rng(0).normal(0, 0.04, (300, 3)) + np.array([0.0, 0.0, 0.12])
J, NPY, RAW, PLY = "application/json", "application/x-npy", "application/octet-stream", "application/ply"
NAN = json.dumps({"points": CLOUD.tolist()}).replace(str(CLOUD[5, 1]), "NaN").encode()


def pose_text(t) -> str:
    """The sensor_pose query parameter of a 4x4 (16 comma-separated numbers, row-major)."""
    return ",".join(str(float(v)) for v in np.asarray(t, float).ravel())


EYE = np.eye(4)
SHEARED, MIRRORED, LAST_ROW, FAR = EYE.copy(), np.diag([1.0, 1.0, -1.0, 1.0]), EYE.copy(), EYE.copy()
SHEARED[0, 1] = 0.2
LAST_ROW[3, 0] = 0.5
FAR[:3, 3] = [5.0, 0.0, 0.0]  # a valid pose that moves the cloud out of the model domain

# (case, method, path under the session, content type, body, query, status, type slug, words in detail)
CASES = [
    (
        "malformed json",
        "POST",
        "frames",
        J,
        b'{"points": [[0, 0',
        {},
        400,
        "malformed-json",
        "not valid JSON",
    ),
    ("json not an object", "POST", "frames", J, b"[1, 2, 3]", {}, 422, "invalid-body", '"points" array'),
    (
        "json unknown field",
        "POST",
        "frames",
        J,
        json.dumps({"points": CLOUD.tolist(), "pts": 1}).encode(),
        {},
        422,
        "invalid-body",
        "unknown JSON field",
    ),
    (
        "json wrong shape",
        "POST",
        "frames",
        J,
        json.dumps({"points": CLOUD[:, :2].tolist()}).encode(),
        {},
        422,
        "invalid-shape",
        "shape (N, 3), got (300, 2)",
    ),
    (
        "json ragged",
        "POST",
        "frames",
        J,
        b'{"points": [[0, 0, 0.1], [0, 0]]}',
        {},
        422,
        "invalid-points",
        "[x, y, z] numbers",
    ),
    (
        "json strings",
        "POST",
        "frames",
        J,
        b'{"points": [["a", "b", "c"]]}',
        {},
        422,
        "invalid-points",
        "numbers",
    ),
    ("json NaN", "POST", "frames", J, NAN, {}, 422, "non-finite-points", "1 of 300 points have non-finite"),
    (
        "npy Inf",
        "POST",
        "frames",
        NPY,
        npy(np.where(np.arange(300)[:, None] == 7, np.inf, CLOUD)),
        {},
        422,
        "non-finite-points",
        "NaN or Inf",
    ),
    ("json empty", "POST", "frames", J, b'{"points": []}', {}, 422, "no-points", "no points"),
    ("raw empty", "POST", "frames", RAW, b"", {}, 422, "no-points", "no points"),
    (
        "json bad frame_idx",
        "POST",
        "frames",
        J,
        json.dumps({"points": CLOUD.tolist(), "frame_idx": -1}).encode(),
        {},
        422,
        "invalid-frame-idx",
        "non-negative integer",
    ),
    (
        "frame_idx disagree",
        "POST",
        "frames",
        J,
        json.dumps({"points": CLOUD.tolist(), "frame_idx": 9}).encode(),
        {"frame_idx": 8},
        422,
        "invalid-frame-idx",
        "9 in the body but 8 in the query",
    ),
    (
        "query frame_idx negative",
        "POST",
        "frames",
        NPY,
        npy(CLOUD),
        {"frame_idx": -3},
        422,
        "validation-error",
        "query parameter 'frame_idx'",
    ),
    (
        "stale frame_idx",
        "POST",
        "frames",
        NPY,
        npy(CLOUD),
        {"frame_idx": 0},
        409,
        "stale-frame",
        "older than the session's last frame 4",
    ),
    ("npy wrong shape", "POST", "frames", NPY, npy(CLOUD.reshape(-1)), {}, 422, "invalid-shape", "(900,)"),
    ("npy int dtype", "POST", "frames", NPY, npy(CLOUD.astype(np.int64)), {}, 422, "invalid-dtype", "int64"),
    ("npy garbage", "POST", "frames", NPY, b"not an npy file at all", {}, 400, "malformed-npy", ".npy"),
    ("npy truncated", "POST", "frames", NPY, npy(CLOUD)[:-100], {}, 400, "malformed-npy", "readable .npy"),
    ("raw not triples", "POST", "frames", RAW, b"\0" * 13, {}, 400, "malformed-raw", "12 bytes each"),
    ("ply garbage", "POST", "frames", PLY, b"ply\nformat nonsense\n", {}, 400, "malformed-ply", "PLY"),
    (
        "points outside the domain",
        "POST",
        "frames",
        NPY,
        npy(CLOUD + 5.0),
        {},
        422,
        "too-few-points",
        "inside the model domain",
    ),
    ("too few points", "POST", "frames", NPY, npy(CLOUD[:5]), {}, 422, "too-few-points", "at least"),
    (
        "too many points json",
        "POST",
        "frames",
        J,
        json.dumps({"points": np.tile(CLOUD, (14, 1)).tolist()}).encode(),
        {},
        413,
        "too-many-points",
        f"4200 points; at most {MAX_POINTS}",
    ),
    (
        "too many points npy header",
        "POST",
        "frames",
        NPY,
        npy_header_only((10**9, 3)),
        {},
        413,
        "too-many-points",
        "1000000000 points in the .npy header",
    ),
    (
        "too many points raw length",
        "POST",
        "frames",
        RAW,
        np.zeros((MAX_POINTS + 1, 3), "<f4").tobytes(),
        {},
        413,
        "too-many-points",
        f"holds {MAX_POINTS + 1} points",
    ),
    (
        "body too large",
        "POST",
        "frames",
        J,
        b" " * (MAX_BODY + 1),
        {},
        413,
        "body-too-large",
        f"at most {MAX_BODY} bytes",
    ),
    (
        "wrong content type",
        "POST",
        "frames",
        "text/csv",
        b"0,0,0\n",
        {},
        415,
        "unsupported-media-type",
        "Content-Type 'text/csv'",
    ),
    (
        "no content type",
        "POST",
        "frames",
        None,
        npy(CLOUD),
        {},
        415,
        "unsupported-media-type",
        "no Content-Type",
    ),
    (
        "mesh resolution low",
        "GET",
        "mesh",
        None,
        None,
        {"resolution": 8},
        422,
        "invalid-resolution",
        "resolution must be in [16, 64], got 8",
    ),
    (
        "mesh resolution high",
        "GET",
        "mesh",
        None,
        None,
        {"resolution": 1000},
        422,
        "invalid-resolution",
        "got 1000",
    ),
    (
        "mesh resolution text",
        "GET",
        "mesh",
        None,
        None,
        {"resolution": "big"},
        422,
        "validation-error",
        "query parameter 'resolution'",
    ),
    (
        "mesh format",
        "GET",
        "mesh",
        None,
        None,
        {"format": "stl"},
        422,
        "validation-error",
        "'glb', 'ply' or 'obj'",
    ),
    (
        "sdf resolution high",
        "GET",
        "sdf",
        None,
        None,
        {"resolution": 33},
        422,
        "invalid-resolution",
        "[16, 32], got 33",
    ),
    ("query malformed", "POST", "sdf", J, b"{", {}, 400, "malformed-json", "not valid JSON"),
    (
        "query too many",
        "POST",
        "sdf",
        RAW,
        np.zeros((20001, 3), "<f4").tobytes(),
        {},
        413,
        "too-many-query-points",
        "20001 query points",
    ),
    (
        "query NaN",
        "POST",
        "sdf",
        NPY,
        npy(np.array([[0.0, np.nan, 0.1]])),
        {},
        422,
        "non-finite-points",
        "query points have non-finite",
    ),
    (
        "query content type",
        "POST",
        "sdf",
        "image/png",
        b"\x89PNG",
        {},
        415,
        "unsupported-media-type",
        "image/png",
    ),
    (
        "pose wrong count",
        "POST",
        "frames",
        NPY,
        npy(CLOUD),
        {"sensor_pose": "1,0,0,0,0,1,0,0,0,0,1,0"},
        422,
        "invalid-sensor-pose",
        "16 comma-separated numbers (a row-major 4x4 world-from-sensor transform, meters), got 12",
    ),
    (
        "pose not numbers",
        "POST",
        "frames",
        RAW,
        CLOUD.astype("<f4").tobytes(),
        {"sensor_pose": pose_text(EYE).replace("0.0", "x", 1)},
        422,
        "invalid-sensor-pose",
        "'x' is not a number",
    ),
    (
        "pose NaN",
        "POST",
        "frames",
        NPY,
        npy(CLOUD),
        {"sensor_pose": pose_text(EYE).replace("1.0", "nan", 1)},
        422,
        "invalid-sensor-pose",
        "query parameter 'sensor_pose': sensor_pose contains non-finite values",
    ),
    (
        "pose not a rotation",
        "POST",
        "frames",
        NPY,
        npy(CLOUD),
        {"sensor_pose": pose_text(SHEARED)},
        422,
        "invalid-sensor-pose",
        "must be a rotation",
    ),
    (
        "pose a reflection",
        "POST",
        "frames",
        NPY,
        npy(CLOUD),
        {"sensor_pose": pose_text(MIRRORED)},
        422,
        "invalid-sensor-pose",
        "det +1",
    ),
    (
        "pose last row",
        "POST",
        "frames",
        NPY,
        npy(CLOUD),
        {"sensor_pose": pose_text(LAST_ROW)},
        422,
        "invalid-sensor-pose",
        "last row must be [0, 0, 0, 1], got [0.5, 0.0, 0.0, 1.0]",
    ),
    (
        "pose json 3x3",
        "POST",
        "frames",
        J,
        json.dumps({"points": CLOUD.tolist(), "sensor_pose": np.eye(3).tolist()}).encode(),
        {},
        422,
        "invalid-sensor-pose",
        "body field 'sensor_pose': sensor_pose must be a 4x4 matrix (16 numbers), got shape (3, 3)",
    ),
    (
        "pose json not a rotation",
        "POST",
        "frames",
        J,
        json.dumps({"points": CLOUD.tolist(), "sensor_pose": SHEARED.tolist()}).encode(),
        {},
        422,
        "invalid-sensor-pose",
        "body field 'sensor_pose'",
    ),
    (
        "pose body and query disagree",
        "POST",
        "frames",
        J,
        json.dumps({"points": CLOUD.tolist(), "sensor_pose": EYE.tolist()}).encode(),
        {"sensor_pose": pose_text(FAR)},
        422,
        "invalid-sensor-pose",
        "differs between the body and the query string",
    ),
    (
        "pose with a stale frame_idx",  # the pose is checked first, before any work
        "POST",
        "frames",
        NPY,
        npy(CLOUD),
        {"sensor_pose": pose_text(SHEARED), "frame_idx": 0},
        422,
        "invalid-sensor-pose",
        "must be a rotation",
    ),
    (
        "pose moves the cloud out of the domain",
        "POST",
        "frames",
        NPY,
        npy(CLOUD),
        {"sensor_pose": pose_text(FAR)},
        422,
        "too-few-points",
        "inside the model domain",
    ),
]


@pytest.fixture(scope="module")
def session(server):
    """A session with frames 0..4 (window 4), so a stale index exists."""
    with ParcoClient(server.url) as c:
        s = c.create_session()
        rng = np.random.default_rng(3)
        for f in range(5):
            s.push(CLOUD + rng.normal(0, 0.002, CLOUD.shape), frame_idx=f)
        yield s
        s.close()


def state(server, sid: str) -> tuple:
    with httpx.Client(base_url=server.url) as http:
        info = http.get(f"/v1/sessions/{sid}").json()
        mesh = http.get(f"/v1/sessions/{sid}/mesh", params={"resolution": 16, "format": "ply"}).content
        q = http.post(f"/v1/sessions/{sid}/sdf", json={"points": CLOUD[:50].tolist()}).json()["sdf"]
    return info, mesh, q


def check_problem(r: httpx.Response, status: int, slug: str, words: str) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json"
    p = r.json()
    assert p["type"] == f"urn:parco:problem:{slug}" and p["status"] == status and p["title"]
    assert words in p["detail"], p["detail"]
    assert p["instance"] == r.request.url.path and p["request_id"] == r.headers["x-request-id"]
    return p


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_named_and_changes_nothing(server, session, case):
    _, method, where, ctype, body, params, status, slug, words = case
    before = state(server, session.id)
    headers = {} if ctype is None else {"content-type": ctype}
    with httpx.Client(base_url=server.url, timeout=30) as http:
        r = http.request(
            method, f"/v1/sessions/{session.id}/{where}", content=body, params=params, headers=headers
        )
    p = check_problem(r, status, slug, words)
    if slug == "stale-frame":
        assert p["last_frame_idx"] == 4
    assert state(server, session.id) == before


def test_unknown_session_and_route(server):
    with httpx.Client(base_url=server.url) as http:
        for method, path in (("GET", ""), ("GET", "/mesh"), ("GET", "/sdf"), ("DELETE", "")):
            check_problem(
                http.request(method, f"/v1/sessions/nope{path}"), 404, "unknown-session", "no session"
            )
        r = http.post("/v1/sessions/nope/frames", content=npy(CLOUD), headers={"content-type": NPY})
        check_problem(r, 404, "unknown-session", "'nope'")
        check_problem(http.get("/v2/anything"), 404, "not-found", "no route GET /v2/anything")
        check_problem(http.put("/v1/sessions"), 405, "method-not-allowed", "PUT")


def test_session_create_validation(server):
    with httpx.Client(base_url=server.url) as http:
        check_problem(http.post("/v1/sessions", json={"window": 5}), 422, "invalid-window", "[1, 4]")
        check_problem(http.post("/v1/sessions", json={"window": 0}), 422, "validation-error", "'window'")
        check_problem(http.post("/v1/sessions", json={"center": [0, 0]}), 422, "validation-error", "'center'")
        check_problem(
            http.post("/v1/sessions", content=b'{"center": [0, NaN, 0]}', headers={"content-type": J}),
            422,
            "validation-error",
            "'center",
        )
        check_problem(http.post("/v1/sessions", json={"idle_ttl_s": 1e6}), 422, "invalid-idle-ttl", "at most")
        check_problem(
            http.post("/v1/sessions", json={"idle_ttl_s": -1}), 422, "validation-error", "idle_ttl_s"
        )
        check_problem(
            http.post("/v1/sessions", content=b"{", headers={"content-type": J}),
            400,
            "malformed-json",
            "not valid JSON",
        )
        r = http.post("/v1/sessions", json={"window": 2, "center": [0.1, 0, 0.1], "idle_ttl_s": 30})
        assert r.status_code == 201 and r.headers["location"] == f"/v1/sessions/{r.json()['id']}"
        assert (r.json()["window"], r.json()["center"], r.json()["idle_ttl_s"]) == (2, [0.1, 0, 0.1], 30)


def test_session_create_bounds_its_body_and_its_lifetime(server):
    """Issue 11, row 10: an idle TTL under 1 s (5e-324 made an already-expired session) is refused; the
    creation body is bounded, JSON, and an object, before anything is made."""
    with httpx.Client(base_url=server.url) as http:
        for ttl in (5e-324, 0.5, 0):
            check_problem(
                http.post("/v1/sessions", json={"idle_ttl_s": ttl}), 422, "validation-error", "idle_ttl_s"
            )
        check_problem(
            http.post("/v1/sessions", content=b'{"idle_ttl_s": 1e999}', headers={"content-type": J}),
            422,
            "validation-error",
            "idle_ttl_s",
        )
        check_problem(
            http.post("/v1/sessions", content=b" " * 70_000, headers={"content-type": J}),
            413,
            "body-too-large",
            "at most 65536 bytes",
        )
        check_problem(
            http.post("/v1/sessions", content=b"[" * 60_000, headers={"content-type": J}),
            400,
            "malformed-json",
            "recursion limit",
        )
        check_problem(
            http.post("/v1/sessions", content=b"window=2", headers={"content-type": "text/plain"}),
            415,
            "unsupported-media-type",
            "application/json",
        )
        check_problem(
            http.post("/v1/sessions", content=b"null", headers={"content-type": J}),
            422,
            "validation-error",
            "body",
        )
        r = http.post("/v1/sessions", json={"idle_ttl_s": 1})
        assert r.status_code == 201 and r.json()["idle_ttl_s"] == 1
        assert http.post("/v1/sessions", headers={"content-type": J}).status_code == 201  # no body: defaults


def test_method_not_allowed_lists_every_method_of_the_path(server):
    """Issue 11, row 10: 405 (OPTIONS included) names in Allow every method of the path, not one route's."""
    with httpx.Client(base_url=server.url) as http:
        sid = http.post("/v1/sessions").json()["id"]
        for method, path, allow in (
            ("OPTIONS", f"/v1/sessions/{sid}", "DELETE, GET"),
            ("PUT", f"/v1/sessions/{sid}", "DELETE, GET"),
            ("OPTIONS", f"/v1/sessions/{sid}/sdf", "GET, POST"),
            ("DELETE", f"/v1/sessions/{sid}/frames", "POST"),
            ("OPTIONS", "/v1/sessions", "GET, POST"),  # GET: the admin list
        ):
            r = http.request(method, path)
            check_problem(r, 405, "method-not-allowed", method)
            assert r.headers["allow"] == allow, (method, path)
        assert http.get(f"/v1/sessions/{sid}").json()["frames_seen"] == 0


def test_session_create_and_reconstruct_refuse_a_bad_sensor_pose(server):
    with httpx.Client(base_url=server.url) as http:
        check_problem(
            http.post("/v1/sessions", json={"sensor_pose": LAST_ROW.tolist()}),
            422,
            "invalid-sensor-pose",
            "body field 'sensor_pose': sensor_pose's last row must be [0, 0, 0, 1]",
        )
        check_problem(
            http.post("/v1/sessions", json={"sensor_pose": SHEARED.tolist()}),
            422,
            "invalid-sensor-pose",
            "must be a rotation",
        )
        check_problem(
            http.post("/v1/sessions", json={"sensor_pose": EYE[:3].tolist()}),
            422,
            "validation-error",
            "'sensor_pose'",
        )
        check_problem(
            http.post(
                "/v1/sessions",
                content=json.dumps({"sensor_pose": EYE.tolist()}).replace("1.0", "NaN", 1).encode(),
                headers={"content-type": J},
            ),
            422,
            "validation-error",
            "'sensor_pose",
        )
        check_problem(
            http.post("/v1/reconstruct", json=[CLOUD.tolist()], params={"sensor_pose": "1,2,3"}),
            422,
            "invalid-sensor-pose",
            "got 3",
        )
        check_problem(
            http.post("/v1/reconstruct", json={"clouds": [CLOUD.tolist()], "sensor_pose": MIRRORED.tolist()}),
            422,
            "invalid-sensor-pose",
            "body field 'sensor_pose'",
        )
        buf = io.BytesIO()
        np.savez(buf, CLOUD, sensor_pose=SHEARED)
        check_problem(
            http.post(
                "/v1/reconstruct", content=buf.getvalue(), headers={"content-type": "application/x-npz"}
            ),
            422,
            "invalid-sensor-pose",
            "must be a rotation",
        )


def test_mesh_and_sdf_of_a_session_without_frames_is_409(server):
    with httpx.Client(base_url=server.url) as http:
        sid = http.post("/v1/sessions").json()["id"]
        check_problem(http.get(f"/v1/sessions/{sid}/mesh"), 409, "no-frames", "push a frame")
        check_problem(http.get(f"/v1/sessions/{sid}/sdf"), 409, "no-frames", "no frames yet")
        check_problem(
            http.post(f"/v1/sessions/{sid}/sdf", json={"points": [[0, 0, 0.1]]}),
            409,
            "no-frames",
            "no frames",
        )


def test_reconstruct_bad_input(server):
    with httpx.Client(base_url=server.url) as http:
        check_problem(http.post("/v1/reconstruct", json=[]), 422, "invalid-window", "no clouds")
        check_problem(
            http.post(
                "/v1/reconstruct", content=b"PK\x03\x04junk", headers={"content-type": "application/x-npz"}
            ),
            400,
            "malformed-npz",
            ".npz",
        )
        check_problem(
            http.post("/v1/reconstruct", content=npy(CLOUD), headers={"content-type": NPY}),
            415,
            "unsupported-media-type",
            "application/x-npz",
        )
        check_problem(
            http.post("/v1/reconstruct", json={"clouds": [CLOUD.tolist()], "center": [0, 0]}),
            422,
            "invalid-center",
            "shape (3,)",
        )
        check_problem(
            http.post("/v1/reconstruct", json=[CLOUD[:, :2].tolist()]), 422, "invalid-shape", "(300, 2)"
        )


def test_client_raises_typed_errors_with_the_server_message(server, session):
    with ParcoClient(server.url) as c:
        with pytest.raises(TooLargeError) as e:  # the npy is over the body limit: refused from Content-Length
            c.session(session.id).push(np.zeros((100_000, 3)))
        assert e.value.status_code == 413 and "at most" in e.value.message and e.value.request_id
        with pytest.raises(InvalidRequestError) as e:
            c.session(session.id).mesh(resolution=4)
        assert e.value.status_code == 422 and "resolution must be in [16, 64]" in str(e.value)


class BrokenEngine(Engine):
    """Fails inside the encoder, as a bug would."""

    def encode_prepared(self, frame):
        raise RuntimeError("secret internal state")


def test_unexpected_errors_are_logged_and_answered_with_a_generic_500(live_server, service_bundle, caplog):
    engine = BrokenEngine(load_bundle(service_bundle))
    with (
        live_server(engine=engine) as srv,
        ParcoClient(srv.url, max_retries=0) as c,
        caplog.at_level(logging.ERROR),
    ):
        s = c.create_session()
        before = s.info()
        with pytest.raises(ServerError) as e:
            s.push(CLOUD)
        assert e.value.status_code == 500 and "secret" not in e.value.message
        assert e.value.request_id and e.value.request_id in e.value.message
        assert (
            e.value.problem["type"] == "about:blank" and e.value.problem["title"] == "Internal Server Error"
        )
        assert s.info() == before
    assert any("secret internal state" in (r.exc_text or "") for r in caplog.records)
    engine.close()
