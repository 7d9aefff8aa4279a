"""Dependencies shared by the routes, as ``Annotated`` aliases: the service, the loaded engine (503 until
it is), the request's API key (``require_api_key``: 401, before any body is read), a session by id that
the key may use (404 / 410), the request's ``Work`` (the one way a route runs work, on a session or
without one), validated resolutions and the ``sensor_pose`` query parameter (validated before the body
is read). They are ``async`` so they run on the event loop, which owns the session store, instead of
FastAPI's thread pool."""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from fastapi import Depends, Query, Request
from fastapi.routing import APIRoute
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.exceptions import HTTPException

from parco.service import api
from parco.service.engine import Engine, Quality
from parco.service.errors import unprocessable
from parco.service.keys import Caller
from parco.service.session import Session
from parco.service.state import Service
from parco.service.work import Work

MESH_TYPES = {"glb": "model/gltf-binary", "ply": "application/ply", "obj": "model/obj"}
MeshFormat = Literal["glb", "ply", "obj"]
Method = Literal["sparse", "dense"]


class Route(APIRoute):
    """An ``APIRoute`` whose 405 lists in ``Allow`` every method of its path (Starlette's names only the
    route's own: ``OPTIONS /v1/sessions/{id}`` said ``GET`` without ``DELETE``). ``path_methods`` is
    filled once the routers exist (``allow_every_method`` in ``parco.service.routes``)."""

    path_methods: frozenset[str] = frozenset()

    async def handle(self, scope: dict, receive: Any, send: Any) -> None:
        if self.methods and scope["method"] not in self.methods:
            allow = ", ".join(sorted(self.path_methods | self.methods))
            raise HTTPException(status_code=405, headers={"Allow": allow})
        await super().handle(scope, receive, send)


def allow_every_method(routes: list[Any]) -> None:
    """Tell each ``Route`` the methods of every route on its path (the same for every app: each mounts
    the same routers)."""
    methods: dict[str, set[str]] = {}
    for r in routes:
        if isinstance(r, APIRoute):
            methods.setdefault(r.path, set()).update(r.methods or ())
    for r in routes:
        if isinstance(r, Route):
            r.path_methods = frozenset(methods[r.path])


async def get_service(request: Request) -> Service:
    return request.app.state.service


ServiceDep = Annotated[Service, Depends(get_service)]


async def get_engine(service: ServiceDep) -> Engine:
    return api.require_engine(service)


EngineDep = Annotated[Engine, Depends(get_engine)]


BEARER = HTTPBearer(
    scheme_name="apiKey",
    description="An API key: 'Authorization: Bearer KEY' (on a server with keys). A client key uses the "
    "sessions it created (another key's answer 404); an admin key every session, and GET /v1/sessions.",
    auto_error=False,
)
"""The OpenAPI security scheme of the /v1 routes; reads only the header (the check is ours)."""


async def require_api_key(
    request: Request,
    service: ServiceDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(BEARER)],
) -> Caller:
    """With keys configured, every /v1 request carries ``Authorization: Bearer KEY`` of one of them
    (401 otherwise); its key, or None on an open service. A router dependency: it runs before any body
    is read, and once per request (the routes and ``get_session`` share its answer)."""
    key = api.authenticate(service, None if credentials is None else credentials.credentials)
    if key is not None:
        request.state.key_name = key.name  # for the access log
    return key


CallerDep = Annotated[Caller, Depends(require_api_key)]


async def get_session(session_id: str, service: ServiceDep, caller: CallerDep, _: EngineDep) -> Session:
    """The session, if the request's key may use it (another key's session is 404, as an unknown id)."""
    return service.store.get(session_id, caller)


SessionDep = Annotated[Session, Depends(get_session)]


async def session_work(request: Request, service: ServiceDep, session: SessionDep) -> Work:
    """The request's way to run work on its session (``Work``; dropped unstarted if the client goes)."""
    return Work(service, session, disconnected=request.is_disconnected)


async def frame_work(request: Request, service: ServiceDep, session: SessionDep) -> Work:
    """The request's way to push a frame into its session (``Work`` on the frames lane)."""
    return Work(service, session, lane="frames", disconnected=request.is_disconnected)


async def engine_work(request: Request, service: ServiceDep, _: EngineDep) -> Work:
    """The request's way to run stateless work on the engine (``Work`` without a session)."""
    return Work(service, disconnected=request.is_disconnected)


SessionWorkDep = Annotated[Work, Depends(session_work)]
FrameWorkDep = Annotated[Work, Depends(frame_work)]
WorkDep = Annotated[Work, Depends(engine_work)]


async def mesh_resolution(
    service: ServiceDep,
    resolution: Annotated[
        int | None,
        Query(
            description="Lattice points per axis (default: the server's default_resolution, within "
            "[min_resolution, max_resolution])."
        ),
    ] = None,
) -> int:
    return api.mesh_resolution(service.settings, resolution)


async def sdf_resolution(
    service: ServiceDep,
    resolution: Annotated[
        int | None,
        Query(
            description="Lattice points per axis, within [min_resolution, max_sdf_resolution] (default "
            "64, or max_sdf_resolution if smaller)."
        ),
    ] = None,
) -> int:
    return api.sdf_resolution(service.settings, resolution)


MeshResolution = Annotated[int, Depends(mesh_resolution)]
SdfResolution = Annotated[int, Depends(sdf_resolution)]


async def request_quality(
    engine: EngineDep,
    views: Annotated[
        int | None,
        Query(
            description="Test-time views to refine and choose from, 1 up to the server's views (default): "
            "fewer answer faster (1: the window as sent, alone).",
        ),
    ] = None,
    blend: Annotated[
        int | None,
        Query(
            description="Most views to average into the surface, 1 up to the server's blend (default; at "
            "most views): 1 serves the chosen view alone, faster.",
        ),
    ] = None,
) -> Quality:
    """The request's test-time quality (``Engine.quality``; its ``InvalidQualityError`` is a 422 through
    the app's handler of the engine's input errors), validated before any body is read."""
    return engine.quality(views, blend)


QualityDep = Annotated[Quality, Depends(request_quality)]


def parse_sensor_pose(text: str | None, where: str = "query parameter 'sensor_pose'") -> np.ndarray | None:
    """16 comma-separated numbers (a row-major 4x4) -> a validated world-from-sensor transform."""
    if text is None:
        return None
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 16:
        raise unprocessable(
            "invalid-sensor-pose",
            f"{where} must be 16 comma-separated numbers (a row-major 4x4 world-from-sensor transform, "
            f"meters), got {len(parts)}",
        )
    values = []
    for p in parts:
        try:
            values.append(float(p))
        except ValueError:
            raise unprocessable("invalid-sensor-pose", f"{where}: {p!r} is not a number") from None
    return api.sensor_pose(np.reshape(values, (4, 4)), where)


def resolve_sensor_pose(query: np.ndarray | None, body: Any) -> np.ndarray | None:
    """The pose of a request from its query parameter (already validated) and its body's field."""
    if body is None:
        return query
    pose = api.sensor_pose(body, "body field 'sensor_pose'")
    if query is not None and not np.array_equal(query, pose):
        raise unprocessable(
            "invalid-sensor-pose",
            "sensor_pose differs between the body and the query string; give it in one place",
        )
    return pose


async def sensor_pose_query(
    sensor_pose: Annotated[
        str | None,
        Query(
            description="World-from-sensor rigid transform of the body's points: 16 comma-separated "
            "numbers, a row-major 4x4 (rotation and translation in meters, last row 0,0,0,1); the "
            "points are then in the sensor's frame (world = R p + t). JSON bodies may carry it as a "
            "4x4 'sensor_pose' field instead.",
            examples=["1,0,0,0.1,0,1,0,0,0,0,1,0.5,0,0,0,1"],
        ),
    ] = None,
) -> np.ndarray | None:
    return parse_sensor_pose(sensor_pose)


SensorPoseQuery = Annotated[np.ndarray | None, Depends(sensor_pose_query)]

__all__ = [
    "BEARER",
    "MESH_TYPES",
    "CallerDep",
    "EngineDep",
    "FrameWorkDep",
    "MeshFormat",
    "MeshResolution",
    "Method",
    "QualityDep",
    "Route",
    "SdfResolution",
    "SensorPoseQuery",
    "ServiceDep",
    "SessionDep",
    "SessionWorkDep",
    "WorkDep",
    "allow_every_method",
    "engine_work",
    "frame_work",
    "get_engine",
    "get_service",
    "get_session",
    "parse_sensor_pose",
    "request_quality",
    "require_api_key",
    "resolve_sensor_pose",
    "session_work",
]
