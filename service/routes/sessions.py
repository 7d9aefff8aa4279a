"""``/v1/sessions``: create, inspect, delete and (admin keys) list streaming sessions.

A session belongs to the API key that created it: to another client key it is 404, exactly as an
unknown id, on every route (``get_session``); admin keys use and list every session. The creation body
is read by the route, after the API key check and bounded (``SESSION_BODY_BYTES``): a declared FastAPI
body would be read, whole, before any dependency runs.
"""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request, Response
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError

from parco.service import api
from parco.service.bodies import JSON, read_body, require_media_type
from parco.service.errors import problem_responses
from parco.service.routes.deps import (
    CallerDep,
    EngineDep,
    Route,
    ServiceDep,
    SessionDep,
    require_api_key,
)
from parco.service.routes.limits import SESSION_BODY_BYTES
from parco.service.schemas import SessionCreate, SessionInfo, SessionList

router = APIRouter(
    prefix="/v1/sessions", tags=["sessions"], dependencies=[Depends(require_api_key)], route_class=Route
)
COMPONENTS = {"SessionCreate": SessionCreate}
"""Models read by the route itself, not as a FastAPI body: ``create_app`` adds them to the OpenAPI
components."""


async def read_session_create(request: Request, max_body_bytes: int) -> SessionCreate:
    """The optional JSON body of ``POST /v1/sessions`` (none: every default)."""
    raw = await read_body(request, min(SESSION_BODY_BYTES, max_body_bytes))
    if not raw.strip(b" \t\r\n"):  # JSON's whitespace only: other bytes are not an empty body
        return SessionCreate()
    require_media_type(request, (JSON,))
    try:
        return SessionCreate.model_validate_json(raw)
    except ValidationError as e:  # the same problems as FastAPI's own body validation
        errors = [{**err, "loc": ("body", *err["loc"]), "input": None} for err in e.errors()]
        raise RequestValidationError(errors) from None


@router.post(
    "",
    status_code=201,
    response_model=SessionInfo,
    openapi_extra={
        "requestBody": {
            "required": False,
            "description": "The session's settings, every field optional (no body: every default).",
            "content": {JSON: {"schema": {"$ref": "#/components/schemas/SessionCreate"}}},
        }
    },
    responses=problem_responses(400, 401, 408, 413, 415, 422, 503),
)
async def create_session(
    request: Request, service: ServiceDep, engine: EngineDep, caller: CallerDep, response: Response
) -> SessionInfo:
    """Create a session: a sliding window of the last `window` frames' codes, centred at `center`."""
    s = service.settings
    body = await read_session_create(request, s.max_body_bytes)
    session = api.create_session(service, engine, caller, body)
    response.headers["Location"] = f"/v1/sessions/{session.id}"
    return session.info(s.max_lifetime_s, service.model_id)


@router.get("/{session_id}", response_model=SessionInfo, responses=problem_responses(401, 404, 410, 503))
async def get_session_info(service: ServiceDep, session: SessionDep) -> SessionInfo:
    """A session's window, frames, times and model (reading it does not count as activity)."""
    return session.info(service.settings.max_lifetime_s, service.model_id)


@router.delete(
    "/{session_id}", status_code=204, response_class=Response, responses=problem_responses(401, 404, 503)
)
async def delete_session(service: ServiceDep, caller: CallerDep, session_id: str) -> Response:
    """End a session now (idempotent: deleting an ended session is 204 too; it then answers 410)."""
    service.store.delete(session_id, caller)
    return Response(status_code=204)


@router.get("", response_model=SessionList, responses=problem_responses(401, 403, 503))
async def list_sessions(service: ServiceDep, caller: CallerDep) -> SessionList:
    """Every live session with its owner, most recently used first (admin keys only: 403 otherwise)."""
    return api.list_sessions(service, caller)
