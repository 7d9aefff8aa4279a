"""Request bodies -> numpy: point clouds (JSON, .npy, raw float32, PLY) and windows of clouds (JSON, .npz).

Every limit is checked before the work it bounds, and before the memory it would cost. The body is read
as a stream with a running byte count: ``Content-Length`` first (413 before a byte is read), then the
size so far; a JSON body is also held to what a JSON cloud of ``max_points`` points can need
(``JSON_ROW_BYTES`` a point), and a .npy body's header is checked (dtype, shape, 413 on too many rows)
before its data arrives. Parsing, on a worker thread (``run``), checks structure before content: a JSON
text's nesting depth (``MAX_JSON_DEPTH``) and its number of arrays by one linear scan before
``json.loads``; an .npz's member count, declared sizes and compression from its central directory
before any member is inflated, and each member's .npy header before its data, inflated in pieces with
a hard cap at its declared size; a PLY's declared element counts before its rows are read.

Every defect becomes a ``Problem`` whose message names it: 400 for a body that is not the format it
claims, 422 for valid syntax with the wrong structure, 413 for too large a body, 415 for an unknown
content type or an .npz member compressed other than stored or deflated. What the arrays hold (their
shape, NaN / Inf, coordinates beyond ``MAX_COORDINATE_M`` meters, the point counts) is the engine's to check
(``Engine.validate_points``).

Body formats of one cloud (N x 3, world meters)::

    application/json          {"points": [[x, y, z], ...], "frame_idx": 17, "sensor_pose": [[...], ...]}
                              (frame_idx and, where a route takes it, a 4x4 sensor_pose optional)
    application/x-npy         a .npy file: float32 or float64, shape (N, 3)
    application/octet-stream  raw little-endian float32 x, y, z triples (12 bytes per point)
    application/ply, model/ply  a PLY file (ASCII or binary); its vertices are the points

Body formats of a window of clouds (oldest first)::

    application/json          [cloud, cloud, ...] or
                              {"clouds": [cloud, ...], "center": [x, y, z], "sensor_pose": [[...], ...]}
    application/x-npz         an .npz of (N_i, 3) float arrays in archive order (``np.savez(f, *clouds)``,
                              or ``np.savez_compressed``); optional arrays named "center" (3,) and
                              "sensor_pose" (4, 4) are the centre and the world-from-sensor transform

A ``sensor_pose`` is passed on as it came (the routes validate it with ``Engine.sensor_pose``).
"""

from __future__ import annotations

import functools
import io
import json
import math
import re
import struct
import zipfile
import zlib
from collections.abc import Awaitable, Callable, Iterator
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
Body = bytes | bytearray

MAX_JSON_DEPTH = 8
"""Deepest nesting of arrays and objects in a JSON body: a window of clouds needs 4
(``{"clouds": [[[x, y, z]]]}``); deeper is refused (422) before parsing, which would recurse."""
JSON_ROW_BYTES = 160
"""Most bytes one ``[x, y, z]`` row of a JSON cloud may take (``json.dumps(indent=4)`` of 23-character
numbers takes 132): a JSON body of at most n points longer than ``n * JSON_ROW_BYTES +
JSON_SLACK_BYTES`` is refused (413) before it is read."""
JSON_SLACK_BYTES = 4096
"""The rest of a JSON cloud body: its keys, ``frame_idx``, a 4x4 ``sensor_pose``, a centre."""
NPY_HEADER_BYTES = 4096
"""Largest .npy header of an .npz member (numpy writes 128 bytes)."""
ZIP_ENTRY_BYTES = 1024
"""Largest central-directory entry of an .npz member (46 bytes, its name and a zip64 extra)."""
NPZ_EXTRAS = {
    "center": ("invalid-center", "a centre (3,)", 3),
    "sensor_pose": ("invalid-sensor-pose", "a 4x4 pose", 16),
}
"""The .npz arrays that are not clouds: (problem slug, what they must be, how many numbers)."""
_BLANK = re.compile(rb"[ \t\r\n]*")
_CHUNK = 1 << 20
"""Bytes scanned or inflated at a time."""
_ZIP_METHODS = {zipfile.ZIP_STORED: "stored", zipfile.ZIP_DEFLATED: "deflated"}
_ZIP_OTHERS = {zipfile.ZIP_BZIP2: "bzip2", zipfile.ZIP_LZMA: "lzma"}
_PLY_TYPES = {
    **dict.fromkeys(("char", "int8", "uchar", "uint8"), 1),
    **dict.fromkeys(("short", "int16", "ushort", "uint16"), 2),
    **dict.fromkeys(("int", "int32", "uint", "uint32", "float", "float32"), 4),
    **dict.fromkeys(("double", "float64"), 8),
}
"""Bytes of each PLY scalar type."""
PLY_HEADER_BYTES = 65536
"""Largest PLY header (the lines up to ``end_header``)."""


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


# ---- reading: the size, declared and running


def json_bytes(rows: int) -> int:
    """The most bytes a JSON body of at most ``rows`` points may take."""
    return rows * JSON_ROW_BYTES + JSON_SLACK_BYTES


async def read_body(
    request: Request,
    limit: int,
    guard: Any = None,
    row_bytes: int = 0,
    max_rows: int = 0,
    what: str = "points",
    json_rows: int = 0,
) -> bytearray:
    """The whole body, refusing (413) a declared or actual size over ``limit`` before storing it.

    ``row_bytes``/``max_rows``: a fixed-size-row format (raw float32) whose point count is the size over
    ``row_bytes``; ``json_rows``: a JSON body of at most that many points, so at most ``json_bytes``
    long; ``guard(prefix)`` sees the body as it grows (the .npy header check).
    """
    json_limit = json_bytes(json_rows) if json_rows else limit

    def json_too_long(n: str) -> Exception:
        return too_large(
            "body-too-large",
            f"a JSON body of at most {json_rows} {what} is at most {json_limit} bytes ({JSON_ROW_BYTES} "
            f"bytes a point); this one is {n}",
        )

    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            n = int(declared)
        except ValueError:
            raise bad_request("malformed-headers", f"Content-Length {declared!r} is not a number") from None
        if n > limit:
            raise too_large("body-too-large", f"the body is {n} bytes; at most {limit} bytes are accepted")
        if n > json_limit:
            raise json_too_long(f"{n} bytes")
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
        if len(buf) > json_limit:
            raise json_too_long("longer")
        if row_bytes and len(buf) // row_bytes > max_rows:
            raise too_large(_too_many(what), f"the body holds more than {max_rows} {what}")
        if guard is not None:
            guard(buf)
    return buf  # not copied into bytes: a body costs its size once


# ---- JSON: size and structure before parsing


def json_containers(body: Body, max_depth: int = MAX_JSON_DEPTH, max_containers: int | None = None) -> int:
    """The number of arrays and objects in a JSON text, counted by one linear scan (numpy, a chunk at a
    time) that skips strings, before anything is parsed: nesting deeper than ``max_depth`` is refused
    (422); past ``max_containers`` the count stops (its caller refuses the body). In UTF-8 the bytes of
    brackets, quotes and backslashes occur in no other character, so the scan sees what the parser
    will; a body that is not UTF-8 is refused by the parse that follows."""
    data = np.frombuffer(body, np.uint8)
    depth = count = run = 0  # run: backslashes ending the previous chunk
    in_string = False
    for start in range(0, len(data), _CHUNK):
        a = data[start : start + _CHUNK]
        quotes = np.flatnonzero(a == ord('"'))
        backslash = a == ord("\\")
        if quotes.size and (run or backslash.any()):
            # a quote is escaped when an odd number of backslashes precede it
            idx = np.arange(len(a))
            last = np.maximum.accumulate(np.where(backslash, -1, idx))  # last non-backslash at or before i
            prev = quotes - 1
            lp = np.where(prev >= 0, last[np.maximum(prev, 0)], -1)
            before = np.where(lp >= 0, prev - lp, quotes + run)
            quotes = quotes[before % 2 == 0]
        if backslash[-1]:
            others = np.flatnonzero(~backslash)
            run = len(a) - 1 - int(others[-1]) if others.size else run + len(a)
        else:
            run = 0
        low = a | 0x20  # "[" and "{" -> "{", "]" and "}" -> "}", and nothing else
        opens = low == ord("{")
        at = np.flatnonzero(opens | (low == ord("}")))
        if at.size:
            outside = (np.searchsorted(quotes, at) + in_string) % 2 == 0
            steps = np.where(opens[at[outside]], 1, -1)
            if steps.size:
                levels = depth + np.cumsum(steps)
                if int(levels.max()) > max_depth:
                    raise unprocessable(
                        "too-deep",
                        f"the JSON body nests arrays and objects deeper than {max_depth} levels; the "
                        f"nesting depth is at most {max_depth} (a window of clouds needs 4)",
                    )
                depth, count = int(levels[-1]), count + int((steps > 0).sum())
        if max_containers is not None and count > max_containers:
            return count
        in_string ^= bool(quotes.size % 2)
    return count


def parse_json(
    body: Body, max_depth: int = MAX_JSON_DEPTH, max_rows: int | None = None, what: str = "points"
) -> Any:
    """A JSON body -> its document: UTF-8, nesting at most ``max_depth`` deep and, with ``max_rows``,
    no more arrays than a document of that many ``[x, y, z]`` rows can need (413), all checked before
    ``json.loads``."""
    if _BLANK.fullmatch(body):
        raise bad_request("malformed-json", "the body is empty; expected a JSON document")
    limit = None if max_rows is None else 2 * max_rows + 64
    n = json_containers(body, max_depth, limit)
    if limit is not None and n > limit:
        raise too_large(
            _too_many(what),
            f"the JSON body holds more than {limit} arrays; a body of at most {max_rows} {what} needs "
            "one array a point and a few more",
        )
    try:
        return json.loads(body.decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise bad_request("malformed-json", f"the body is not valid JSON: {e}") from None


async def read_json(
    request: Request,
    max_bytes: int,
    max_depth: int = MAX_JSON_DEPTH,
    run: Runner | None = None,
    allow_empty: bool = False,
) -> Any:
    """A JSON body of at most ``max_bytes`` (413, from Content-Length or while it streams), at most
    ``max_depth`` deep (422), parsed by ``run`` (off the event loop); None for an empty body when
    ``allow_empty``."""
    body = await read_body(request, max_bytes)
    if allow_empty and _BLANK.fullmatch(body):
        return None
    parse = functools.partial(parse_json, body, max_depth)
    return parse() if run is None else await run(parse)


# ---- .npy


def _npy_header_size(head: Body) -> int | None:
    """The length of the .npy header that ``head`` starts with (None until enough of it has come)."""
    if len(head) < 12:
        return None
    if bytes(head[:6]) != _NPY_MAGIC:
        raise bad_request("malformed-npy", "the body is not a .npy file (missing the \\x93NUMPY magic)")
    if head[6] == 1:
        return 10 + int.from_bytes(head[8:10], "little")
    return 12 + int.from_bytes(head[8:12], "little")


class NpyHeaderGuard:
    """Checks a .npy body's header as soon as it has arrived: dtype, (N, 3) shape and N <= max_rows."""

    def __init__(self, max_rows: int, what: str = "points"):
        self.max_rows, self.what, self.done = max_rows, what, False

    def __call__(self, head: Body) -> None:
        if self.done:
            return
        size = _npy_header_size(head)
        if size is None or len(head) < size:
            return
        self.done = True
        shape, _, dtype = npy_header(bytes(head[:size]))
        check_npy(shape, dtype, self.max_rows, self.what)


def npy_header(head: bytes) -> tuple[tuple[int, ...], bool, np.dtype]:
    """A whole .npy header -> (shape, fortran order, dtype)."""
    f = io.BytesIO(head)
    try:
        version = np.lib.format.read_magic(f)
        read = (
            np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        )
        shape, fortran, dtype = read(f)
    except (ValueError, OSError, SyntaxError) as e:
        raise bad_request("malformed-npy", f"the .npy header cannot be read: {e}") from None
    return tuple(shape), bool(fortran), dtype


def check_npy(shape: tuple[int, ...], dtype: np.dtype, max_rows: int, what: str = "points") -> None:
    if dtype.kind != "f" or dtype.itemsize not in (4, 8):
        raise unprocessable("invalid-dtype", f".npy dtype must be float32 or float64, got {dtype}")
    if len(shape) != 2 or shape[1] != 3:
        raise unprocessable("invalid-shape", f"{what} must have shape (N, 3), got {shape}")
    if shape[0] > max_rows:
        raise too_large(
            _too_many(what), f"{shape[0]} {what} in the .npy header; at most {max_rows} are accepted"
        )


def parse_npy(body: Body, max_rows: int, what: str = "points") -> np.ndarray:
    """A whole .npy body -> its array, a view of the body (nothing copied)."""
    size = _npy_header_size(body)
    if size is None or len(body) < size:
        raise bad_request("malformed-npy", "the body is not a readable .npy file: it ends inside its header")
    shape, fortran, dtype = npy_header(bytes(body[:size]))
    check_npy(shape, dtype, max_rows, what)
    need = size + math.prod(shape) * dtype.itemsize
    if len(body) != need:
        raise bad_request(
            "malformed-npy",
            f"the body is not a readable .npy file: its header describes {need} bytes, the body is "
            f"{len(body)}",
        )
    a = np.frombuffer(body, dtype, math.prod(shape), size)
    return a.reshape(shape[::-1]).T if fortran else a.reshape(shape)


def parse_raw(body: Body) -> np.ndarray:
    if len(body) % 12:
        raise bad_request(
            "malformed-raw",
            f"a raw float32 body of {len(body)} bytes is not a whole number of "
            "x, y, z triples (12 bytes each)",
        )
    return np.frombuffer(body, dtype="<f4").reshape(-1, 3)


# ---- PLY: the header's counts before the rows


def ply_elements(body: Body) -> tuple[str, int, list[tuple[str, int, int]]]:
    """A PLY's format, header length and elements: (name, declared count, fewest bytes one takes in a
    binary body)."""
    end = re.search(rb"end_header\r?\n", body[:PLY_HEADER_BYTES])
    if not body.startswith(b"ply") or end is None:
        raise bad_request(
            "malformed-ply",
            f"the body is not a readable PLY file: no 'ply' ... 'end_header' header in its first "
            f"{PLY_HEADER_BYTES} bytes",
        )
    fmt, elements = "", []
    for line in bytes(body[: end.start()]).decode("latin-1").splitlines()[1:]:
        words = line.split()
        try:
            if words[:1] == ["format"]:
                fmt = words[1]
            elif words[:1] == ["element"]:
                elements.append([words[1], int(words[2]), 0])
                if elements[-1][1] < 0:
                    raise ValueError
            elif words[:1] == ["property"] and elements:  # a list takes its count at least
                elements[-1][2] += _PLY_TYPES[words[2] if words[1] == "list" else words[1]]
        except (IndexError, ValueError, KeyError):
            raise bad_request(
                "malformed-ply", f"the body is not a readable PLY file: bad header line {line!r}"
            ) from None
    return fmt, end.end(), [tuple(e) for e in elements]


def parse_ply(body: Body, max_points: int = 0, what: str = "points") -> np.ndarray:
    """A PLY body -> its vertices, its declared counts checked first: vertices at most ``max_points``
    (413; 0: unchecked), no element more numerous than the body has bytes, and a binary body long
    enough for what its header declares (422); then the vertices read must be the vertices declared."""
    import trimesh

    fmt, start, elements = ply_elements(body)
    vertices = next((n for name, n, _ in elements if name == "vertex"), 0)
    if max_points and vertices > max_points:
        raise too_large(
            _too_many(what),
            f"the PLY header declares {vertices} vertices; at most {max_points} {what} are accepted",
        )
    for name, n, _ in elements:
        if n > len(body):
            raise unprocessable(
                "invalid-ply",
                f"the PLY header declares {n} {name} elements but the body is only {len(body)} bytes",
            )
    have, need = len(body) - start, sum(n * size for _, n, size in elements)
    if fmt.startswith("binary") and need > have:
        name, _, size = elements[0]
        held = f"{have // size} ({have} bytes)" if name == "vertex" and size else f"{have} bytes, not {need}"
        raise unprocessable(
            "invalid-ply", f"the PLY header declares {vertices} vertices but the body holds {held}"
        )
    try:
        loaded = trimesh.load(io.BytesIO(body), file_type="ply", process=False)
        v = np.asarray(loaded.vertices, dtype=np.float64)
    except Exception as e:  # trimesh raises many types for a bad file
        raise bad_request("malformed-ply", f"the body is not a readable PLY file: {e}") from None
    v = v.reshape(-1, 3) if v.size else np.zeros((0, 3))
    if len(v) != vertices:
        raise unprocessable(
            "invalid-ply", f"the PLY header declares {vertices} vertices but the body holds {len(v)}"
        )
    return v


# ---- one cloud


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


async def read_points(
    request: Request,
    max_points: int,
    max_body_bytes: int,
    what: str = "points",
    json_fields: tuple[str, ...] = ("points",),
    run: Runner | None = None,
) -> PointsBody:
    """Read one cloud in any of ``POINT_TYPES`` (a .npy or raw body of more than ``max_points``, or a
    JSON body longer than such a cloud can be, is refused before it is read); ``run`` parses it off the
    event loop."""
    mt = require_media_type(request, POINT_TYPES)
    if mt == NPY:
        body = await read_body(request, max_body_bytes, guard=NpyHeaderGuard(max_points, what))
    elif mt == RAW:
        body = await read_body(request, max_body_bytes, row_bytes=12, max_rows=max_points, what=what)
    elif mt == JSON:
        body = await read_body(request, max_body_bytes, what=what, json_rows=max_points)
    else:
        body = await read_body(request, max_body_bytes)
    parse = functools.partial(parse_points, mt, body, max_points, what, json_fields)
    return parse() if run is None else await run(parse)


def parse_points(
    mt: str, body: Body, max_points: int, what: str = "points", json_fields: tuple[str, ...] = ("points",)
) -> PointsBody:
    """A whole body of media type ``mt`` -> its cloud."""
    if mt == NPY:
        return PointsBody(parse_npy(body, max_points, what), None, mt)
    if mt == RAW:
        return PointsBody(parse_raw(body), None, mt)
    if mt in PLY:
        return PointsBody(parse_ply(body, max_points, what), None, mt)
    doc = parse_json(body, MAX_JSON_DEPTH, max_points, what)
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
    points = _as_points(doc["points"], what)
    return PointsBody(points, idx, mt, doc.get("sensor_pose"))


# ---- .npz: the directory, then one member at a time


class _Buffer(io.RawIOBase):
    """A seekable read-only file over a body without copying it (``io.BytesIO`` copies a bytearray)."""

    def __init__(self, data: Body):
        self._data, self._pos = memoryview(data), 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        self._pos = max(0, (0, self._pos, len(self._data))[whence] + offset)
        return self._pos

    def readinto(self, b: Any) -> int:
        piece = self._data[self._pos : self._pos + len(b)]
        b[: len(piece)] = piece
        self._pos += len(piece)
        return len(piece)


def zip_directory(body: Body) -> tuple[int, int]:
    """(entries, central directory bytes) as a zip's end records declare them, found as ``zipfile``
    finds them (the zip64 record where its locator is present), before ``zipfile`` parses anything."""

    def bad(why: str) -> Exception:
        return bad_request("malformed-npz", f"the body is not a readable .npz file: {why}")

    if len(body) >= 22 and body[-22:-18] == b"PK\x05\x06" and body[-2:] == b"\0\0":
        at = len(body) - 22
    else:
        at = bytes(body[-(22 + 0xFFFF) :]).rfind(b"PK\x05\x06")
        if at < 0 or at + 22 > min(len(body), 22 + 0xFFFF):
            raise bad("it has no zip end-of-central-directory record")
        at += max(0, len(body) - (22 + 0xFFFF))
    entries, size = struct.unpack_from("<HL", body, at + 10)
    locator = at - 20
    if locator >= 0 and body[locator : locator + 4] == b"PK\x06\x07":
        record = locator - 56
        if record < 0 or body[record : record + 4] != b"PK\x06\x06":
            raise bad("its zip64 end-of-central-directory record is missing")
        entries, size = struct.unpack_from("<QQ", body, record + 32)
    return entries, size


def _member_bytes(body: Body, info: zipfile.ZipInfo) -> Iterator[Body]:
    """A stored or deflated member's bytes in pieces of at most ``_CHUNK``: never more than it declares
    (refused at the first byte past ``info.file_size``), fewer refused at its end, its CRC checked."""
    name, cap = info.filename, info.file_size

    def bad(why: str) -> Exception:
        return bad_request("malformed-npz", f"npz member {name!r} {why}")

    at = info.header_offset
    if at + 30 > len(body) or body[at : at + 4] != b"PK\x03\x04":
        raise bad("has no local file header where the directory says")
    start = at + 30 + sum(struct.unpack_from("<HH", body, at + 26))
    if start + info.compress_size > len(body):
        raise bad("is cut short: the body ends inside it")
    src = memoryview(body)[start : start + info.compress_size]
    if info.compress_type == zipfile.ZIP_STORED:
        pieces: Iterator[Body] = (src[i : i + _CHUNK] for i in range(0, len(src), _CHUNK))
    else:
        pieces = _inflate(src, cap, bad)
    total = crc = 0
    for piece in pieces:
        total += len(piece)
        if total > cap:
            raise bad(f"inflates past its declared size of {cap} bytes")
        crc = zlib.crc32(piece, crc)
        yield piece
    if total != cap:
        raise bad(f"holds {total} bytes, not the {cap} it declares")
    if crc != info.CRC:
        raise bad("fails its CRC-32 check")


def _inflate(src: memoryview, cap: int, bad: Callable[[str], Exception]) -> Iterator[bytes]:
    """A raw deflate stream's output in pieces, at most ``cap + 1`` bytes of it in all."""
    d, rest, total = zlib.decompressobj(-zlib.MAX_WBITS), src, 0
    while True:
        try:
            piece = d.decompress(rest, min(_CHUNK, cap + 1 - total))
        except zlib.error as e:
            raise bad(f"is not a valid deflate stream: {e}") from None
        rest, total = d.unconsumed_tail, total + len(piece)
        if piece:
            yield piece
        if total > cap or d.eof or not (piece or rest):
            break
    if not d.eof:
        raise bad("is cut short: its deflate stream does not end")


def _member_array(
    body: Body, info: zipfile.ZipInfo, check: Callable[[tuple[int, ...], np.dtype], None]
) -> np.ndarray:
    """One member's array: its .npy header read and ``check``-ed before its data, which fills an array of
    the declared size, a piece at a time."""
    name = info.filename
    pieces = _member_bytes(body, info)
    head, size = bytearray(), None
    for piece in pieces:
        head += piece
        size = _npy_header_size(head)
        if size is not None and (len(head) >= size or size > NPY_HEADER_BYTES):
            break
    if size is not None and size > NPY_HEADER_BYTES:
        raise bad_request(
            "malformed-npz", f"npz member {name!r} has a {size}-byte .npy header; at most {NPY_HEADER_BYTES}"
        )
    if size is None or len(head) < size:
        raise bad_request("malformed-npz", f"npz member {name!r} ends inside its .npy header")
    shape, fortran, dtype = npy_header(bytes(head[:size]))
    check(shape, dtype)
    data = math.prod(shape) * dtype.itemsize
    if size + data != info.file_size:
        raise bad_request(
            "malformed-npz",
            f"npz member {name!r}: its .npy header describes {data} bytes of data, but the archive "
            f"declares {info.file_size - size}",
        )
    out = np.empty(shape[::-1] if fortran else shape, dtype)
    flat = out.reshape(-1).view(np.uint8)
    flat[: len(head) - size] = np.frombuffer(head, np.uint8, offset=size)
    pos = len(head) - size
    for piece in pieces:  # the rest of the member: no more than its declared size
        flat[pos : pos + len(piece)] = np.frombuffer(piece, np.uint8)
        pos += len(piece)
    return out.T if fortran else out


def parse_npz(body: Body, max_clouds: int, max_points: int) -> tuple[list[np.ndarray], Any, Any]:
    """An .npz body -> (clouds, centre, sensor_pose). Before any member is inflated: the member count
    (from the end record, then the directory), each member's compression and declared size (a cloud of
    ``max_points`` float64 points and a .npy header; a centre or a pose, 16 numbers), so a window
    costs at most ``max_clouds`` such clouds. Then one member at a time (``_member_array``)."""
    most = max_clouds + len(NPZ_EXTRAS)
    entries, directory = zip_directory(body)

    def too_many(n: int) -> Exception:
        return unprocessable(
            "invalid-window",
            f"the .npz holds {n} arrays; a window is at most T = {max_clouds} clouds (and the optional "
            f"{' and '.join(map(repr, NPZ_EXTRAS))})",
        )

    if entries > most:
        raise too_many(entries)
    if directory > most * ZIP_ENTRY_BYTES:
        raise unprocessable(
            "invalid-window",
            f"the .npz's central directory is {directory} bytes; {most} arrays need at most "
            f"{most * ZIP_ENTRY_BYTES}",
        )
    try:
        with zipfile.ZipFile(_Buffer(body)) as zf:
            infos = zf.infolist()
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, struct.error, NotImplementedError) as e:
        raise bad_request("malformed-npz", f"the body is not a readable .npz file: {e}") from None
    if len(infos) > most:  # the end record understated them
        raise too_many(len(infos))
    keys = [i.filename.removesuffix(".npy") for i in infos]
    n_clouds = sum(k not in NPZ_EXTRAS for k in keys)
    if n_clouds > max_clouds:
        raise unprocessable(
            "invalid-window", f"{n_clouds} clouds in one window; the model takes at most T = {max_clouds}"
        )
    for key in NPZ_EXTRAS:
        if keys.count(key) > 1:
            raise unprocessable(NPZ_EXTRAS[key][0], f"the .npz holds {keys.count(key)} arrays named {key!r}")
    for info, key in zip(infos, keys, strict=True):
        _check_member(info, key, max_points)
    # each member now declares at most a cloud's (or an extra's) size, and there are at most T + 2: the
    # declared total is bounded, and no member can inflate past what it declares
    clouds, extras = [], {}
    for info, key in zip(infos, keys, strict=True):
        if key in NPZ_EXTRAS:
            extras[key] = _member_array(body, info, functools.partial(_check_extra, key=key))
        else:
            cloud = _member_array(body, info, functools.partial(check_npy, max_rows=max_points))
            clouds.append(cloud)
    center = extras.get("center")
    return (
        clouds,
        None if center is None else center.astype(np.float64).ravel().tolist(),
        extras.get("sensor_pose"),
    )


def _check_member(info: zipfile.ZipInfo, key: str, max_points: int) -> None:
    """What the directory says of a member, checked before it is read: not encrypted, stored or
    deflated, declaring at most the size of a cloud of ``max_points`` float64 points (or of an extra),
    and compressed to no more than deflate could make of that."""
    name, size = info.filename, info.file_size
    if info.flag_bits & 0x1:
        raise unsupported_media_type(
            f"npz member {name!r} is encrypted; only plain stored or deflated members are accepted",
            "unsupported-compression",
        )
    if info.compress_type not in _ZIP_METHODS:
        method = _ZIP_OTHERS.get(info.compress_type, f"method {info.compress_type}")
        raise unsupported_media_type(
            f"npz member {name!r} is compressed with {method}; only stored or deflated members are "
            "accepted (np.savez, np.savez_compressed)",
            "unsupported-compression",
        )
    if key in NPZ_EXTRAS:
        slug, must_be, numbers = NPZ_EXTRAS[key]
        if size > numbers * 8 + NPY_HEADER_BYTES:
            raise unprocessable(
                slug,
                f"npz array {key!r} is {size} bytes uncompressed; {must_be} is at most "
                f"{numbers * 8 + NPY_HEADER_BYTES}",
            )
    elif size > max_points * 3 * 8 + NPY_HEADER_BYTES:
        raise too_large(
            "too-many-points",
            f"npz member {name!r} is {size} bytes uncompressed; a cloud of {max_points} points needs at "
            f"most {max_points * 3 * 8 + NPY_HEADER_BYTES}",
        )
    if info.compress_type == zipfile.ZIP_STORED and info.compress_size != size:
        raise bad_request(
            "malformed-npz",
            f"stored npz member {name!r} declares {size} bytes but holds {info.compress_size}",
        )
    if info.compress_size > size + size // 1000 + 64:
        raise bad_request(
            "malformed-npz",
            f"npz member {name!r} is {info.compress_size} bytes compressed, more than deflate makes of the "
            f"{size} bytes it declares",
        )


def _check_extra(shape: tuple[int, ...], dtype: np.dtype, key: str) -> None:
    slug, must_be, numbers = NPZ_EXTRAS[key]
    if dtype.kind not in "fiu" or math.prod(shape) > numbers:
        raise unprocessable(
            slug, f"npz array {key!r} must be {must_be} of numbers, got shape {shape} {dtype}"
        )


# ---- a window of clouds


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
    rows = max_clouds * max_points if mt == JSON else 0
    body = await read_body(request, max_body_bytes, json_rows=rows)
    parse = functools.partial(parse_window, mt, body, max_clouds, max_points)
    return parse() if run is None else await run(parse)


def parse_window(mt: str, body: Body, max_clouds: int, max_points: int) -> WindowBody:
    """A whole body of media type ``mt`` -> a window of 1..max_clouds clouds."""
    center = pose = None
    if mt == NPZ:
        clouds, center, pose = parse_npz(body, max_clouds, max_points)
    else:
        doc = parse_json(body, MAX_JSON_DEPTH, max_clouds * max_points)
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
        if len(doc) > max_clouds:
            raise unprocessable(
                "invalid-window", f"{len(doc)} clouds in one window; the model takes at most T = {max_clouds}"
            )
        clouds = [_as_points(c, f"cloud {i}") for i, c in enumerate(doc)]
    if not clouds:
        raise unprocessable("invalid-window", "the window holds no clouds; send 1 to T clouds, oldest first")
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
    "JSON_ROW_BYTES",
    "JSON_SLACK_BYTES",
    "MAX_JSON_DEPTH",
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
    "json_bytes",
    "json_containers",
    "media_type",
    "openapi_points_body",
    "parse_json",
    "read_body",
    "read_json",
    "read_points",
    "read_window",
    "require_media_type",
]
