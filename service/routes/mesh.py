"""``/v1/sessions/{id}/mesh``: the surface of a session's current window as GLB, PLY or OBJ bytes.

The facts of the mesh travel in headers (the body is the file): ``Parco-Frame-Index`` (the newest
frame it reflects), ``Parco-Empty``, ``Parco-Genus``, ``Parco-Components``, ``Parco-Watertight``,
``Parco-Vertices``, ``Parco-Faces``, ``Parco-Resolution``, ``Parco-Method`` and ``Server-Timing``, and
how well the surface explains what was seen (``OBSERVATION_HEADERS``, on the SDF routes too):
``Parco-Observation-Residual-Mm`` / ``-P90-Mm`` (|SDF| at the newest frame's points),
``Parco-Observation-Fit`` and ``Parco-Domain-Center``.
A field without a zero crossing is not an error: 200 with a valid empty file and ``Parco-Empty: true``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Annotated

from fastapi import APIRouter, Depends, Query, Response

from parco.service.engine import Reconstruction, Residual, Timings
from parco.service.errors import problem_responses
from parco.service.routes.deps import (
    MESH_TYPES,
    MeshFormat,
    MeshResolution,
    Method,
    QualityDep,
    Route,
    SessionDep,
    SessionWorkDep,
    require_api_key,
)
from parco.service.session import Session

router = APIRouter(
    prefix="/v1/sessions", tags=["mesh"], dependencies=[Depends(require_api_key)], route_class=Route
)

OBSERVATION_HEADERS = {
    "Parco-Observation-Residual-Mm": "Median |SDF| (mm, 3 decimals) at the newest frame's points in the "
    "domain: how well the surface explains what was seen.",
    "Parco-Observation-Residual-P90-Mm": "90th percentile of the same (mm).",
    "Parco-Observation-Residual-Feedforward-Mm": "The median before test-time refinement (mm; absent when "
    "the server does not refine).",
    "Parco-Refinement": "What test-time refinement did: off, applied, shortened (the full refinement changed "
    "the surface's genus or components, a shorter one did not) or reverted (every stretch changed them, "
    "so the feed-forward surface is served).",
    "Parco-View": "Which test-time view was served (0: the window as sent; the server's views setting).",
    "Parco-Blend": "How many test-time views the surface averages (1: the served view alone; the server's "
    "blend setting or the request's blend, where the views agree on the topology).",
    "Parco-Views": "How many test-time views were refined to choose from (the server's views setting or "
    "the request's views).",
    "Parco-Refine-Frames": "How many frames' points the refinement fitted: 1 (the newest frame), more when "
    "the newest had fewer than the server's refine_window_below points and the window's older frames lent "
    "theirs; 0 when nothing was refined.",
    "Parco-Scale": "The scale s the window was served at: 1 as sent; above 1 the network saw the window s "
    "times smaller, below 1 larger (a model's scale frame, or the server's rescale_outside for a band far "
    "larger than the trained ones); the surface is in the window's own metres either way.",
    "Parco-Companion": "Whether the companion model's surface (the server's companion_model) was averaged "
    "in: off, blended, or declined (the topologies differed, or the mean changed it or left the points); "
    "with the server's companion_views, chosen (the served view is the companion's), blended or declined.",
    "Parco-Observation-Surface-Variation": "Median surface variation of the newest frame's points (4 "
    "decimals): near 0 when they sample a surface, about 0.2 and more when they fill a volume.",
    "Parco-Observation-Fit": "false when a residual exceeds the server's alarms (residual_alarm_mm, "
    "residual_p90_alarm_mm) or the newest cloud fills a volume (surface variation above volume_alarm): "
    "e.g. a cloud that is not a band; else true.",
    "Parco-Domain-Center": "x,y,z meters: the centre of the model domain used (it follows the band for "
    "canonical models unless a centre was given).",
}


def observation_headers(residual: Residual | None, center: Sequence[float] | None) -> dict[str, str]:
    """``OBSERVATION_HEADERS`` of a residual and a domain centre (those that are known)."""
    headers = {}
    if residual is not None:
        headers["Parco-Observation-Residual-Mm"] = f"{residual.median_mm:.3f}"
        headers["Parco-Observation-Residual-P90-Mm"] = f"{residual.p90_mm:.3f}"
        if residual.feedforward_median_mm is not None:
            headers["Parco-Observation-Residual-Feedforward-Mm"] = f"{residual.feedforward_median_mm:.3f}"
        if residual.surface_variation is not None:
            headers["Parco-Observation-Surface-Variation"] = f"{residual.surface_variation:.4f}"
        headers["Parco-Observation-Fit"] = str(bool(residual.fits)).lower()
        headers["Parco-Refinement"] = residual.refinement
        headers["Parco-View"] = str(int(residual.view))
        headers["Parco-Blend"] = str(int(residual.blend))
        headers["Parco-Views"] = str(int(residual.views))
        headers["Parco-Refine-Frames"] = str(int(residual.refine_frames))
        headers["Parco-Scale"] = f"{residual.scale:g}"
        headers["Parco-Companion"] = residual.companion
    if center is not None:
        headers["Parco-Domain-Center"] = ",".join(repr(float(v)) for v in center)
    return headers


def header_docs(headers: dict[str, str]) -> dict[str, dict]:
    """OpenAPI ``headers`` entries from name -> description."""
    return {k: {"description": v, "schema": {"type": "string"}} for k, v in headers.items()}


MESH_HEADERS = {
    "Parco-Frame-Index": "Newest frame of the window the mesh reflects (absent for /v1/reconstruct).",
    "Parco-Empty": "true when the field has no zero crossing (the body is then a valid empty file).",
    "Parco-Genus": "Total genus over components (1 for an intact band).",
    "Parco-Components": "Connected components.",
    "Parco-Watertight": "true when every edge is shared by exactly two faces.",
    "Parco-Vertices": "Vertex count.",
    "Parco-Faces": "Triangle count.",
    "Parco-Resolution": "Lattice points per axis used.",
    "Parco-Method": "sparse (narrow band) or dense.",
    "Server-Timing": "Seconds per stage as name;dur=milliseconds.",
    **OBSERVATION_HEADERS,
}


def mesh_openapi(statuses: tuple[int, ...]) -> dict:
    """``responses=`` for a mesh body: the three media types, the headers, and the problems."""
    return {
        200: {
            "description": "The mesh file, world meters, vertex normals from the SDF gradient.",
            "content": {mt: {"schema": {"type": "string", "format": "binary"}} for mt in MESH_TYPES.values()},
            "headers": header_docs(MESH_HEADERS),
        },
        **problem_responses(*statuses),
    }


def mesh_response(
    rec: Reconstruction,
    data: bytes,
    fmt: str,
    timings: Timings,
    name: str,
    frame_idx: int | None = None,
) -> Response:
    """The file with its facts in headers (``MESH_HEADERS``); ``timings`` is the request's record."""
    topo = rec.topology
    headers = {
        "Parco-Empty": str(rec.is_empty).lower(),
        "Parco-Genus": str(topo.genus),
        "Parco-Components": str(topo.components),
        "Parco-Watertight": str(topo.watertight).lower(),
        "Parco-Vertices": str(topo.n_vertices),
        "Parco-Faces": str(topo.n_faces),
        "Parco-Resolution": str(rec.stats.resolution),
        "Parco-Method": rec.stats.method,
        "Server-Timing": timings.header(),
        "Content-Disposition": f'attachment; filename="{name}.{fmt}"',
        **observation_headers(rec.residual, rec.center),
    }
    if frame_idx is not None:
        headers["Parco-Frame-Index"] = str(frame_idx)
    return Response(data, media_type=MESH_TYPES[fmt], headers=headers)


@router.get(
    "/{session_id}/mesh", response_class=Response, responses=mesh_openapi((401, 404, 409, 410, 422, 429, 503))
)
async def get_mesh(
    work: SessionWorkDep,
    session: SessionDep,
    resolution: MeshResolution,
    quality: QualityDep,
    format: Annotated[MeshFormat, Query(description="glb (model/gltf-binary), ply or obj")] = "glb",
    method: Annotated[Method, Query(description="sparse narrow band (fast) or dense")] = "sparse",
) -> Response:
    """The surface of the session's current window (world meters) as GLB, PLY or OBJ."""
    rec, data, idx = await work.run(Session.mesh, resolution, method, format, quality)
    return mesh_response(rec, data, format, work.timings, f"session-{session.id}-frame-{idx}", idx)
