"""``/v1/sessions/{id}/frames``: push one partial point cloud into a session's window.

Frames are ordered by ``frame_idx``: a new, larger index is encoded and appended (the oldest code drops
out at T); a repeat of a frame still in the window with the same points (a retry) replays its original
response (``Parco-Replayed: true``) and changes nothing, with other points it is refused with 409
``frame-conflict``; an older index is refused with 409 ``stale-frame``. Neither changes anything.
Without an index the server numbers the frame ``last + 1``.

A frame may come in a sensor's frame: its ``sensor_pose`` (JSON field, or the query parameter for any
body) overrides the session's default. A bad pose is refused with 422 before any encoding (one in the
query string before the body is read), and the session is left as it was.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request, Response

from parco.service import api
from parco.service.api import MAX_FRAME_IDX
from parco.service.bodies import openapi_points_body, read_points
from parco.service.errors import Problem, problem_responses, unprocessable
from parco.service.routes.deps import (
    FrameWorkDep,
    Route,
    SensorPoseQuery,
    require_api_key,
    resolve_sensor_pose,
)
from parco.service.schemas import FrameAck

router = APIRouter(
    prefix="/v1/sessions", tags=["frames"], dependencies=[Depends(require_api_key)], route_class=Route
)


@router.post(
    "/{session_id}/frames",
    response_model=FrameAck,
    openapi_extra=openapi_points_body(sensor_pose=True),
    responses={
        200: {
            "description": "The frame was added (or replayed: header Parco-Replayed: true).",
            "headers": {
                "Parco-Replayed": {
                    "schema": {"type": "string"},
                    "description": "true on a repeated frame_idx",
                }
            },
        },
        **problem_responses(400, 401, 404, 408, 409, 410, 413, 415, 422, 429, 503),
    },
)
async def push_frame(
    request: Request,
    response: Response,
    work: FrameWorkDep,
    sensor_pose: SensorPoseQuery,
    frame_idx: Annotated[
        int | None,
        Query(
            ge=0,
            le=MAX_FRAME_IDX,
            description="Frame index for binary bodies (JSON bodies may carry it too); default: last + 1.",
        ),
    ] = None,
) -> FrameAck:
    """Push one partial point cloud (N x 3, world meters) into the session's window."""
    s = work.settings
    async with work:
        try:
            body = await work.parse(
                read_points,
                request,
                s.max_points,
                s.max_body_bytes,
                json_fields=("points", "frame_idx", "sensor_pose"),
            )
            api.check_frame_idx(body.frame_idx)
            if body.frame_idx is not None and frame_idx is not None and body.frame_idx != frame_idx:
                raise unprocessable(
                    "invalid-frame-idx",
                    f"frame_idx is {body.frame_idx} in the body but {frame_idx} in the query string",
                )
            pose = resolve_sensor_pose(sensor_pose, body.sensor_pose)
        except Problem:
            work.service.metrics.frames.inc(result="rejected")
            raise
        idx = body.frame_idx if body.frame_idx is not None else frame_idx
        ack, replayed = await api.push_frame(work, body.points, idx, pose)
    response.headers["Parco-Replayed"] = "true" if replayed else "false"
    return ack
