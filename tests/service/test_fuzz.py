"""A bounded schemathesis run against the app in-process (issue 11, item 2): every operation of
``/openapi.json``, its examples, its coverage cases (boundaries, unexpected methods, missing
parameters) and fuzzed cases, positive and negative, must answer no 5xx and conform to the schema
(status code documented, content type, response schema and headers, Allow on 405 / OPTIONS, schema-
invalid input refused).

So that the success paths are fuzzed too, the binary body formats draw *valid* clouds most of the time
(random rigid motions of points on a band-like torus near the domain centre: ring radius 7.5 cm, tube
2.5 cm, 16..max_points points), positive JSON bodies are often replaced by valid ones, and a session id
usually names a real session, freshly created with a few frames. Derandomized, with a fixed seed and a
bounded number of examples, so CI sees the same run every time.
"""

from __future__ import annotations

import io
import os

import hypothesis
import numpy as np
import pytest
import schemathesis
from hypothesis import strategies as st
from schemathesis.engine import events
from schemathesis.python import asgi
from scipy.spatial.transform import Rotation

from parco.service.app import create_app
from parco.service.bodies import JSON, NPY, NPZ, PLY, RAW
from tests.service.conftest import FakeClock, test_settings

MAX_POINTS = 1000
CENTER = np.array([0.0, 0.0, 0.12])
"""The test model's domain centre (world meters)."""
CHECKS = (
    "not_a_server_error",
    "status_code_conformance",
    "content_type_conformance",
    "response_schema_conformance",
    "response_headers_conformance",
    "negative_data_rejection",
    "unsupported_method",
    "allow_header_conformance",
)
EXAMPLES = int(os.environ.get("PARCO_FUZZ_EXAMPLES", "12"))
"""Fuzzed cases per operation and mode (the coverage phase adds its own, a few dozen per operation);
``make fuzz`` runs a longer campaign with ``PARCO_FUZZ_EXAMPLES`` and ``PARCO_FUZZ_SEED``."""
SEED = int(os.environ.get("PARCO_FUZZ_SEED", "11"))
STREAMING = ["/v1/sessions/{session_id}/events"]
"""Operations left out of the run: endless streams (every other operation is fuzzed)."""
NEGATIVE_STATUSES = [400, 401, 403, 404, 405, 406, 409, 410, 413, 415, 422, 428, 429, "5xx"]
"""Statuses that count as rejecting a schema-violating request (a 5xx still fails not_a_server_error)."""


def torus(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) world meters on a torus (a rubber band: ring 7.5 cm, tube 2.5 cm) under a random rigid
    motion, within 2 cm of the domain centre."""
    theta, phi = rng.uniform(0, 2 * np.pi, (2, n))
    r = 0.075 + 0.025 * np.cos(phi)
    local = np.column_stack([r * np.cos(theta), r * np.sin(theta), 0.025 * np.sin(phi)])
    return Rotation.random(random_state=rng).apply(local) + CENTER + rng.uniform(-0.02, 0.02, 3)


@st.composite
def band(draw, lo: int = 16, hi: int = MAX_POINTS) -> np.ndarray:
    """A ``torus`` cloud of ``lo``..``hi`` points."""
    n = draw(st.integers(lo, hi))
    return torus(np.random.default_rng(draw(st.integers(0, 2**32 - 1))), n)


def npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def ply(a: np.ndarray) -> bytes:
    rows = "\n".join(" ".join(f"{v:.6f}" for v in p) for p in a)
    header = f"ply\nformat ascii 1.0\nelement vertex {len(a)}\nproperty float x\nproperty float y\n"
    return (header + f"property float z\nend_header\n{rows}\n").encode()


def npz(clouds: list[np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, *clouds)
    return buf.getvalue()


def mostly(valid: st.SearchStrategy[bytes]) -> st.SearchStrategy[bytes]:
    """Valid bodies four times in five, arbitrary bytes otherwise."""
    return st.one_of(valid, valid, valid, valid, st.binary(max_size=256))


def register_media_types(window: int) -> None:
    schemathesis.openapi.media_type(
        NPY,
        mostly(
            st.builds(lambda a, f32: npy(a.astype(np.float32 if f32 else np.float64)), band(), st.booleans())
        ),
    )
    schemathesis.openapi.media_type(RAW, mostly(band().map(lambda a: a.astype("<f4").tobytes())))
    schemathesis.openapi.media_type(PLY[0], mostly(band(hi=200).map(ply)), aliases=PLY[1:])
    schemathesis.openapi.media_type(NPZ, mostly(st.lists(band(hi=300), min_size=1, max_size=window).map(npz)))


def valid_json(path: str, window: int) -> st.SearchStrategy | None:
    """A valid JSON body of the operation at ``path`` (None: the schema's own are fine)."""
    points = band().map(lambda a: a.tolist())
    if path.endswith("/frames"):
        return st.fixed_dictionaries({"points": points}, optional={"frame_idx": st.integers(0, 50)})
    if path.endswith("/sdf"):
        query = st.lists(st.tuples(*[st.floats(-0.25, 0.25)] * 3).map(list), min_size=1, max_size=64)
        return st.fixed_dictionaries({"points": query.map(lambda q: (np.asarray(q) + CENTER).tolist())})
    if path == "/v1/reconstruct":
        clouds = st.lists(band(hi=300).map(lambda a: a.tolist()), min_size=1, max_size=window)
        return st.one_of(clouds, st.fixed_dictionaries({"clouds": clouds}))
    if path == "/v1/sessions":
        return st.fixed_dictionaries(
            {}, optional={"window": st.integers(1, window), "idle_ttl_s": st.just(60.0)}
        )
    return None


@pytest.fixture(scope="module")
def fuzz_schema(service_bundle, service_engine):
    """The app on small limits, loaded by schemathesis in-process, with hooks for valid inputs."""
    settings = test_settings(
        service_bundle,
        max_points=MAX_POINTS,
        max_resolution=24,
        default_resolution=16,
        max_sdf_resolution=20,
        max_body_bytes=256 * 1024,
        max_sessions=256,
    )
    app = create_app(settings, engine=service_engine, clock=FakeClock())
    window = service_engine.window
    register_media_types(window)
    config = schemathesis.Config.from_dict(
        {
            "seed": SEED,
            "generation": {
                "mode": "all",
                "max-examples": EXAMPLES,
                "deterministic": True,
                "database": "none",
            },
            "phases": {"stateful": {"enabled": False}},
            "checks": {
                "enabled": False,
                **{name: {"enabled": True} for name in CHECKS},
                # rejections of invalid data: schemathesis' list plus 410 (the session ended: said before
                # its parameters are looked at) and 413 (more points than the limit the schema states)
                "negative_data_rejection": {"enabled": True, "expected-statuses": NEGATIVE_STATUSES},
            },
        }
    )
    schema = schemathesis.openapi.from_asgi("/openapi.json", app, config=config)
    # The session event stream (text/event-stream) is endless while its session lives, and the in-process
    # client reads whole responses: it is tested on a live server instead (tests/service/test_viewer.py).
    schema = schema.exclude(path=STREAMING)
    client = asgi.get_client(app)

    def fresh_session(frames: int, seed: int) -> str:
        """A new session holding ``frames`` frames (0 ..), made through the app itself."""
        sid = client.post("/v1/sessions").json()["id"]
        rng = np.random.default_rng(seed)
        for f in range(frames):
            r = client.post(
                f"/v1/sessions/{sid}/frames",
                data=npy(torus(rng, 300)),
                params={"frame_idx": f},
                headers={"content-type": NPY},
            )
            assert r.status_code == 200, r.text
        return sid

    @schema.hook
    def flatmap_case(context, case):
        if case.meta is not None and case.meta.generation.mode.is_negative:
            return st.just(case)
        valid = valid_json(case.operation.path, window) if case.media_type == JSON else None
        sessions = st.builds(fresh_session, st.integers(0, window), st.integers(0, 1000))
        real = "session_id" in case.path_parameters

        @st.composite
        def adjusted(draw):
            if valid is not None and draw(st.integers(0, 2)):  # two in three: a valid body
                case.body = draw(valid)
            if real and draw(st.integers(0, 4)):  # four in five: a live session with 0..T frames
                case.path_parameters = {**case.path_parameters, "session_id": draw(sessions)}
            return case

        return adjusted()

    return schema


def test_openapi_conformance_under_fuzzing(fuzz_schema):
    """Every check passes on every case, and every operation succeeded (2xx) at least once."""
    failures, errors, ok, statuses, requests = [], [], set(), {}, 0
    for event in schemathesis.engine.from_schema(fuzz_schema).execute():
        if isinstance(event, events.NonFatalError | events.FatalError):
            errors.append(
                f"{getattr(event, 'label', '')}: {getattr(event, 'value', None) or event.exception!r}"
            )
        if not isinstance(event, events.ScenarioFinished):
            continue
        rec = event.recorder
        for case_id, checks in rec.checks.items():
            reply = getattr(rec.interactions.get(case_id), "response", None)
            for check in checks:
                if check.failure_info is not None:
                    failures.append(
                        f"{rec.label} [{check.name}] -> {getattr(reply, 'status_code', None)} "
                        f"{check.failure_info.failure.title}: "
                        f"{check.failure_info.failure.message[:300]}\n  {check.failure_info.code_sample}"
                    )
        for interaction in rec.interactions.values():
            if interaction.response is not None:
                requests += 1
                code = interaction.response.status_code
                statuses.setdefault(rec.label, set()).add(code)
                if 200 <= code < 300:
                    ok.add(rec.label)
    codes = sorted({c for s in statuses.values() for c in s})
    print(f"schemathesis: {requests} requests over {len(statuses)} operations, statuses {codes}")
    assert not errors, "\n".join(errors)
    assert not failures, f"{len(failures)} failures:\n" + "\n".join(sorted(set(failures))[:30])
    labels = {op.ok().label for op in fuzz_schema.get_all_operations()}
    assert ok == labels, f"never succeeded: {sorted(labels - ok)}; statuses {statuses}"


def test_the_fuzzed_bodies_are_valid_clouds(service_engine):
    """The valid-cloud strategy gives clouds the engine accepts (else the success paths go unfuzzed)."""

    @hypothesis.given(band())
    @hypothesis.settings(derandomize=True, max_examples=20, deadline=None, database=None)
    def accepted(points):
        assert service_engine.prepare(points).n_inside == len(points)  # every point inside the domain

    accepted()
