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
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Depends, Query, Request, Response

from parco.service.bodies import openapi_points_body, read_points
from parco.service.engine import Quality, Timings
from parco.service.errors import problem_responses
from parco.service.routes.deps import QualityDep, Route, SdfResolution, SessionWorkDep, require_api_key
from parco.service.routes.mesh import OBSERVATION_HEADERS, header_docs, observation_headers
from parco.service.schemas import SdfGrid, SdfQuery
from parco.service.session import Session

router = APIRouter(
    prefix="/v1/sessions", tags=["sdf"], dependencies=[Depends(require_api_key)], route_class=Route
)
NPY = "application/x-npy"
ArrayFormat = Literal["npy", "json"]
Answer = tuple[bytes, str, dict[str, str]]
"""(body, media type, headers) of a response."""


def npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a), allow_pickle=False)
    return buf.getvalue()


def json_bytes(doc: dict) -> bytes:
    return json.dumps(doc, separators=(",", ":")).encode()


def _grid(session: Session, resolution: int, fmt: str, quality: Quality, *, timings: Timings) -> Answer:
    """The session's grid as a response (on the worker: R^3 floats are encoded off the event loop)."""
    grid, idx, residual = session.sdf_grid(resolution, quality, timings=timings)
    headers = {
        "Parco-Origin": ",".join(repr(float(v)) for v in grid.origin),
        "Parco-Voxel-Size": repr(grid.voxel_size),
        "Parco-Resolution": str(resolution),
        "Parco-Frame-Index": str(idx),
        **observation_headers(residual, grid.center),
    }
    if fmt == "npy":
        return npy_bytes(grid.sdf), NPY, headers
    doc = {
        "session_id": session.id,
        "frame_idx": idx,
        "resolution": resolution,
        "shape": list(grid.sdf.shape),
        "origin": grid.origin.tolist(),
        "voxel_size": grid.voxel_size,
        "sdf": grid.sdf.ravel().tolist(),
        "center": list(grid.center),
        "residual": residual.to_dict(),
    }
    return json_bytes(doc), "application/json", headers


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
    work: SessionWorkDep,
    resolution: SdfResolution,
    quality: QualityDep,
    format: Annotated[ArrayFormat, Query(description="npy (default) or json")] = "npy",
) -> Any:
    """The SDF of the session's current window on an R^3 grid over the model domain (meters)."""
    body, media_type, headers = await work.run(_grid, resolution, format, quality)
    return Response(body, media_type=media_type, headers=headers)


def _query(
    session: Session, points: np.ndarray, max_points: int, fmt: str, quality: Quality, *, timings: Timings
) -> Answer:
    """The session's distances at ``points`` as a response (on the worker)."""
    values, idx, residual = session.sdf(points, max_points, quality, timings=timings)
    headers = {
        "Parco-Frame-Index": str(idx),
        "Parco-Outside-Domain": str(values.outside),
        **observation_headers(residual, values.center),
    }
    if fmt == "npy":
        return npy_bytes(values.sdf.astype(np.float32)), NPY, headers
    doc = {
        "session_id": session.id,
        "frame_idx": idx,
        "n_points": len(values.sdf),
        "outside_domain": values.outside,
        "sdf": values.sdf.tolist(),
        "center": list(values.center),
        "residual": residual.to_dict(),
    }
    return json_bytes(doc), "application/json", headers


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
        **problem_responses(400, 401, 404, 408, 409, 410, 413, 415, 422, 429, 503),
    },
)
async def query_sdf(
    request: Request,
    work: SessionWorkDep,
    quality: QualityDep,
    format: Annotated[ArrayFormat, Query(description="json (default) or npy")] = "json",
) -> Any:
    """Signed distances (meters, negative inside) of the current window's SDF at query points."""
    s = work.settings
    async with work:
        body = await work.parse(read_points, request, s.max_query_points, s.max_body_bytes, "query points")
        answer, media_type, headers = await work.run(_query, body.points, s.max_query_points, format, quality)
    return Response(answer, media_type=media_type, headers=headers)
