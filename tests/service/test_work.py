"""One way through the routes: one timing record per request (``Server-Timing`` and the stage metrics
read the same stages), and each cloud validated once, by the engine."""

from __future__ import annotations

import re

import httpx
import numpy as np

from parco.clients import ParcoClient
from parco.service.engine import Engine, Timings


def test_timings_record_stages_once_and_in_order():
    seen = []
    t = Timings(lambda name, s: seen.append(name))
    with t.stage("parse", in_header=False):
        pass
    with t.stage("mesh"):
        pass
    try:
        with t.stage("serialize"):
            raise ValueError("a failed stage is not a measurement")
    except ValueError:
        pass
    t.add("mesh", 0.5)
    assert list(t) == ["parse", "mesh", "total"] and seen == ["parse", "mesh", "mesh"]
    assert t["mesh"] >= 0.5 and t["total"] >= 0  # total: wall time from creation to the last stage
    assert re.fullmatch(r"mesh;dur=\d+\.\d", t.header())  # no transport stage, no total


def stage_counts(url: str) -> dict[str, int]:
    text = httpx.get(f"{url}/metrics").text
    return {m[0]: int(m[1]) for m in re.findall(r'parco_stage_seconds_count\{stage="(\w+)"\} (\d+)', text)}


def header_stages(r: httpx.Response) -> list[str]:
    return [part.split(";")[0].strip() for part in r.headers["server-timing"].split(",")]


def test_one_record_feeds_server_timing_and_the_stage_metrics(server, band_clouds):
    with ParcoClient(server.url) as c, c.create_session() as s, httpx.Client(base_url=server.url) as http:
        before = stage_counts(server.url)
        s.push(band_clouds[0])
        after_push = stage_counts(server.url)
        for stage in ("parse", "encode"):
            assert after_push.get(stage, 0) == before.get(stage, 0) + 1, stage

        r = http.get(f"/v1/sessions/{s.id}/mesh", params={"resolution": 16})
        assert r.status_code == 200
        stages = header_stages(r)
        assert stages == ["aggregate", "mesh", "serialize", "topology"]
        after_mesh = stage_counts(server.url)
        for stage in stages:  # each stage of the header observed once by the metrics
            assert after_mesh[stage] == after_push.get(stage, 0) + 1, stage

        r = http.post("/v1/reconstruct", json=[band_clouds[0].tolist()], params={"resolution": 16})
        assert r.status_code == 200
        stages = header_stages(r)
        assert stages == [
            "encode",
            "aggregate",
            "modulate",
            "refine",
            "guard",
            "mesh",
            "serialize",
            "topology",
        ]
        after = stage_counts(server.url)
        for stage in [*stages, "parse"]:  # parse: in the metrics, not in the header
            assert after[stage] == after_mesh.get(stage, 0) + 1, stage


def test_each_cloud_is_validated_once(server, band_clouds, monkeypatch):
    calls = []
    original = Engine.validate_points
    monkeypatch.setattr(
        Engine, "validate_points", lambda self, *a, **k: calls.append(1) or original(self, *a, **k)
    )
    with ParcoClient(server.url) as c, c.create_session() as s:
        s.push(band_clouds[0])
        assert len(calls) == 1
        s.query(band_clouds[0][:10])
        assert len(calls) == 2
    q = np.full((3, 3), np.nan)
    with httpx.Client(base_url=server.url) as http:
        sid = http.post("/v1/sessions").json()["id"]
        http.post(f"/v1/sessions/{sid}/frames", json={"points": band_clouds[0].tolist()})
        r = http.post(
            f"/v1/sessions/{sid}/sdf",
            content=q.astype("<f4").tobytes(),
            headers={"content-type": "application/octet-stream"},
        )
        assert r.status_code == 422 and "3 of 3 query points have non-finite" in r.json()["detail"]


def test_work_whose_client_has_gone_is_not_started(live_server, band_clouds, monkeypatch):
    """A mesh that waits behind its session's running mesh, and whose client gives up and closes the
    connection, is dropped before it starts: it costs no worker time and does not delay the session's
    next request; the access log and the metrics count it as 499."""
    import threading

    from parco.service.session import Session

    release, started = threading.Event(), []
    original = Session.mesh

    def mesh(self, *args, **kwargs):
        started.append(threading.current_thread().name)
        if len(started) == 1:
            assert release.wait(30)  # the first mesh holds the session until the test lets it go
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Session, "mesh", mesh)
    with live_server() as srv, httpx.Client(base_url=srv.url) as http:
        sid = http.post("/v1/sessions").json()["id"]
        assert http.post(f"/v1/sessions/{sid}/frames", json={"points": band_clouds[0].tolist()}).is_success
        first: dict[str, int] = {}
        holder = threading.Thread(
            target=lambda: first.update(
                status=httpx.get(f"{srv.url}/v1/sessions/{sid}/mesh?resolution=16", timeout=60).status_code
            )
        )
        holder.start()
        while not started:  # the first mesh is on its worker, holding the session
            threading.Event().wait(0.01)
        try:
            httpx.get(f"{srv.url}/v1/sessions/{sid}/mesh?resolution=16", timeout=0.5)
            raise AssertionError("the second mesh should have waited past the client's timeout")
        except httpx.ReadTimeout:
            pass  # the client closed its connection while its mesh waited for the session
        threading.Event().wait(0.5)  # a few polls: the server notices the closed connection
        release.set()
        holder.join(30)
        assert first == {"status": 200}
        r = http.get(f"/v1/sessions/{sid}/mesh", params={"resolution": 16})
        assert r.status_code == 200
        assert len(started) == 2  # the first and the last: the abandoned one never ran
        metrics = http.get("/metrics").text
        assert re.search(r'parco_requests_total\{method="GET",route="[^"]*mesh",status="499"\} 1', metrics)
