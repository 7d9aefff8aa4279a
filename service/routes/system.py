"""The service itself: ``/v1/model`` (what is loaded, and the limits), ``/healthz``, ``/readyz`` and
``/metrics``."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Response

from parco.service import api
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
    return api.model_info(service, engine)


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
