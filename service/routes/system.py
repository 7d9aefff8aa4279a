"""The service itself: ``/v1/model`` (what is loaded, and the limits), ``/healthz``, ``/readyz`` and
``/metrics``."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Response

from parco.service.errors import Problem, problem_responses
from parco.service.metrics import CONTENT_TYPE
from parco.service.routes.deps import EngineDep, Route, ServiceDep, require_api_key
from parco.service.schemas import Health, ModelInfo, Ready

router = APIRouter(tags=["service"], route_class=Route)


@router.get(
    "/v1/model",
    response_model=ModelInfo,
    dependencies=[Depends(require_api_key)],
    responses=problem_responses(401, 503),
)
async def get_model(service: ServiceDep, engine: EngineDep) -> ModelInfo:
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
        refine_steps=engine.cfg.refine.steps,
        reanchor_m=engine.cfg.reanchor_m,
        opset=m.opset,
        created_at=m.created_at,
        versions=m.versions,
        metrics=m.metrics,
        checkpoint=m.checkpoint,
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


@router.get("/healthz", response_model=Health, responses=problem_responses(503))
async def healthz(service: ServiceDep) -> Health:
    """Liveness: the process answers (503 only if the model failed to load)."""
    if service.load_error is not None:
        raise Problem(503, "model-load-failed", "Model failed to load", service.load_error)
    return Health(status="ok")


@router.get("/readyz", response_model=Ready, responses=problem_responses(503))
async def readyz(service: ServiceDep, engine: EngineDep) -> Ready:
    """Readiness: 200 once the model is loaded, 503 (with Retry-After) until then."""
    return Ready(status="ready", model_id=service.model_id)


@router.get(
    "/metrics",
    response_class=Response,
    responses={
        200: {
            "content": {CONTENT_TYPE: {"schema": {"type": "string"}}},
            "description": "Prometheus text exposition format 0.0.4.",
        }
    },
)
async def metrics(service: ServiceDep) -> Response:
    """Prometheus metrics: requests, stage latencies, frames, sessions, evictions by reason."""
    return Response(service.metrics.render(), media_type=CONTENT_TYPE)
