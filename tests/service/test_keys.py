"""API keys and session ownership (issue 11, item 3 and row 14): several keys from a keys file (or an
environment list), each session owned by the key that created it; to another client key it is 404 on
every route, exactly as an unknown id, and stays as it was; admin keys use and list every session,
client keys get 403 on the list; a missing or wrong key is 401; on two replicas sharing Redis the other
replica enforces the owner; the access log at info names route templates, never session ids (uvicorn's
own is off); a bad keys file stops the start, naming its line; ``parco keygen`` makes working entries.
"""

from __future__ import annotations

import argparse
import contextlib
import hmac
import json
import logging
import time
import uuid

import httpx
import numpy as np
import pytest

from parco.clients import AuthenticationError, NotFoundError, ParcoClient, PermissionDeniedError
from parco.clients.client import npy_bytes
from parco.service import keys as keys_module
from parco.service.app import create_app
from parco.service.cli import add_parser
from parco.service.engine import Engine, EngineConfig
from parco.service.keys import DEFAULT_NAME, KeyFileError, KeyRing, entry, new_key
from parco.service.server import uvicorn_options
from parco.service.settings import Settings
from tests.service.conftest import FakeClock, LiveServer, test_settings

NPY = "application/x-npy"
KEYS = {"alice": "client", "bob": "client", "ops": "admin"}


@pytest.fixture
def keys_file(tmp_path):
    """A keys file of two client keys and an admin key (with a comment and a blank line); -> (path,
    name -> plaintext key)."""
    plain = {name: new_key() for name in KEYS}
    lines = ["# ParCo-SDF API keys: name role digest", ""]
    lines += [f"{entry(name, role, plain[name])}   # {role}" for name, role in KEYS.items()]
    path = tmp_path / "keys.txt"
    path.write_text("\n".join(lines) + "\n")
    return path, plain


def auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def without_request_id(r: httpx.Response, sid: str) -> str:
    """A 404's body with its id written as ``SID`` and no request id: what must not tell sessions apart."""
    doc = r.json()
    doc.pop("request_id")
    return json.dumps(doc, sort_keys=True).replace(sid, "SID")


def session_routes(cloud: np.ndarray, q: np.ndarray) -> list[tuple[str, str, dict]]:
    """(method, path under the session, request arguments) of every route on a session."""
    return [
        ("GET", "", {}),
        ("POST", "/frames", {"json": {"points": cloud.tolist(), "frame_idx": 7}}),
        ("POST", "/frames", {"content": npy_bytes(cloud), "headers": {"Content-Type": NPY}}),
        ("GET", "/mesh", {"params": {"resolution": 16}}),
        ("GET", "/sdf", {"params": {"resolution": 16}}),
        ("POST", "/sdf", {"json": {"points": q.tolist()}}),
        ("DELETE", "", {}),
    ]


def assert_hidden(http: httpx.Client, key: str, sid: str, routes: list) -> None:
    """Every route answers ``key`` for ``sid`` exactly as for an id never known."""
    unknown = uuid.uuid4().hex
    for method, tail, kwargs in routes:
        kwargs = {**kwargs, "headers": {**kwargs.get("headers", {}), **auth(key)}}
        theirs = http.request(method, f"/v1/sessions/{sid}{tail}", **kwargs)
        never = http.request(method, f"/v1/sessions/{unknown}{tail}", **kwargs)
        assert theirs.status_code == never.status_code == 404, (method, tail, theirs.text)
        assert theirs.headers["content-type"] == never.headers["content-type"]
        assert without_request_id(theirs, sid) == without_request_id(never, unknown), (method, tail)


def test_another_client_key_gets_404_on_every_route_and_changes_nothing(live_server, keys_file, band_clouds):
    path, plain = keys_file
    q = band_clouds[0][:20]
    with (
        live_server(api_keys_file=path) as srv,
        ParcoClient(srv.url, api_key=plain["alice"]) as alice,
        httpx.Client(base_url=srv.url, timeout=60) as http,
    ):
        mine = alice.create_session()
        for f in range(2):
            mine.push(band_clouds[f], frame_idx=f)
        before = mine.info()
        srv.clock.advance(5)  # anything B's requests counted as activity would move last_used_at
        assert_hidden(http, plain["bob"], mine.id, session_routes(band_clouds[2], q))
        assert mine.info() == before  # neither a push nor the delete changed anything
        assert mine.push(band_clouds[2], frame_idx=2).frames_seen == 3  # index 7 was never taken
        assert srv.service.store.get(mine.id).owner == "alice"

        # an ended session is 404 to another key too (not 410: that would say it existed)
        ended = alice.create_session()
        ended.close()
        r = http.get(f"/v1/sessions/{ended.id}", headers=auth(plain["alice"]))
        assert r.status_code == 410 and r.json()["reason"] == "deleted"
        assert_hidden(http, plain["bob"], ended.id, [("GET", "", {}), ("DELETE", "", {})])

        # and the other way round: Bob's sessions are his
        with ParcoClient(srv.url, api_key=plain["bob"]) as bob:
            theirs = bob.create_session()
            assert theirs.info().frames_held == 0
            with pytest.raises(NotFoundError):
                alice.session(theirs.id).info()


def test_admin_key_uses_and_lists_every_session_and_client_keys_may_not_list(
    live_server, keys_file, band_clouds
):
    path, plain = keys_file
    with (
        live_server(api_keys_file=path) as srv,
        ParcoClient(srv.url, api_key=plain["alice"]) as alice,
        ParcoClient(srv.url, api_key=plain["bob"]) as bob,
        ParcoClient(srv.url, api_key=plain["ops"]) as ops,
    ):
        a = alice.create_session()
        a.push(band_clouds[0], frame_idx=0)
        srv.clock.advance(1)
        b = bob.create_session()
        own = ops.create_session()

        seen = ops.session(a.id)
        assert seen.info() == a.info()
        assert seen.mesh("ply", 16).startswith(b"ply")
        listed = ops.sessions()
        assert [s.id for s in listed] == [a.id, own.id, b.id]  # most recently used first (the mesh)
        by_id = {s.id: s for s in listed}
        assert (by_id[a.id].owner, by_id[b.id].owner, by_id[own.id].owner) == ("alice", "bob", "ops")
        assert by_id[a.id].frames_seen == 1 and by_id[b.id].frames_seen == 0
        info = a.info()
        assert (by_id[a.id].last_used_at, by_id[a.id].expires_at) == (info.last_used_at, info.expires_at)
        r = httpx.get(f"{srv.url}/v1/sessions", headers=auth(plain["ops"]))
        assert r.json()["max_sessions"] == srv.service.settings.max_sessions

        for client in (alice, bob):
            with pytest.raises(PermissionDeniedError) as e:
                client.sessions()
            assert e.value.status_code == 403 and "admin key" in e.value.message
        with pytest.raises(NotFoundError):  # an admin's session is not a client's either
            alice.session(own.id).info()

        ops.session(b.id).close()  # an admin may end any session
        assert [s.id for s in ops.sessions()] == [a.id, own.id]


def test_a_missing_or_wrong_key_is_401_and_probes_stay_open(live_server, keys_file):
    path, plain = keys_file
    with live_server(api_keys_file=path) as srv, httpx.Client(base_url=srv.url, timeout=30) as http:
        sid = http.post("/v1/sessions", headers=auth(plain["alice"])).json()["id"]
        for headers in ({}, auth("wrong"), auth(plain["alice"][:-1]), {"Authorization": plain["alice"]}):
            for method, path_ in [
                ("GET", "/v1/sessions"),
                ("POST", "/v1/sessions"),
                ("GET", f"/v1/sessions/{sid}"),
                ("DELETE", f"/v1/sessions/{sid}"),
                ("GET", "/v1/model"),
            ]:
                r = http.request(method, path_, headers=headers)
                assert r.status_code == 401, (method, path_, headers)
                assert r.headers["www-authenticate"] == "Bearer" and "Bearer" in r.json()["detail"]
        assert http.get(f"/v1/sessions/{sid}", headers=auth(plain["alice"])).status_code == 200
        for probe in ("/healthz", "/readyz", "/metrics"):
            assert http.get(probe).status_code == 200
        with ParcoClient(srv.url, api_key="wrong") as c, pytest.raises(AuthenticationError):
            c.create_session()


def test_the_single_api_key_is_an_admin_key_named_default(live_server, keys_file):
    path, plain = keys_file
    with live_server(api_key="s3cret", api_keys_file=path) as srv:
        with (
            ParcoClient(srv.url, api_key="s3cret") as admin,
            ParcoClient(srv.url, api_key=plain["bob"]) as bob,
        ):
            mine = admin.create_session()
            theirs = bob.create_session()
            assert {s.id: s.owner for s in admin.sessions()} == {mine.id: DEFAULT_NAME, theirs.id: "bob"}
            assert admin.session(theirs.id).info().id == theirs.id
            with pytest.raises(NotFoundError):
                bob.session(mine.id).info()


def test_without_keys_the_service_is_open_and_sessions_have_no_owner(live_server):
    with live_server() as srv, ParcoClient(srv.url, api_key="anything") as c:
        s = c.create_session()
        assert [(x.id, x.owner) for x in c.sessions()] == [(s.id, None)]
        with ParcoClient(srv.url) as other:
            assert other.session(s.id).info().id == s.id


@pytest.fixture
def engines(service_bundle):
    engines = [Engine.load(service_bundle, EngineConfig(workers=1, encoder_threads=1)) for _ in range(2)]
    yield engines
    for e in engines:
        e.close()


def test_the_other_redis_replica_enforces_the_owner(redis_settings, engines, keys_file, band_clouds):
    from tests.service.test_store_redis import keys_of

    path, plain = keys_file
    settings = redis_settings(api_keys_file=path)
    q = band_clouds[0][:20]
    with contextlib.ExitStack() as stack:
        a, b = (
            stack.enter_context(LiveServer(create_app(settings, engine=e, clock=time.time))) for e in engines
        )
        alice_a = stack.enter_context(ParcoClient(a.url, api_key=plain["alice"]))
        alice_b = stack.enter_context(ParcoClient(b.url, api_key=plain["alice"]))
        ops_b = stack.enter_context(ParcoClient(b.url, api_key=plain["ops"]))
        http_b = stack.enter_context(httpx.Client(base_url=b.url, timeout=60))

        mine = alice_a.create_session()
        for f in range(2):
            mine.push(band_clouds[f], frame_idx=f)
        stored = keys_of(settings.redis_url.get_secret_value())
        assert_hidden(http_b, plain["bob"], mine.id, session_routes(band_clouds[2], q))
        assert keys_of(settings.redis_url.get_secret_value()) == stored  # not a byte changed
        assert alice_b.session(mine.id).info().frames_seen == 2  # its owner, on the other replica
        assert ops_b.session(mine.id).info().frames_seen == 2  # and an admin
        assert [(s.id, s.owner, s.frames_seen) for s in ops_b.sessions()] == [(mine.id, "alice", 2)]
        with pytest.raises(PermissionDeniedError):
            alice_b.sessions()

        alice_b.session(mine.id).close()  # ended on B: 410 to its owner on A, still 404 to another key
        r = httpx.get(f"{a.url}/v1/sessions/{mine.id}", headers=auth(plain["alice"]))
        assert r.status_code == 410 and r.json()["reason"] == "deleted"
        with httpx.Client(base_url=a.url, timeout=60) as http_a:
            assert_hidden(http_a, plain["bob"], mine.id, [("GET", "", {}), ("DELETE", "", {})])

    # an evicted session keeps its owner in its ending too
    small = redis_settings(api_keys_file=path, max_sessions=1)
    with LiveServer(create_app(small, engine=engines[0], clock=time.time)) as c:
        with ParcoClient(c.url, api_key=plain["alice"]) as alice_c:
            first = alice_c.create_session()
            alice_c.create_session()
        r = httpx.get(f"{c.url}/v1/sessions/{first.id}", headers=auth(plain["alice"]))
        assert r.status_code == 410 and r.json()["reason"] == "evicted"
        with httpx.Client(base_url=c.url, timeout=60) as http_c:
            assert_hidden(http_c, plain["bob"], first.id, [("GET", "", {}), ("DELETE", "", {})])


class ServedLikeParcoServe(LiveServer):
    """uvicorn with ``parco serve``'s options (its protocol and ``access_log``), logging at info."""

    def __init__(self, app, settings):
        options = {k: v for k, v in uvicorn_options(settings).items() if k not in ("host", "port")}
        super().__init__(app, **{**options, "log_level": "info"})


def access_lines(records: list[logging.LogRecord]) -> list[str]:
    return [r.getMessage() for r in records if r.name == "parco.service.access" and r.levelno == logging.INFO]


def wait_for(condition, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


class Records(logging.Handler):
    def __init__(self):
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


def test_the_access_log_at_info_has_no_session_id(
    service_bundle, service_engine, keys_file, band_clouds, caplog
):
    path, plain = keys_file
    settings = test_settings(service_bundle, api_keys_file=path)
    uvicorn_access = Records()
    with ServedLikeParcoServe(
        create_app(settings, engine=service_engine, clock=FakeClock()), settings
    ) as srv:
        # a handler on uvicorn's access logger would turn its access log back on, were it not off for good
        logging.getLogger("uvicorn.access").addHandler(uvicorn_access)
        try:
            with caplog.at_level(logging.INFO), ParcoClient(srv.url, api_key=plain["alice"]) as c:
                s = c.create_session()
                s.push(band_clouds[0], frame_idx=0)
                s.mesh("ply", 16)
                httpx.get(f"{srv.url}/v1/sessions/{s.id}/nothing-here", headers=auth(plain["alice"]))
                httpx.get(f"{srv.url}/v1/sessions/{s.id}", headers=auth(plain["bob"]))
                s.close()
                wait_for(lambda: len(access_lines(caplog.records)) >= 6)  # written once each answer is out
            client_side = ("httpx", "httpcore")  # the test's own HTTP client logs its URLs
            info = [r for r in caplog.records if r.levelno >= logging.INFO and r.name not in client_side]
            with caplog.at_level(logging.DEBUG, logger="parco.service.access"):
                caplog.clear()
                httpx.get(f"{srv.url}/v1/sessions/{s.id}", headers=auth(plain["alice"]))
                wait_for(lambda: any(r.levelno == logging.DEBUG for r in caplog.records))
                debug = [r.getMessage() for r in caplog.records if r.levelno == logging.DEBUG]
        finally:
            logging.getLogger("uvicorn.access").removeHandler(uvicorn_access)
    assert not uvicorn_access.records
    lines = access_lines(info)
    assert not [r.getMessage() for r in info if s.id in r.getMessage()]
    assert len(lines) == 6, lines
    assert any('"POST /v1/sessions/{session_id}/frames" 200' in x and "key=alice" in x for x in lines)
    assert any('"GET /v1/sessions/{session_id}" 404' in x and "key=bob" in x for x in lines)
    assert any('"GET unmatched" 404' in x for x in lines)
    assert any(s.id in x for x in debug)  # the id, at debug only


BAD_FILES = {
    "two fields": ("alice client\n", ":1: expected 'NAME ROLE sha256:HEX' (3 fields), got 2"),
    "a role": ("# keys\n\nalice root sha256:" + "0" * 64 + "\n", ":3: role of 'alice' must be one of"),
    "a digest": ("alice client " + "0" * 64 + "\n", ":1: digest of 'alice' must be 'sha256:'"),
    "a short digest": ("alice client sha256:abc\n", ":1: digest of 'alice'"),
    "a name": ("al/ice client sha256:" + "0" * 64 + "\n", "key name 'al/ice'"),
    "a twice-used name": (
        "alice client sha256:" + "0" * 64 + "\nalice admin sha256:" + "1" * 64 + "\n",
        "key name 'alice' is given twice",
    ),
    "a twice-used key": (
        "alice client sha256:" + "0" * 64 + "\nbob client sha256:" + "0" * 64 + "\n",
        "same digest as another key",
    ),
    "no keys": ("# nothing yet\n", "has no keys"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_a_bad_keys_file_stops_the_start_naming_its_line(service_bundle, tmp_path, case, capsys):
    text, words = BAD_FILES[case]
    path = tmp_path / "keys.txt"
    path.write_text(text)
    with pytest.raises(KeyFileError) as e:
        create_app(test_settings(service_bundle, api_keys_file=path))
    assert words in str(e.value)
    parser = argparse.ArgumentParser(prog="parco")
    add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["serve", "--model-dir", str(service_bundle), "--api-keys-file", str(path)])
    with pytest.raises(SystemExit) as e:
        args.func(args)  # parco serve: refuses before uvicorn starts
    assert str(e.value).startswith("parco serve: invalid API keys: ") and words in str(e.value)


def test_a_missing_keys_file_and_an_empty_key_stop_the_start(service_bundle, tmp_path):
    with pytest.raises(KeyFileError, match="cannot be read"):
        create_app(test_settings(service_bundle, api_keys_file=tmp_path / "absent.txt"))
    with pytest.raises(KeyFileError, match="api_key is empty"):
        create_app(test_settings(service_bundle, api_key=" "))


def test_keys_from_an_environment_list(service_bundle, monkeypatch):
    alice, ops = new_key(), new_key()
    entries = [
        entry("alice", "client", alice).replace(" ", ":"),
        entry("ops", "admin", ops).replace(" ", ":"),
    ]
    monkeypatch.setenv("PARCO_API_KEYS", ", ".join(entries))
    ring = KeyRing.from_settings(Settings(model_dir=service_bundle))
    assert [(k.name, k.role) for k in ring.keys] == [("alice", "client"), ("ops", "admin")]
    assert ring.identify(alice).name == "alice" and ring.identify(ops).admin
    assert ring.identify("") is None and ring.identify(alice + "x") is None
    monkeypatch.setenv("PARCO_API_KEYS", "alice:client")
    with pytest.raises(KeyFileError, match="api_keys entry 1: expected 'NAME:ROLE:sha256:HEX'"):
        KeyRing.from_settings(Settings(model_dir=service_bundle))


def test_every_key_is_compared_in_constant_time(monkeypatch):
    """Not a timing measurement: the lookup compares the sent key's digest with every entry's through
    ``hmac.compare_digest``, whichever matches (and never the plaintext, which the server lacks)."""
    plain = [new_key() for _ in range(3)]
    ring = KeyRing(
        keys_module.parse_entry(*entry(f"k{i}", "client", k).split(), where="t") for i, k in enumerate(plain)
    )
    calls, compare = [], hmac.compare_digest

    def counting(a, b):
        calls.append((a, b))
        return compare(a, b)

    monkeypatch.setattr(keys_module.hmac, "compare_digest", counting)
    assert ring.identify(plain[0]).name == "k0"
    assert len(calls) == 3 and all(len(a) == len(b) == 32 for a, b in calls)
    assert all(k.encode() not in (a, b) for k in plain for a, b in calls)


def test_parco_keygen_makes_an_entry_the_server_accepts(live_server, tmp_path, capsys):
    from parco.cli import main

    path = tmp_path / "keys.txt"
    main(["keygen", "carol", "--file", str(path)])
    carol = capsys.readouterr().out.strip()
    main(["keygen", "ops", "--admin", "--file", str(path)])
    ops = capsys.readouterr().out.strip()
    text = path.read_text()
    assert carol.startswith("parco_") and carol not in text and ops not in text
    assert [line.split()[:2] for line in text.splitlines()] == [["carol", "client"], ["ops", "admin"]]
    with pytest.raises(SystemExit, match="already has a key named 'carol'"):
        main(["keygen", "carol", "--file", str(path)])
    with pytest.raises(SystemExit, match="key name 'no spaces'"):
        main(["keygen", "no spaces"])

    main(["keygen", "dave"])  # no file: the key, and its line to add by hand
    out = [line for line in capsys.readouterr().out.splitlines() if not line.startswith("#")]
    assert len(out) == 2 and out[1] == entry("dave", "client", out[0])

    with live_server(api_keys_file=path) as srv:
        with ParcoClient(srv.url, api_key=carol) as c, ParcoClient(srv.url, api_key=ops) as admin:
            s = c.create_session()
            assert [x.owner for x in admin.sessions()] == ["carol"] and s.info().id == s.id


def test_the_openapi_schema_states_the_security_scheme_and_403(live_server, keys_file):
    path, _ = keys_file
    with live_server(api_keys_file=path) as srv:
        doc = httpx.get(f"{srv.url}/openapi.json").json()
    scheme = doc["components"]["securitySchemes"]["apiKey"]
    assert scheme["type"] == "http" and scheme["scheme"] == "bearer" and "admin key" in scheme["description"]
    for route, methods in doc["paths"].items():
        for method, op in methods.items():
            if route.startswith("/v1/"):
                assert op["security"] == [{"apiKey": []}], (method, route)
                assert "401" in op["responses"], (method, route)
            else:
                assert "security" not in op, (method, route)
    listing = doc["paths"]["/v1/sessions"]["get"]
    assert "403" in listing["responses"] and "admin" in listing["responses"]["403"]["description"]
    assert listing["responses"]["200"]["content"]["application/json"]["schema"]["$ref"].endswith(
        "SessionList"
    )
    assert (
        "another API key"
        in doc["paths"]["/v1/sessions/{session_id}"]["get"]["responses"]["404"]["description"]
    )

    with live_server() as srv:  # an open server asks for no key
        doc = httpx.get(f"{srv.url}/openapi.json").json()
    assert "securitySchemes" not in doc.get("components", {})
    assert not [op for methods in doc["paths"].values() for op in methods.values() if "security" in op]
