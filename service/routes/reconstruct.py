"""``/v1/reconstruct``: stateless, a whole window of clouds in one request, its newest frame's surface out.

The clouds may be in a sensor's frame: ``sensor_pose`` (query parameter, a JSON field or an .npz array)
maps them all to the world. The mesh carries the same headers as a session's, the observation
residual and the domain centre included.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request, Response

from parco.service import api
from parco.service.bodies import openapi_window_body, read_window
from parco.service.routes.deps import (
    MeshFormat,
    MeshResolution,
    Method,
    QualityDep,
    Route,
    SensorPoseQuery,
    WorkDep,
    require_api_key,
    resolve_sensor_pose,
)
from parco.service.routes.mesh import mesh_openapi, mesh_response

router = APIRouter(
    prefix="/v1", tags=["reconstruct"], dependencies=[Depends(require_api_key)], route_class=Route
)


@router.post(
    "/reconstruct",
    response_class=Response,
    openapi_extra=openapi_window_body(),
    responses=mesh_openapi((400, 401, 408, 413, 415, 422, 503)),
)
async def reconstruct(
    request: Request,
    work: WorkDep,
    resolution: MeshResolution,
    sensor_pose: SensorPoseQuery,
    quality: QualityDep,
    format: Annotated[MeshFormat, Query(description="glb, ply or obj")] = "glb",
    method: Annotated[Method, Query(description="sparse or dense")] = "sparse",
) -> Response:
    """Reconstruct the newest frame's surface from a whole window of clouds (1..T, oldest first)."""
    s, engine = work.settings, work.engine
    async with work:
        body = await work.parse(read_window, request, engine.window, s.max_points, s.max_body_bytes)
        pose = resolve_sensor_pose(sensor_pose, body.sensor_pose)
        rec, data = await work.run(
            api.reconstruct,
            engine,
            body.clouds,
            body.center,
            pose,
            resolution,
            method,
            format,
            s.max_points,
            quality,
        )
    return mesh_response(rec, data, format, work.timings, "reconstruction")
