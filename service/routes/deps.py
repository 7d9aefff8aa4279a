"""Dependencies shared by the routes, as ``Annotated`` aliases: the service, the loaded engine (503 until
it is), a session by id (404 / 410), the API key check and validated resolutions. They are ``async``
so they run on the event loop, which owns the session store, instead of FastAPI's thread pool."""

from __future__ import annotations

import hmac
from typing import Annotated, Literal

from fastapi import Depends, Query, Request

from service.engine import Engine
from service.errors import Problem, unprocessable
from service.sessions import Service, Session

MESH_TYPES = {"glb": "model/gltf-binary", "ply": "application/ply", "obj": "model/obj"}
MeshFormat = Literal["glb", "ply", "obj"]
Method = Literal["sparse", "dense"]


async def get_service(request: Request) -> Service:
    return request.app.state.service


ServiceDep = Annotated[Service, Depends(get_service)]


async def get_engine(service: ServiceDep) -> Engine:
    if service.engine is None:
        detail = (
            "the model is still loading"
            if service.load_error is None
            else f"the model failed to load: {service.load_error}"
        )
        raise Problem(
            503,
            "not-ready",
            "Service not ready",
            detail,
            headers={"Retry-After": str(service.settings.retry_after_s)},
        )
    return service.engine


EngineDep = Annotated[Engine, Depends(get_engine)]


async def get_session(session_id: str, service: ServiceDep, _: EngineDep) -> Session:
    return service.store.get(session_id)


SessionDep = Annotated[Session, Depends(get_session)]


async def require_api_key(request: Request, service: ServiceDep) -> None:
    """With ``api_key`` set, every /v1 request carries ``Authorization: Bearer KEY``."""
    key = service.settings.api_key
    if key is None:
        return
    scheme, _, token = request.headers.get("authorization", "").partition(" ")
    if scheme.lower() != "bearer" or not hmac.compare_digest(
        token.strip().encode(), key.get_secret_value().encode()
    ):
        raise Problem(
            401,
            "unauthorized",
            "Unauthorized",
            "missing or wrong API key; send 'Authorization: Bearer KEY'",
            headers={"WWW-Authenticate": "Bearer"},
        )


def _check(name: str, value: int, lo: int, hi: int) -> int:
    if not lo <= value <= hi:
        raise unprocessable("invalid-resolution", f"{name} must be in [{lo}, {hi}], got {value}")
    return value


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
    s = service.settings
    return _check(
        "resolution",
        s.default_resolution if resolution is None else resolution,
        s.min_resolution,
        s.max_resolution,
    )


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
    s = service.settings
    r = min(64, s.max_sdf_resolution) if resolution is None else resolution
    return _check("resolution", r, s.min_resolution, s.max_sdf_resolution)


MeshResolution = Annotated[int, Depends(mesh_resolution)]
SdfResolution = Annotated[int, Depends(sdf_resolution)]

__all__ = [
    "MESH_TYPES",
    "EngineDep",
    "MeshFormat",
    "MeshResolution",
    "Method",
    "SdfResolution",
    "ServiceDep",
    "SessionDep",
    "get_engine",
    "get_service",
    "get_session",
    "require_api_key",
]
