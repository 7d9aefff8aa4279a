"""The app factory: ``create_app(settings, engine, clock)`` builds the FastAPI application.

The model loads in the lifespan on a background thread (``/readyz`` is 503 until it is; an injected
engine makes the app ready at once), a sweeper ends idle sessions, the gRPC front-end
(``parco.service.grpc``, with ``settings.grpc``) serves the same service on ``grpc_port`` from the same
event loop, and one ASGI middleware gives every
request an id (``X-Request-ID``), refuses ambiguous framing (Content-Length with Transfer-Encoding: 400),
holds every body to a deadline (``body_timeout_s`` plus its size over ``body_min_rate``: 408), records
its metrics, and answers anything unexpected with a logged traceback and a generic 500. An answer sent
before its body ended (an early 401 / 404 / 413) leaves the rest to the server to read and discard, so
a client still uploading sees it rather than a reset connection; a declared body over
``max_drain_bytes``, or one past its deadline, gets its connection closed instead.

The middleware also writes the access log (logger ``parco.service.access``, in place of uvicorn's): one
info line per request naming its route template (``/v1/sessions/{session_id}/frames``), never the path
itself, so session ids, which are what lets a client at a session, stay out of logs kept at info; the
raw path follows at debug. ``/openapi.json`` states the running limits (``parco.service.routes.limits``)
and, on a server with API keys, the bearer security scheme.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import time
import uuid
from collections.abc import AsyncIterator
from typing import Any

from fastapi import FastAPI
from fastapi.routing import APIRoute
from starlette.requests import ClientDisconnect

from parco import __version__
from parco.service.engine import Engine, EngineConfig
from parco.service.errors import Problem, install_handlers, problem_response
from parco.service.routes import COMPONENTS, ROUTERS
from parco.service.routes.limits import document_limits
from parco.service.routes.pages import STATIC_URL, static_files
from parco.service.settings import Settings
from parco.service.state import Service
from parco.service.store import Clock

log = logging.getLogger("parco.service")
access_log = logging.getLogger("parco.service.access")
API_DESCRIPTION = """\
Stream partial point clouds of a rubber band (N x 3, world meters) into a session and download the
reconstructed surface (GLB / PLY / OBJ) or its signed distance field, from the last T frames.

Point bodies: `application/json` `{"points": [[x, y, z], ...], "frame_idx": 17}`, `application/x-npy`
(float32/float64, (N, 3)), `application/octet-stream` (raw little-endian float32 triples), or
`application/ply` / `model/ply`. Binary bodies carry `frame_idx` in the query string.

Clouds may come in a sensor's frame: give its pose (a 4x4 world-from-sensor rigid transform, meters) as
`sensor_pose` when creating the session (its default), per frame (a JSON body field, or for any body the
query parameter `sensor_pose` of 16 comma-separated numbers, row-major), or to `/v1/reconstruct`.
Without a `center`, a canonical model's domain follows the observations (centred on the newest cloud's
coordinate-wise median); `Parco-Domain-Center` says where it was. Surfaces and distances come with
`Parco-Observation-Residual-Mm` / `-P90-Mm` (|SDF| at the newest frame's points) and
`Parco-Observation-Fit` (false when the surface does not explain what was seen).

On a server with API keys, /v1 requests send `Authorization: Bearer KEY` (401 otherwise). A session
belongs to the key that created it: to any other client key it is 404, as an unknown id. Admin keys use
every session and list them (`GET /v1/sessions`; 403 for client keys).

Errors are RFC 9457 problem details (`application/problem+json`) whose `detail` names the problem; every
response carries `X-Request-ID`. 429 / 503 come with `Retry-After`.
"""


def engine_config(settings: Settings) -> EngineConfig:
    return EngineConfig(
        backend=settings.backend,
        workers=settings.engine_threads,
        encoder_threads=settings.encoder_threads,
        min_points=settings.min_points,
        max_points=settings.max_points,
        residual_alarm_mm=settings.residual_alarm_mm,
        residual_p90_alarm_mm=settings.residual_p90_alarm_mm,
        volume_alarm=settings.volume_alarm,
        reanchor_m=settings.reanchor_m,
        companion=None if settings.companion_model is None else str(settings.companion_model),
        companion_views=settings.companion_views,
        views=settings.views,
        blend=settings.blend,
        rescale=dataclasses.replace(EngineConfig.rescale, outside=tuple(settings.rescale_outside)),
        refine=dataclasses.replace(
            EngineConfig.refine,
            steps=settings.refine_steps,
            reference_points=settings.refine_reference_points,
            guard_resolution=settings.refine_guard_resolution,
            fallback_steps=tuple(settings.refine_fallback_steps),
            open_ratio=settings.refine_open_ratio,
            window_below=settings.refine_window_below,
        ),
    )


class RequestContext:
    """Pure ASGI middleware: request id, strict framing, the body deadline, metrics, the access log and
    the catch-all 500."""

    def __init__(self, app: Any, service: Service):
        self.app, self.service = app, service

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        rid = headers.get("x-request-id", "")[:128] or uuid.uuid4().hex
        scope.setdefault("state", {})["request_id"] = rid
        settings, loop = self.service.settings, asyncio.get_running_loop()
        t0, deadline = time.perf_counter(), loop.time() + settings.body_timeout_s
        declared = headers.get("content-length")
        chunked = "transfer-encoding" in headers
        body_done = not chunked and declared in (None, "0")
        started, status, received, timed_out = False, 500, 0, False

        async def tracked_receive() -> dict:
            """The next body message, within the body deadline (408 past it)."""
            nonlocal body_done, received, timed_out
            if body_done:
                return await receive()
            budget = deadline + received / settings.body_min_rate - loop.time()
            try:
                async with asyncio.timeout(max(budget, 0.0)):
                    message = await receive()
            except TimeoutError:
                timed_out = True
                raise Problem(
                    408,
                    "body-timeout",
                    "Request Timeout",
                    f"the request body did not arrive in time: {received} bytes "
                    f"{'' if declared is None else f'of {declared} '}came within "
                    f"{settings.body_timeout_s:g} s plus 1 s per {settings.body_min_rate} bytes",
                ) from None
            received += len(message.get("body", b""))
            if message["type"] != "http.request" or not message.get("more_body", False):
                body_done = True
            return message

        def must_close() -> bool:
            """Whether an answer sent before its body ended closes the connection: after a body timeout,
            or when the rest is too large to discard (otherwise the server reads and discards it, so a
            client still uploading sees the answer rather than a reset connection)."""
            if timed_out:
                return True
            try:
                return int(declared or 0) > settings.max_drain_bytes
            except ValueError:
                return True

        async def tracked_send(message: dict) -> None:
            nonlocal started, status
            if message["type"] == "http.response.start":
                started, status = True, message["status"]
                extra = [(b"x-request-id", rid.encode("latin-1"))]
                if not body_done and must_close():
                    extra.append((b"connection", b"close"))
                message = {**message, "headers": [*message.get("headers", []), *extra]}
            await send(message)

        def route() -> str:
            """The matched route's template (no ids), or "unmatched"."""
            return getattr(scope.get("route"), "path", "unmatched")

        def problem(status: int, title: str, detail: str, slug: str | None = None, **extra: str) -> Any:
            """A problem answered by the middleware itself (``extra``: response headers)."""
            return problem_response(
                None, status, slug, title, detail, extra or None, path=scope.get("path", ""), request_id=rid
            )

        try:
            if chunked and declared is not None:  # RFC 9112 6.1: the two framings disagree (smuggling)
                response = problem(
                    400,
                    "Malformed request headers",
                    "Content-Length together with Transfer-Encoding is refused (request smuggling); "
                    "send one of them",
                    "malformed-headers",
                    connection="close",
                )
                await response(scope, tracked_receive, tracked_send)
                return
            await self.app(scope, tracked_receive, tracked_send)
        except ClientDisconnect:  # the client went away mid-request: nobody to answer
            log.info("client disconnected during %s %s (request %s)", scope["method"], route(), rid)
            status = 499
        except Exception:
            log.exception("unhandled error in %s %s (request %s)", scope["method"], route(), rid)
            if started:
                raise
            response = problem(
                500,
                "Internal Server Error",
                "unexpected server error; it has been logged with request id " + rid,
            )
            await response(scope, tracked_receive, tracked_send)
        finally:
            path, seconds = route(), time.perf_counter() - t0
            m = self.service.metrics
            m.requests.inc(route=path, method=scope["method"], status=str(status))
            m.request_seconds.observe(seconds, route=path, method=scope["method"])
            log_access(scope, path, status, seconds, rid)


def log_access(scope: dict, route: str, status: int, seconds: float, rid: str) -> None:
    """The request's access line: client, method, route template, status, time, key name, request id at
    info; its raw path and query at debug."""
    client = scope.get("client")
    peer = f"{client[0]}:{client[1]}" if client else "-"
    key = scope.get("state", {}).get("key_name") or "-"
    method = scope["method"][:16]  # any method name reaches here (h11 checks only its characters)
    access_log.info(
        '%s "%s %s" %d %.1f ms key=%s request=%s', peer, method, route, status, seconds * 1e3, key, rid
    )
    if access_log.isEnabledFor(logging.DEBUG):
        query = scope.get("query_string", b"").decode("latin-1")
        target = scope.get("path", "") + ("?" + query if query else "")
        access_log.debug("request %s: %s %s", rid, method, target)


def without_security(schema: dict[str, Any]) -> dict[str, Any]:
    """The schema of a server without API keys: no security scheme, and no operation requiring one."""
    for methods in schema.get("paths", {}).values():
        for op in methods.values():
            op.pop("security", None)
    components = schema.get("components", {})
    components.pop("securitySchemes", None)
    return schema


def create_app(
    settings: Settings | None = None, engine: Engine | None = None, clock: Clock = time.time
) -> FastAPI:
    """The service on ``settings`` (default: from the environment). Pass ``engine`` to skip loading the
    bundle (tests, embedding) and ``clock`` (epoch seconds) to control session expiry."""
    settings = settings or Settings()
    service = Service(settings, clock, engine)
    front = None
    if settings.grpc:
        from parco.service.grpc import GrpcFrontEnd

        front = GrpcFrontEnd(service)

    async def load() -> None:
        try:
            e = await asyncio.to_thread(Engine.load, settings.model_dir, engine_config(settings))
        except Exception as e:  # a bad bundle: not ready, and liveness fails so an orchestrator restarts us
            log.exception("cannot load the model from %s", settings.model_dir)
            service.load_error = f"{type(e).__name__}: {e}"
            return
        service.set_engine(e)
        log.info("model %s loaded from %s", service.model_id, settings.model_dir)
        if front is not None:
            await front.mark_ready()

    async def sweep() -> None:
        while True:
            await asyncio.sleep(settings.sweep_interval_s)
            try:
                service.store.sweep()
            except Exception:  # pragma: no cover - keep sweeping whatever one pass did
                log.exception("session sweep failed")

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if front is not None:
            await front.start()
            if service.engine is not None:
                await front.mark_ready()
        tasks = [asyncio.create_task(sweep())]
        if service.engine is None:
            tasks.append(asyncio.create_task(load()))
        try:
            yield
        finally:
            if front is not None:
                await front.stop(settings.grpc_grace_s)
            for t in tasks:
                t.cancel()
            for t in tasks:
                with contextlib.suppress(asyncio.CancelledError):
                    await t
            service.pool.close()
            service.store.close()
            if engine is None and service.engine is not None:
                service.engine.close()

    app = FastAPI(
        title="ParCo-SDF inference service",
        version=__version__,
        description=API_DESCRIPTION,
        lifespan=lifespan,
        docs_url=None,  # /docs is parco.service.routes.pages's, from vendored assets (no CDN)
        redoc_url=None,
    )
    app.state.service = service
    app.state.grpc = front
    """The gRPC front-end (None with ``grpc`` off); ``app.state.grpc.port`` once the app started."""
    install_handlers(app)
    for router in ROUTERS:
        for route in router.routes:  # each docstring's first line is its OpenAPI summary
            if isinstance(route, APIRoute) and not route.summary and route.description:
                route.summary = route.description.strip().splitlines()[0]
        app.include_router(router)
    app.mount(STATIC_URL, static_files(), name="static")
    generated = app.openapi

    def openapi() -> dict[str, Any]:
        """The generated schema with the running limits; kept once the model (its T) is known."""
        if app.openapi_schema is None:
            schema = generated()
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            for name, model in COMPONENTS.items():
                components[name] = model.model_json_schema(ref_template="#/components/schemas/{model}")
            schema = document_limits(schema, settings, service.engine)
            if not service.keys:  # an open server: no key to send
                schema = without_security(schema)
            app.openapi_schema = schema if service.engine is not None else None
            return schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    app.add_middleware(RequestContext, service=service)
    return app


__all__ = ["RequestContext", "create_app", "engine_config", "log_access", "without_security"]
