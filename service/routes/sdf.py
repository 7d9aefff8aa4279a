"""``/v1/sessions/{id}/sdf``: the current window's signed distance field, as a grid (GET) or at query
points (POST), in meters, negative inside.

The grid covers the model domain around the session's centre: ``grid[i, j, k]`` is the distance at
``origin + voxel_size * (i, j, k)``; the .npy form carries origin and voxel size in the headers
``Parco-Origin`` (x,y,z) and ``Parco-Voxel-Size``, the JSON form in fields. Both routes, in both
forms, carry the window's observation residual and domain centre (``Parco-Observation-*`` and
``Parco-Domain-Center`` headers; ``residual`` and ``center`` fields in JSON).
"""

from __future__ import annotations

import io
import json
import time
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Depends, Query, Request, Response
from parco.core.meshing import dense_grid
from parco.service.bodies import openapi_points_body, read_points
from parco.service.errors import problem_responses
from parco.service.routes.deps import SdfResolution, ServiceDep, SessionDep, require_api_key
from parco.service.routes.mesh import OBSERVATION_HEADERS, header_docs, no_frames, observation_headers
from parco.service.schemas import SdfGrid, SdfQuery
from parco.service.sessions import Service, Session

router = APIRouter(prefix="/v1/sessions", tags=["sdf"], dependencies=[Depends(require_api_key)])
NPY = "application/x-npy"
ArrayFormat = Literal["npy", "json"]


def npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def json_bytes(doc: dict) -> bytes:
    return json.dumps(doc, separators=(",", ":")).encode()


def _observed(session: Session) -> tuple[dict[str, str], dict[str, Any]]:
    """The window's residual and domain centre as headers and as JSON fields (under ``mutex``)."""
    residual, center = session.residual(), [float(v) for v in session.stream.center]
    return observation_headers(residual, center), {"center": center, "residual": residual.to_dict()}


def _grid(
    service: Service, session: Session, resolution: int
) -> tuple[np.ndarray, np.ndarray, float, int, tuple[dict[str, str], dict[str, Any]]]:
    with session.mutex:
        if session.last_frame_idx is None:
            raise no_frames(session)
        t0 = time.perf_counter()
        f = session.stream.field()
        frame = f.engine.frame
        grid = dense_grid(f.sdf, frame, resolution) * np.float32(frame.scale)  # (R, R, R) meters
        service.stage("sdf_grid", t0)
        origin = session.stream.center + frame.origin * frame.scale
        voxel = float(frame.voxel_size(resolution) * frame.scale)
        return grid, origin, voxel, session.last_frame_idx, _observed(session)


@router.get(
    "/{session_id}/sdf",
    response_model=SdfGrid,
    responses={
        200: {
            "description": "npy: (R, R, R) float32 meters, [ix, iy, iz]; origin and voxel size "
            "in headers. json: an SdfGrid object.",
            "content": {NPY: {"schema": {"type": "string", "format": "binary"}}},
            "headers": {
                "Parco-Origin": {
                    "schema": {"type": "string"},
                    "description": "x,y,z meters of grid[0, 0, 0]",
                },
                "Parco-Voxel-Size": {"schema": {"type": "string"}, "description": "lattice spacing, meters"},
                "Parco-Frame-Index": {"schema": {"type": "string"}, "description": "newest frame reflected"},
                **header_docs(OBSERVATION_HEADERS),
            },
        },
        **problem_responses(401, 404, 409, 410, 422, 429, 503),
    },
)
async def get_sdf_grid(
    service: ServiceDep,
    session: SessionDep,
    resolution: SdfResolution,
    format: Annotated[ArrayFormat, Query(description="npy (default) or json")] = "npy",
) -> Any:
    """The SDF of the session's current window on an R^3 grid over the model domain (meters)."""
    async with service.pool.admit(), service.store.use(session):
        grid, origin, voxel, idx, (observed, fields) = await service.pool.run(
            _grid, service, session, resolution
        )
        headers = {
            "Parco-Origin": ",".join(repr(float(v)) for v in origin),
            "Parco-Voxel-Size": repr(voxel),
            "Parco-Resolution": str(resolution),
            "Parco-Frame-Index": str(idx),
            **observed,
        }
        if format == "json":  # R^3 floats: encoded on a worker, not on the event loop
            doc = {
                "session_id": session.id,
                "frame_idx": idx,
                "resolution": resolution,
                "shape": list(grid.shape),
                "origin": origin.tolist(),
                "voxel_size": voxel,
                "sdf": grid.ravel().tolist(),
                **fields,
            }
            return Response(
                await service.pool.run(json_bytes, doc), media_type="application/json", headers=headers
            )
    return Response(npy_bytes(grid), media_type=NPY, headers=headers)


def _query(
    service: Service, session: Session, points: np.ndarray
) -> tuple[np.ndarray, int, int, tuple[dict[str, str], dict[str, Any]]]:
    with session.mutex:
        if session.last_frame_idx is None:
            raise no_frames(session)
        t0 = time.perf_counter()
        f = session.stream.field()
        frame = f.engine.frame
        outside = int((~frame.contains(frame.to_model(points, session.stream.center))).sum())
        d = f.sdf_world(points, session.stream.center)
        service.stage("query", t0)
        return d, outside, session.last_frame_idx, _observed(session)


@router.post(
    "/{session_id}/sdf",
    response_model=SdfQuery,
    openapi_extra=openapi_points_body("query points", False),
    responses={
        200: {
            "description": "json: an SdfQuery object; npy: (Q,) float32 meters.",
            "content": {NPY: {"schema": {"type": "string", "format": "binary"}}},
            "headers": header_docs(
                {
                    "Parco-Frame-Index": "Newest frame of the window the distances reflect.",
                    "Parco-Outside-Domain": "Query points outside the model domain (extrapolated).",
                    **OBSERVATION_HEADERS,
                }
            ),
        },
        **problem_responses(400, 401, 404, 409, 410, 413, 415, 422, 429, 503),
    },
)
async def query_sdf(
    request: Request,
    service: ServiceDep,
    session: SessionDep,
    format: Annotated[ArrayFormat, Query(description="json (default) or npy")] = "json",
) -> Any:
    """Signed distances (meters, negative inside) of the current window's SDF at query points."""
    s = service.settings
    async with service.pool.admit():
        body = await read_points(
            request, s.max_query_points, s.max_body_bytes, "query points", run=service.pool.run
        )
        async with service.store.use(session):
            d, outside, idx, (observed, fields) = await service.pool.run(
                _query, service, session, body.points
            )
        headers = {"Parco-Frame-Index": str(idx), "Parco-Outside-Domain": str(outside), **observed}
        if format == "npy":
            return Response(npy_bytes(d.astype(np.float32)), media_type=NPY, headers=headers)
        doc = {
            "session_id": session.id,
            "frame_idx": idx,
            "n_points": len(d),
            "outside_domain": outside,
            "sdf": d.tolist(),
            **fields,
        }
        return Response(
            await service.pool.run(json_bytes, doc), media_type="application/json", headers=headers
        )
