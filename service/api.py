"""The steps of the API that are not a transport's: what the HTTP routes (``parco.service.routes``) and
the gRPC servicer (``parco.service.grpc``) both do, written once so that the two answer alike.

Each raises ``Problem`` (the HTTP status and slug name the error; the gRPC front-end maps them to status
codes) or one of the engine's typed input errors (``parco.service.errors.from_engine`` maps those):

- ``require_engine``: the loaded engine, 503 ``not-ready`` until it is;
- ``authenticate``: the API key a bearer token names, 401 without one on a server with keys;
- ``mesh_resolution`` / ``sdf_resolution``: a resolution's default and range;
- ``check_frame_idx``: a frame index within ``MAX_FRAME_IDX``;
- ``sensor_pose``: a validated world-from-sensor transform, or None;
- ``create_session``, ``list_sessions``, ``model_info``: whole calls that need no worker;
- ``push_frame``: a frame pushed through a request's ``Work``, counted in the frame metrics;
- ``reconstruct``: the stateless reconstruction and its file (on a worker).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from parco.service.engine import Engine, InvalidSensorPoseError, Quality, Reconstruction, Timings
from parco.service.errors import Problem, unprocessable
from parco.service.keys import Caller, may_list
from parco.service.schemas import FrameAck, ModelInfo, SessionCreate, SessionList
from parco.service.session import Session
from parco.service.settings import Settings
from parco.service.state import Service
from parco.service.work import Work

MAX_FRAME_IDX = 2**53 - 1
"""The largest frame index: every JSON number of a client (a JavaScript double too) holds it exactly, and
at 1,000 frames a second it lasts 285,000 years. Larger ones would make every later real index stale."""


def require_engine(service: Service) -> Engine:
    """The loaded engine; 503 ``not-ready`` (with Retry-After) while it loads or after it failed to."""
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


def authenticate(service: Service, token: str | None, how: str = "'Authorization: Bearer KEY'") -> Caller:
    """The key ``token`` names, or None on an open service; 401 when keys are configured and it names
    none (``how``: what the client should send, in the transport's words)."""
    keys = service.keys
    if not keys:
        return None
    key = None if token is None else keys.identify(token.strip())
    if key is None:
        raise Problem(
            401,
            "unauthorized",
            "Unauthorized",
            f"missing or wrong API key; send {how}",
            headers={"WWW-Authenticate": "Bearer"},
        )
    return key


def check_resolution(name: str, value: int, lo: int, hi: int) -> int:
    if not lo <= value <= hi:
        raise unprocessable("invalid-resolution", f"{name} must be in [{lo}, {hi}], got {value}")
    return value


def mesh_resolution(settings: Settings, resolution: int | None) -> int:
    """A mesh's resolution: ``default_resolution`` if None, within [min_resolution, max_resolution]."""
    s = settings
    r = s.default_resolution if resolution is None else resolution
    return check_resolution("resolution", r, s.min_resolution, s.max_resolution)


def sdf_resolution(settings: Settings, resolution: int | None) -> int:
    """An SDF grid's resolution: 64 (or max_sdf_resolution if smaller) if None, within
    [min_resolution, max_sdf_resolution]."""
    s = settings
    r = min(64, s.max_sdf_resolution) if resolution is None else resolution
    return check_resolution("resolution", r, s.min_resolution, s.max_sdf_resolution)


def check_frame_idx(frame_idx: int | None) -> int | None:
    """``frame_idx`` if it is None or in [0, MAX_FRAME_IDX] (422 otherwise)."""
    if frame_idx is not None and frame_idx < 0:
        raise unprocessable("invalid-frame-idx", f"frame_idx must be at least 0, got {frame_idx}")
    if frame_idx is not None and frame_idx > MAX_FRAME_IDX:
        raise unprocessable(
            "invalid-frame-idx", f"frame_idx must be at most {MAX_FRAME_IDX} (2^53 - 1), got {frame_idx}"
        )
    return frame_idx


def sensor_pose(pose: Any, where: str) -> np.ndarray | None:
    """``Engine.sensor_pose`` of a pose as it came (a 422 naming ``where`` and the problem), or None."""
    try:
        return Engine.sensor_pose(pose)
    except InvalidSensorPoseError as e:
        raise unprocessable("invalid-sensor-pose", f"{where}: {e}") from None


def create_session(
    service: Service,
    engine: Engine,
    caller: Caller,
    body: SessionCreate,
    pose_field: str = "body field 'sensor_pose'",
) -> Session:
    """A new session owned by ``caller`` with ``body``'s settings (each checked against the model and
    the server's limits before anything is made; ``pose_field`` names the pose in errors)."""
    s = service.settings
    if body.window is not None and body.window > engine.window:
        raise unprocessable(
            "invalid-window", f"window must be in [1, {engine.window}] (the model's T), got {body.window}"
        )
    ttl = s.idle_ttl_s if body.idle_ttl_s is None else body.idle_ttl_s
    if ttl > s.max_idle_ttl_s:
        raise unprocessable(
            "invalid-idle-ttl",
            f"idle_ttl_s must be at most {s.max_idle_ttl_s:g} (max_idle_ttl_s), got {ttl:g}",
        )
    pose = sensor_pose(body.sensor_pose, pose_field)
    stream = engine.stream(body.center, body.window, pose)  # validates the centre (422 via the engine)
    return service.store.create(stream, ttl, owner=None if caller is None else caller.name)


def list_sessions(service: Service, caller: Caller) -> SessionList:
    """Every live session, most recently used first (admin keys, or anyone on an open server: 403)."""
    if not may_list(caller):
        assert caller is not None
        raise Problem(
            403,
            "forbidden",
            "Forbidden",
            f"listing sessions needs an admin key; {caller.name!r} is a {caller.role} key",
        )
    return SessionList(sessions=service.store.sessions(), max_sessions=service.settings.max_sessions)


def model_info(service: Service, engine: Engine) -> ModelInfo:
    """The loaded model's manifest summary and the service's limits."""
    m, f, s = engine.manifest, engine.frame, service.settings
    lo, hi = f.world_bounds()
    return ModelInfo(
        model_id=service.model_id,
        method=m.method,
        window=m.window,
        points_per_frame=m.points_per_frame,
        code_dim=m.code_dim,
        frame=f.to_dict(),
        domain_world={"min": lo.tolist(), "max": hi.tolist()},
        anchor=engine.anchor_mode,
        residual_alarm_mm=engine.cfg.residual_alarm_mm,
        residual_p90_alarm_mm=engine.cfg.residual_p90_alarm_mm,
        volume_alarm=engine.cfg.volume_alarm,
        refine_steps=engine.cfg.refine.steps,
        refine_reference_points=engine.cfg.refine.reference_points,
        refine_guard_resolution=engine.cfg.refine.guard_resolution,
        refine_fallback_steps=list(engine.cfg.refine.shorter_steps),
        refine_open_ratio=engine.cfg.refine.open_ratio,
        refine_window_below=engine.window_below,
        rescale_outside=[float(v) for v in engine.cfg.rescale.outside],
        band_size_m=engine.band_size_m,
        scale_reference=engine.scale_reference,
        scale_bounds=list(engine.scale_bounds),
        scale_dead_zone=list(engine.scale_dead_zone),
        scale_power=engine.scale_power,
        views=engine.default_quality.views,
        blend=engine.default_quality.blend,
        reanchor_m=engine.cfg.reanchor_m,
        opset=m.opset,
        created_at=m.created_at,
        versions=m.versions,
        metrics=m.metrics,
        checkpoint=m.checkpoint,
        companion=None
        if engine.companion is None
        else {"method": engine.companion.manifest.method, "checkpoint": engine.companion.manifest.checkpoint},
        limits={
            "min_points": engine.min_points,
            "max_points": min(s.max_points, engine.max_points),
            "max_query_points": s.max_query_points,
            "max_body_bytes": s.max_body_bytes,
            "min_resolution": s.min_resolution,
            "max_resolution": s.max_resolution,
            "max_sdf_resolution": s.max_sdf_resolution,
            "default_resolution": s.default_resolution,
            "max_sessions": s.max_sessions,
            "idle_ttl_s": s.idle_ttl_s,
            "max_idle_ttl_s": s.max_idle_ttl_s,
            "max_lifetime_s": s.max_lifetime_s,
        },
    )


async def push_frame(
    work: Work, points: np.ndarray, frame_idx: int | None, sensor_pose: np.ndarray | None
) -> tuple[FrameAck, bool]:
    """One cloud into ``work``'s session (``Session.push``): (the answer, whether it was replayed),
    counted in ``parco_frames_total`` by result. Inside the caller's ``async with work`` when it read a
    body first."""
    frames = work.service.metrics.frames
    try:
        ack, replayed = await work.run(
            Session.push, points, check_frame_idx(frame_idx), sensor_pose, work.settings.max_points
        )
    except Problem as e:
        frames.inc(result="stale" if e.status == 409 else "rejected")
        raise
    frames.inc(result="replayed" if replayed else "accepted")
    return ack, replayed


def reconstruct(
    engine: Engine,
    clouds: list[Any],
    center: Any,
    sensor_pose: np.ndarray | None,
    resolution: int,
    method: str,
    fmt: str,
    max_points: int,
    quality: Quality | None = None,
    *,
    timings: Timings,
) -> tuple[Reconstruction, bytes]:
    """A window's surface (newest frame) at ``quality`` and its file in ``fmt`` (on a worker:
    ``Work.run``)."""
    rec = engine.reconstruct(
        clouds,
        center,
        resolution,
        method,
        sensor_pose=sensor_pose,
        max_points=max_points,
        timings=timings,
        quality=quality,
    )
    return rec, rec.file(fmt, timings)


__all__ = [
    "MAX_FRAME_IDX",
    "authenticate",
    "check_frame_idx",
    "check_resolution",
    "create_session",
    "list_sessions",
    "mesh_resolution",
    "model_info",
    "push_frame",
    "reconstruct",
    "require_engine",
    "sdf_resolution",
    "sensor_pose",
]
