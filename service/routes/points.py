"""``/v1/sessions/{id}/points``: the newest frame's points as the model saw them, in world meters.

That is the cloud after the engine prepared it (``PreparedFrame.points``: the points inside the model
domain, resampled to the model's trained count, in model units around the window's centre), mapped back
to the world: what the surface is fitted to and its observation residual measured at. The live viewer
draws it over the mesh. ``.npy`` (float32 (N, 3)) by default, or JSON ``{"frame_idx", "points"}``; 409
before the first frame.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query, Response
from pydantic import BaseModel, Field

from parco.service.engine import Timings
from parco.service.errors import problem_responses
from parco.service.routes.deps import Route, SessionWorkDep, require_api_key
from parco.service.routes.sdf import NPY, Answer, json_bytes, npy_bytes
from parco.service.session import Session

router = APIRouter(
    prefix="/v1/sessions", tags=["points"], dependencies=[Depends(require_api_key)], route_class=Route
)


class ObservedPoints(BaseModel):
    """The newest frame's points as the model saw them (``format=json``)."""

    frame_idx: int = Field(description="The frame the points are of (the session's newest).")
    points: list[list[float]] = Field(
        description="(N, 3) world meters: the frame's points inside the model "
        "domain, at the model's trained count."
    )


def _points(session: Session, fmt: str, *, timings: Timings) -> Answer:
    """The session's newest observed points as a response (on the worker)."""
    points, idx = session.observed_points(timings=timings)
    headers = {"Parco-Frame-Index": str(idx), "Parco-Points": str(len(points))}
    if fmt == "npy":
        return npy_bytes(points), NPY, headers
    return json_bytes({"frame_idx": idx, "points": points.tolist()}), "application/json", headers


@router.get(
    "/{session_id}/points",
    response_model=ObservedPoints,
    responses={
        200: {
            "description": "npy: (N, 3) float32 world meters. json: an ObservedPoints object.",
            "content": {NPY: {"schema": {"type": "string", "format": "binary"}}},
            "headers": {
                "Parco-Frame-Index": {
                    "schema": {"type": "string"},
                    "description": "the frame the points are of",
                },
                "Parco-Points": {"schema": {"type": "string"}, "description": "N"},
                "Server-Timing": {"schema": {"type": "string"}, "description": "seconds per stage"},
            },
        },
        **problem_responses(401, 404, 409, 410, 422, 429, 503),
    },
)
async def get_points(
    work: SessionWorkDep,
    format: Annotated[Literal["npy", "json"], Query(description="npy (default) or json")] = "npy",
) -> Any:
    """The newest frame's points as the model saw them (world meters): what the surface is fitted to."""
    body, media_type, headers = await work.run(_points, format)
    return Response(body, media_type=media_type, headers={**headers, "Server-Timing": work.timings.header()})


__all__ = ["ObservedPoints", "router"]
