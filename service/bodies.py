"""Request bodies -> numpy: point clouds (JSON, .npy, raw float32, PLY) and windows of clouds (JSON, .npz).

The body is read as a stream with its limits enforced on the way in: ``Content-Length`` first (413
before a byte is read), then the running size, and for ``.npy`` the array header (shape and dtype
checked, 413 on too many rows, before the data arrives). Parsing turns every defect of the transport
into a ``Problem`` whose message names it: 400 for a body that is not the format it claims, 422 for a
JSON document of the wrong structure, 413 for too large a body, 415 for an unknown content type. What
the arrays hold (their shape, NaN / Inf, the point counts) is the engine's to check, once, where it
uses them (``Engine.validate_points``).

Body formats of one cloud (N x 3, world meters)::

    application/json          {"points": [[x, y, z], ...], "frame_idx": 17, "sensor_pose": [[...], ...]}
                              (frame_idx and, where a route takes it, a 4x4 sensor_pose optional)
    application/x-npy         a .npy file: float32 or float64, shape (N, 3)
    application/octet-stream  raw little-endian float32 x, y, z triples (12 bytes per point)
    application/ply, model/ply  a PLY file (ASCII or binary); its vertices are the points

Body formats of a window of clouds (oldest first)::

    application/json          [cloud, cloud, ...] or
                              {"clouds": [cloud, ...], "center": [x, y, z], "sensor_pose": [[...], ...]}
    application/x-npz         an .npz of (N_i, 3) float arrays in archive order (``np.savez(f, *clouds)``);
                              optional arrays named "center" (3,) and "sensor_pose" (4, 4) are the
                              centre and the world-from-sensor transform, not clouds

A ``sensor_pose`` is passed on as it came (the routes validate it with ``Engine.sensor_pose``).
"""

from __future__ import annotations

import functools
import io
import json
import zipfile
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from fastapi import Request
from parco.service.errors import bad_request, too_large, unprocessable, unsupported_media_type

NPY = "application/x-npy"
NPZ = "application/x-npz"
RAW = "application/octet-stream"
JSON = "application/json"
PLY = ("application/ply", "model/ply")
POINT_TYPES = (JSON, NPY, RAW, *PLY)
WINDOW_TYPES = (JSON, NPZ)
_NPY_MAGIC = b"\x93NUMPY"
Runner = Callable[[Callable[[], Any]], Awaitable[Any]]
"""Runs a parse on a worker thread (``WorkerPool.run``): a large JSON or PLY body takes a while."""


def _too_many(what: str) -> str:
    return "too-many-" + what.replace(" ", "-")


def media_type(request: Request) -> str:
    """The Content-Type without parameters, lower case ('' when absent)."""
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


def require_media_type(request: Request, accepted: tuple[str, ...]) -> str:
    mt = media_type(request)
    if mt not in accepted:
        got = f"Content-Type {mt!r}" if mt else "no Content-Type"
        raise unsupported_media_type(f"{got}; this endpoint accepts {', '.join(accepted)}")
    return mt


class NpyHeaderGuard:
    """Checks a .npy body's header as soon as it has arrived: dtype, (N, 3) shape and N <= max_rows."""

    def __init__(self, max_rows: int, what: str = "points"):
        self.max_rows, self.what, self.done = max_rows, what, False

    def __call__(self, head: bytes | bytearray) -> None:
        if self.done or len(head) < 12:
            return
        if bytes(head[:6]) != _NPY_MAGIC:
            raise bad_request("malformed-npy", "the body is not a .npy file (missing the \\x93NUMPY magic)")
        major = head[6]
        size = (
            10 + int.from_bytes(head[8:10], "little")
            if major == 1
            else 12 + int.from_bytes(head[8:12], "little")
        )
        if len(head) < size:
            return
        self.done = True
        shape, dtype = npy_header(bytes(head[:size]))
        check_npy(shape, dtype, self.max_rows, self.what)


def npy_header(head: bytes) -> tuple[tuple[int, ...], np.dtype]:
    f = io.BytesIO(head)
    try:
        version = np.lib.format.read_magic(f)
        read = (
            np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        )
        shape, _, dtype = read(f)
    except (ValueError, OSError) as e:
        raise bad_request("malformed-npy", f"the .npy header cannot be read: {e}") from None
    return tuple(shape), dtype


def check_npy(shape: tuple[int, ...], dtype: np.dtype, max_rows: int, what: str = "points") -> None:
    if dtype.kind != "f" or dtype.itemsize not in (4, 8):
        raise unprocessable("invalid-dtype", f".npy dtype must be float32 or float64, got {dtype}")
    if len(shape) != 2 or shape[1] != 3:
        raise unprocessable("invalid-shape", f"{what} must have shape (N, 3), got {shape}")
    if shape[0] > max_rows:
        raise too_large(
            _too_many(what), f"{shape[0]} {what} in the .npy header; at most {max_rows} are accepted"
        )


async def read_body(
    request: Request,
    limit: int,
    guard: Any = None,
    row_bytes: int = 0,
    max_rows: int = 0,
    what: str = "points",
) -> bytes:
    """The whole body, refusing (413) a declared or actual size over ``limit`` before storing it.

    ``row_bytes``/``max_rows``: a fixed-size-row format (raw float32) whose point count is the size over
    ``row_bytes``; ``guard(prefix)`` sees the body as it grows (the .npy header check).
    """
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            n = int(declared)
        except ValueError:
            raise bad_request("malformed-headers", f"Content-Length {declared!r} is not a number") from None
        if n > limit:
            raise too_large("body-too-large", f"the body is {n} bytes; at most {limit} bytes are accepted")
        if row_bytes and n // row_bytes > max_rows:
            raise too_large(
                _too_many(what),
                f"the body holds {n // row_bytes} {what} ({n} bytes); at most {max_rows} are accepted",
            )
    buf = bytearray()
    async for chunk in request.stream():
        buf += chunk
        if len(buf) > limit:
            raise too_large("body-too-large", f"the body exceeds {limit} bytes (max_body_bytes)")
        if row_bytes and len(buf) // row_bytes > max_rows:
            raise too_large(_too_many(what), f"the body holds more than {max_rows} {what}")
        if guard is not None:
            guard(buf)
    return bytes(buf)


def _as_points(value: Any, what: str) -> np.ndarray:
    if isinstance(value, list) and not value:
        return np.zeros((0, 3))
    if isinstance(value, list) and value and not isinstance(value[0], list):
        raise unprocessable("invalid-shape", f"{what} must be an array of [x, y, z] triples")
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise unprocessable(
            "invalid-points", f"{what} must be an array of [x, y, z] numbers (same length each)"
        ) from None


def _json(body: bytes) -> Any:
    if not body:
        raise bad_request("malformed-json", "the body is empty; expected a JSON document")
    try:
        return json.loads(body)
    except (ValueError, UnicodeDecodeError) as e:
        raise bad_request("malformed-json", f"the body is not valid JSON: {e}") from None


def parse_npy(body: bytes, max_rows: int, what: str = "points") -> np.ndarray:
    NpyHeaderGuard(max_rows, what)(body)
    try:
        a = np.load(io.BytesIO(body), allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise bad_request("malformed-npy", f"the body is not a readable .npy file: {e}") from None
    if not isinstance(a, np.ndarray):
        raise bad_request("malformed-npy", "the body is not a single .npy array")
    check_npy(a.shape, a.dtype, max_rows, what)
    return a


def parse_raw(body: bytes) -> np.ndarray:
    if len(body) % 12:
        raise bad_request(
            "malformed-raw",
            f"a raw float32 body of {len(body)} bytes is not a whole number of "
            "x, y, z triples (12 bytes each)",
        )
    return np.frombuffer(body, dtype="<f4").reshape(-1, 3)


def parse_ply(body: bytes) -> np.ndarray:
    import trimesh

    try:
        loaded = trimesh.load(io.BytesIO(body), file_type="ply", process=False)
        v = np.asarray(loaded.vertices, dtype=np.float64)
    except Exception as e:  # trimesh raises many types for a bad file
        raise bad_request("malformed-ply", f"the body is not a readable PLY file: {e}") from None
    return v.reshape(-1, 3) if v.size else np.zeros((0, 3))


@dataclass
class PointsBody:
    """One parsed cloud."""

    points: np.ndarray
    """float32 or float64 meters as parsed (the engine checks that they are a finite (N, 3), within the
    limits)."""
    frame_idx: int | None
    """From a JSON body's "frame_idx" (binary bodies carry it in the query string)."""
    media_type: str
    """The Content-Type it came as."""
    sensor_pose: Any = None
    """A JSON body's "sensor_pose", unvalidated (binary bodies carry it in the query string)."""


async def read_points(
    request: Request,
    max_points: int,
    max_body_bytes: int,
    what: str = "points",
    json_fields: tuple[str, ...] = ("points",),
    run: Runner | None = None,
) -> PointsBody:
    """Read one cloud in any of ``POINT_TYPES`` (a .npy or raw body of more than ``max_points`` is refused
    before it is read); ``run`` parses it off the event loop."""
    mt = require_media_type(request, POINT_TYPES)
    if mt == NPY:
        body = await read_body(request, max_body_bytes, guard=NpyHeaderGuard(max_points, what))
    elif mt == RAW:
        body = await read_body(request, max_body_bytes, row_bytes=12, max_rows=max_points, what=what)
    else:
        body = await read_body(request, max_body_bytes)
    parse = functools.partial(parse_points, mt, body, max_points, what, json_fields)
    return parse() if run is None else await run(parse)


def parse_points(
    mt: str, body: bytes, max_points: int, what: str = "points", json_fields: tuple[str, ...] = ("points",)
) -> PointsBody:
    """A whole body of media type ``mt`` -> its cloud."""
    if mt == NPY:
        return PointsBody(parse_npy(body, max_points, what), None, mt)
    if mt == RAW:
        return PointsBody(parse_raw(body), None, mt)
    if mt in PLY:
        return PointsBody(parse_ply(body), None, mt)
    doc = _json(body)
    if not isinstance(doc, dict) or "points" not in doc:
        raise unprocessable(
            "invalid-body",
            'the JSON body must be an object with a "points" array, e.g. {"points": [[0.0, 0.0, 0.1], ...]}',
        )
    unknown = sorted(set(doc) - set(json_fields))
    if unknown:
        raise unprocessable("invalid-body", f"unknown JSON field(s) {unknown}; expected {list(json_fields)}")
    idx = doc.get("frame_idx")
    if idx is not None and (isinstance(idx, bool) or not isinstance(idx, int) or idx < 0):
        raise unprocessable("invalid-frame-idx", f"frame_idx must be a non-negative integer, got {idx!r}")
    return PointsBody(_as_points(doc["points"], what), idx, mt, doc.get("sensor_pose"))


@dataclass
class WindowBody:
    """A parsed window of clouds."""

    clouds: list[np.ndarray]
    """Oldest first, each as parsed (meters; the engine checks them)."""
    center: list[float] | None
    """Optional centre (meters)."""
    sensor_pose: Any = None
    """Optional world-from-sensor transform of every cloud, unvalidated."""


async def read_window(
    request: Request, max_clouds: int, max_points: int, max_body_bytes: int, run: Runner | None = None
) -> WindowBody:
    """Read a window of 1..max_clouds clouds in any of ``WINDOW_TYPES`` (parsed by ``run``)."""
    mt = require_media_type(request, WINDOW_TYPES)
    body = await read_body(request, max_body_bytes)
    parse = functools.partial(parse_window, mt, body, max_clouds, max_points)
    return parse() if run is None else await run(parse)


def parse_window(mt: str, body: bytes, max_clouds: int, max_points: int) -> WindowBody:
    """A whole body of media type ``mt`` -> a window of 1..max_clouds clouds."""
    center = pose = None
    if mt == NPZ:
        clouds = []
        try:
            with zipfile.ZipFile(io.BytesIO(body)) as zf:
                names = [i.filename for i in zf.infolist()]
                limit = max_points * 3 * 8 + 4096  # a member larger than the largest cloud (zip bombs too)
                for info in zf.infolist():
                    if info.file_size > limit:
                        raise too_large(
                            "too-many-points",
                            f"npz member {info.filename!r} is {info.file_size} "
                            f"bytes uncompressed; a cloud of {max_points} "
                            "points needs at most " + str(limit),
                        )
                for name in names:
                    data = zf.read(name)
                    if name.removesuffix(".npy") == "center":
                        center = (
                            np.load(io.BytesIO(data), allow_pickle=False).astype(np.float64).ravel().tolist()
                        )
                    elif name.removesuffix(".npy") == "sensor_pose":
                        pose = np.load(io.BytesIO(data), allow_pickle=False)
                    else:
                        clouds.append(parse_npy(data, max_points))
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
            raise bad_request("malformed-npz", f"the body is not a readable .npz file: {e}") from None
    else:
        doc = _json(body)
        if isinstance(doc, dict):
            unknown = sorted(set(doc) - {"clouds", "center", "sensor_pose"})
            if unknown or "clouds" not in doc:
                raise unprocessable(
                    "invalid-body",
                    "the JSON body must be a list of clouds or an object "
                    '{"clouds": [...], "center": [x, y, z], "sensor_pose": [[...], ...]}',
                )
            center, pose, doc = doc.get("center"), doc.get("sensor_pose"), doc["clouds"]
        if not isinstance(doc, list):
            raise unprocessable(
                "invalid-body", "the JSON body must be a list of clouds ([[x, y, z], ...] each)"
            )
        clouds = [_as_points(c, f"cloud {i}") for i, c in enumerate(doc)]
    if not clouds:
        raise unprocessable("invalid-window", "the window holds no clouds; send 1 to T clouds, oldest first")
    if len(clouds) > max_clouds:
        raise unprocessable(
            "invalid-window", f"{len(clouds)} clouds in one window; the model takes at most T = {max_clouds}"
        )
    return WindowBody(clouds, center, pose)


POSE_SCHEMA: dict[str, Any] = {
    "type": "array",
    "description": "4x4 world-from-sensor rigid transform (rows, meters): the points are in the sensor's "
    "frame, world = R @ p + t. Binary bodies use the query parameter.",
    "items": {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4},
    "minItems": 4,
    "maxItems": 4,
}


def openapi_points_body(
    what: str = "points", frame_idx: bool = True, sensor_pose: bool = False
) -> dict[str, Any]:
    """``openapi_extra`` describing a one-cloud body in every accepted format."""
    props: dict[str, Any] = {
        "points": {
            "type": "array",
            "description": f"{what}: [x, y, z] meters",
            "items": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
        }
    }
    if frame_idx:
        props["frame_idx"] = {
            "type": "integer",
            "minimum": 0,
            "description": "Frame index (optional; binary bodies use the query parameter)",
        }
    if sensor_pose:
        props["sensor_pose"] = POSE_SCHEMA
    binary = {"schema": {"type": "string", "format": "binary"}}
    return {
        "requestBody": {
            "required": True,
            "description": (
                f"One cloud of {what}, N x 3, world meters, as JSON, a .npy (float32/float64, shape "
                "(N, 3)), raw little-endian float32 x, y, z triples, or a PLY file (its vertices)."
            ),
            "content": {
                JSON: {
                    "schema": {
                        "type": "object",
                        "required": ["points"],
                        "properties": props,
                        "additionalProperties": False,
                    },
                    "example": {
                        "points": [[0.07, 0.0, 0.03], [0.0, 0.07, 0.03], [-0.07, 0.0, 0.03]],
                        **({"frame_idx": 0} if frame_idx else {}),
                    },
                },
                NPY: binary,
                RAW: binary,
                PLY[0]: binary,
                PLY[1]: binary,
            },
        }
    }


def openapi_window_body() -> dict[str, Any]:
    """``openapi_extra`` describing a window-of-clouds body."""
    cloud = {
        "type": "array",
        "items": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
    }
    return {
        "requestBody": {
            "required": True,
            "description": (
                "1..T clouds, oldest first, each N_i x 3 world meters (or in a sensor's frame with a "
                "sensor_pose): JSON (a list of clouds, or an object with 'clouds' and optional 'center' "
                "and 'sensor_pose'), or an .npz of arrays in archive order (np.savez(f, *clouds)); "
                "arrays named 'center' (3,) and 'sensor_pose' (4, 4) in the .npz are the centre and "
                "the pose."
            ),
            "content": {
                JSON: {
                    "schema": {
                        "oneOf": [
                            {"type": "array", "items": cloud},
                            {
                                "type": "object",
                                "required": ["clouds"],
                                "additionalProperties": False,
                                "properties": {
                                    "clouds": {"type": "array", "items": cloud},
                                    "center": {
                                        "type": "array",
                                        "items": {"type": "number"},
                                        "minItems": 3,
                                        "maxItems": 3,
                                    },
                                    "sensor_pose": POSE_SCHEMA,
                                },
                            },
                        ]
                    }
                },
                NPZ: {"schema": {"type": "string", "format": "binary"}},
            },
        }
    }


__all__ = [
    "JSON",
    "NPY",
    "NPZ",
    "PLY",
    "POINT_TYPES",
    "POSE_SCHEMA",
    "RAW",
    "WINDOW_TYPES",
    "NpyHeaderGuard",
    "PointsBody",
    "WindowBody",
    "media_type",
    "openapi_points_body",
    "read_body",
    "read_points",
    "read_window",
    "require_media_type",
]
