"""``/v1/reconstruct``: stateless, a whole window of clouds in one request, its newest frame's surface out.

The clouds may be in a sensor's frame: ``sensor_pose`` (query parameter, a JSON field or an .npz array)
maps them all to the world. The mesh carries the same headers as a session's, the observation
residual and the domain centre included.
"""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request, Response
from parco.service.bodies import openapi_window_body, read_window
from parco.service.routes.deps import (
    EngineDep,
    MeshFormat,
    MeshResolution,
    Method,
    SensorPoseQuery,
    ServiceDep,
    require_api_key,
    resolve_sensor_pose,
)
from parco.service.routes.mesh import mesh_openapi, mesh_response

router = APIRouter(prefix="/v1", tags=["reconstruct"], dependencies=[Depends(require_api_key)])


@router.post(
    "/reconstruct",
    response_class=Response,
    openapi_extra=openapi_window_body(),
    responses=mesh_openapi((400, 401, 413, 415, 422, 503)),
)
async def reconstruct(
    request: Request,
    service: ServiceDep,
    engine: EngineDep,
    resolution: MeshResolution,
    sensor_pose: SensorPoseQuery,
    format: Annotated[MeshFormat, Query(description="glb, ply or obj")] = "glb",
    method: Annotated[Method, Query(description="sparse or dense")] = "sparse",
) -> Response:
    """Reconstruct the newest frame's surface from a whole window of clouds (1..T, oldest first)."""
    s = service.settings
    async with service.pool.admit():
        t0 = time.perf_counter()
        body = await read_window(request, engine.window, s.max_points, s.max_body_bytes, run=service.pool.run)
        pose = resolve_sensor_pose(sensor_pose, body.sensor_pose)
        service.stage("parse", t0)

        def run():
            t0 = time.perf_counter()
            rec = engine.reconstruct(body.clouds, body.center, resolution, method, sensor_pose=pose)
            t1 = service.stage("reconstruct", t0)
            data = rec.to_bytes(format)
            t2 = service.stage("serialize", t1)
            rec.topology  # noqa: B018 - on the worker thread
            return (
                rec,
                data,
                {
                    **{k: v for k, v in rec.timings.items() if k != "total"},
                    "serialize": t2 - t1,
                    "topology": service.stage("topology", t2) - t2,
                },
            )

        rec, data, timings = await service.pool.run(run)
    return mesh_response(rec, data, format, timings, "reconstruction")
