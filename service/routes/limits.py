"""The limits the server enforces, written into its OpenAPI schema: they come from the settings and the
loaded model, so ``create_app`` adds them to the generated schema (``document_limits``) and
``/openapi.json`` states the running server's resolutions, window, point counts, body size, frame
indices and session lifetimes (the checks themselves stay where the requests are handled).
"""

from __future__ import annotations

import copy
from typing import Any

from parco.service.api import MAX_FRAME_IDX
from parco.service.bodies import JSON
from parco.service.engine import Engine
from parco.service.settings import Settings

SESSION_BODY_BYTES = 64 * 1024
"""The largest ``POST /v1/sessions`` body: a session's settings (a centre, a pose, two numbers) take
under 2 KiB, so more is refused (413) before it is read."""

SESSIONS = "/v1/sessions"
SESSION = "/v1/sessions/{session_id}"


def _operation(schema: dict, path: str, method: str) -> dict:
    return schema.get("paths", {}).get(path, {}).get(method, {})


def _query(op: dict, name: str, **limits: Any) -> None:
    """An optional integer query parameter's schema as what can be sent (an integer, not null), with its
    range and default."""
    for p in op.get("parameters", []):
        if p.get("in") == "query" and p.get("name") == name:
            schema = p.get("schema", {})
            branch = next((b for b in schema.get("anyOf", [schema]) if b.get("type") == "integer"), {})
            kept = {k: v for k, v in schema.items() if k in ("title", "description")}
            extra = {k: v for k, v in limits.items() if v is not None}
            p["schema"] = {**branch, "type": "integer", **extra, **kept}


def _json_schema(doc: dict, op: dict) -> dict:
    """The JSON body schema of an operation (a component's, if it refers to one)."""
    schema = op.get("requestBody", {}).get("content", {}).get(JSON, {}).get("schema", {})
    ref = schema.get("$ref", "")
    if ref.startswith("#/components/schemas/"):
        return doc.get("components", {}).get("schemas", {}).get(ref.rsplit("/", 1)[1], {})
    return schema


def _items(array: dict, lo: int, hi: int | None) -> None:
    array["minItems"] = lo
    if hi is not None:
        array["maxItems"] = hi


def _body_size(op: dict, max_body_bytes: int) -> None:
    body = op.get("requestBody")
    if body is not None:
        text = body.get("description", "").rstrip()
        body["description"] = f"{text} At most {max_body_bytes} bytes (413 beyond).".lstrip()


def _number(prop: dict, **limits: Any) -> None:
    """``limits`` on the non-null branch of an optional property (or on the property itself)."""
    for branch in prop.get("anyOf", [prop]):
        if branch.get("type") in ("integer", "number"):
            branch.update({k: v for k, v in limits.items() if v is not None})


def document_limits(schema: dict, settings: Settings, engine: Engine | None) -> dict:
    """A copy of the generated ``schema`` with every enforced limit stated (the window length and the
    model's point minimum only once ``engine`` is loaded)."""
    doc, s = copy.deepcopy(schema), settings
    window = None if engine is None else engine.window
    min_points = s.min_points if engine is None else engine.min_points
    max_points = s.max_points if engine is None else min(s.max_points, engine.max_points)
    mesh = {"minimum": s.min_resolution, "maximum": s.max_resolution, "default": s.default_resolution}

    _query(_operation(doc, f"{SESSION}/mesh", "get"), "resolution", **mesh)
    _query(_operation(doc, "/v1/reconstruct", "post"), "resolution", **mesh)
    _query(
        _operation(doc, f"{SESSION}/sdf", "get"),
        "resolution",
        minimum=s.min_resolution,
        maximum=s.max_sdf_resolution,
        default=min(64, s.max_sdf_resolution),
    )

    frames = _operation(doc, f"{SESSION}/frames", "post")
    _query(frames, "frame_idx")
    props = _json_schema(doc, frames).get("properties", {})
    _items(props.get("points", {}), min_points, max_points)
    _number(props.get("frame_idx", {}), maximum=MAX_FRAME_IDX)

    query = _json_schema(doc, _operation(doc, f"{SESSION}/sdf", "post")).get("properties", {})
    _items(query.get("points", {}), 1, s.max_query_points)

    for form in _json_schema(doc, _operation(doc, "/v1/reconstruct", "post")).get("oneOf", []):
        clouds = form if form.get("type") == "array" else form.get("properties", {}).get("clouds", {})
        _items(clouds, 1, window)
        _items(clouds.get("items", {}), min_points, max_points)

    create = _json_schema(doc, _operation(doc, SESSIONS, "post")).get("properties", {})
    _number(create.get("window", {}), maximum=window)
    _number(create.get("idle_ttl_s", {}), maximum=s.max_idle_ttl_s)

    for path, methods in doc.get("paths", {}).items():
        for op in methods.values():
            _body_size(
                op, min(s.max_body_bytes, SESSION_BODY_BYTES) if path == SESSIONS else s.max_body_bytes
            )
    return doc


__all__ = ["MAX_FRAME_IDX", "SESSION_BODY_BYTES", "document_limits"]
