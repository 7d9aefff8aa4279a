"""``make loadtest`` against a live service: it counts every request and refuses anything but loopback."""

import pytest

from parco.bench.loadtest import LoadConfig, format_report, run_load


def test_loadtest_counts_every_request_and_reports_percentiles(server):
    cfg = LoadConfig(sessions=2, fps=4, duration_s=2.0, mesh_every=3, resolution=32, max_requests=200)
    r = run_load(server.url, cfg)
    assert r["status"].get("create 201") == 2 and not r["errors"]
    pushes = r["status"]["push 200"]
    assert pushes == r["push"]["n"] >= 4
    assert r["mesh"]["n"] == r["status"].get("mesh 200", 0) >= 1
    assert r["requests"] == sum(r["status"].values())
    assert r["push"]["p50_ms"] <= r["push"]["p95_ms"] <= r["push"]["p99_ms"] <= r["push"]["max_ms"]
    assert r["closed_by_client"] == {}  # no client gave up: the server dropped nothing unstarted
    assert "push" in format_report(r) and "closed by the client" in format_report(r)


def test_loadtest_counts_the_servers_499s_per_route_template():
    """The report's ``closed_by_client`` reads the server's own 499 counter, whose route labels are
    templates with braces (a pattern that stopped at the first brace counted none)."""
    from parco.bench.loadtest import count_499
    from parco.service.metrics import Metrics

    m = Metrics()
    mesh = "/v1/sessions/{session_id}/mesh"
    m.requests.inc(2, route=mesh, method="GET", status="499")
    m.requests.inc(route="/v1/reconstruct", method="POST", status="499")
    m.requests.inc(5, route=mesh, method="GET", status="200")
    assert count_499(m.render()) == {mesh: 2, "/v1/reconstruct": 1}


def test_loadtest_refuses_a_remote_service():
    with pytest.raises(ValueError, match="only runs against loopback"):
        run_load("http://example.com:8000", LoadConfig(duration_s=0.1))


def test_loadtest_beside_hostile_clients_reports_both_phases(server):
    from parco.bench.loadtest import run_attacked

    cfg = LoadConfig(sessions=1, fps=4, duration_s=2.0, mesh_every=0, resolution=32, max_requests=100)
    r = run_attacked(server.url, cfg, attackers=5)
    assert r["idle"]["push"]["n"] >= 4 and r["attacked"]["push"]["n"] >= 4
    assert not r["idle"]["errors"] and not r["attacked"]["errors"]  # the honest client is never refused
    kinds = {"slow upload", "lying length", "deep json", "npz bomb", "length+chunked"}
    assert set(r["hostile_requests"]) == kinds
    assert r["p95_ratio"]["push"] > 0
