"""The pages a person opens in a browser: ``/docs`` (Swagger UI) and ``/viewer`` (a live 3D view of a
session), both served from this package alone (``static/``, mounted at ``/static`` by the app), so they
work on a network without the internet.

Swagger UI comes from the ``swagger-ui-dist`` npm package and the viewer's three.js from ``three``,
vendored at pinned versions under ``static/vendor/`` (``static/vendor.py`` updates them; ``VENDOR.json``
says which, and the pages find their folders through it). The viewer itself is
``static/viewer/index.html`` and its module ``viewer.js``: it reads ``?session=ID``, renders the session's
GLB mesh with the newest observed points over it and follows ``/v1/sessions/{id}/events``. The pages
use relative URLs only, so they also work behind a proxy that serves the service under a path prefix.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

from parco.service.routes.deps import Route

STATIC = Path(__file__).resolve().parents[1] / "static"
"""The package's static files: the vendored packages and the viewer (package data of parco.service)."""
STATIC_URL = "/static"
"""Where the app mounts ``STATIC``."""

router = APIRouter(tags=["pages"], route_class=Route)


def static_files() -> StaticFiles:
    """The app's ``/static`` mount: the files under ``STATIC`` (no directory listings)."""
    return StaticFiles(directory=STATIC)


@functools.cache
def vendored() -> dict[str, str]:
    """npm package name -> its vendored folder under ``STATIC`` ("vendor/three@0.187.0")."""
    doc = json.loads((STATIC / "vendor" / "VENDOR.json").read_text())
    return {p["name"]: f"vendor/{p['folder']}" for p in doc["packages"]}


def asset(request: Request, package: str, file: str) -> str:
    """The URL path of a vendored package's file, under the app's root path."""
    root = request.scope.get("root_path", "").rstrip("/")
    return f"{root}{STATIC_URL}/{vendored()[package]}/{file}"


@router.get("/docs", include_in_schema=False)
async def swagger_ui(request: Request) -> HTMLResponse:
    """Swagger UI on this server's OpenAPI document, from the vendored swagger-ui-dist."""
    root = request.scope.get("root_path", "").rstrip("/")
    return get_swagger_ui_html(
        openapi_url=root + (request.app.openapi_url or "/openapi.json"),
        title=f"{request.app.title} - Swagger UI",
        swagger_js_url=asset(request, "swagger-ui-dist", "swagger-ui-bundle.js"),
        swagger_css_url=asset(request, "swagger-ui-dist", "swagger-ui.css"),
        swagger_favicon_url=asset(request, "swagger-ui-dist", "favicon-32x32.png"),
        swagger_ui_parameters={"validatorUrl": None},  # no badge fetched from validator.swagger.io
    )


@functools.cache
def viewer_html() -> str:
    """The viewer page with its vendored folders filled in (relative to ``/viewer``)."""
    page = (STATIC / "viewer" / "index.html").read_text()
    return page.replace("{{three}}", f"static/{vendored()['three']}")


@router.get("/viewer", include_in_schema=False)
async def viewer() -> HTMLResponse:
    """The live viewer: ``/viewer?session=ID`` follows that session; without one it asks for an id."""
    return HTMLResponse(viewer_html(), headers={"Cache-Control": "no-cache"})


__all__ = ["STATIC", "STATIC_URL", "asset", "router", "static_files", "vendored", "viewer_html"]
