"""The thin Python client of the ParCo-SDF service: numpy in, numpy / bytes out, .npy bodies on the wire.

    from parco.clients import ParcoClient

    with ParcoClient("http://127.0.0.1:8000") as client, client.create_session() as session:
        for cloud in clouds:                    # (N, 3) world meters, oldest first
            session.push(cloud)
        glb = session.mesh(format="glb", resolution=128)
        d = session.query(points)              # (Q,) signed distances, meters

Clouds in a sensor's frame travel with its pose, a 4x4 world-from-sensor rigid transform in meters:
``create_session(sensor_pose=T)`` (the session's default) or ``session.push(cloud, sensor_pose=T)``.
``mesh_with_info`` says how well the surface explains what was seen (``residual_median_mm``, ``fits``)
and where the model domain was (``center``).

Every response passes one choke point, ``_raise_for_status``, which turns problem details into the typed
exceptions of ``parco.clients.exceptions``. Only idempotent calls are retried (GET, DELETE, a push with an
explicit ``frame_idx``, and the pure POSTs ``query`` and ``reconstruct``): on connection errors and on
429 / 503, honouring ``Retry-After``, at most ``max_retries`` times.
"""

from __future__ import annotations

import dataclasses
import email.utils
import io
import os
import platform
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import httpx
import numpy as np

from parco.clients.exceptions import (
    APIConnectionError,
    APIStatusError,
    APITimeoutError,
    GoneError,
    error_class,
)

DEFAULT_URL = "http://127.0.0.1:8000"
DEFAULT_TIMEOUT = 120.0
DEFAULT_MAX_RETRIES = 2
MAX_RETRY_WAIT = 30.0
"""Longest single wait between retries, whatever Retry-After says."""
NPY, NPZ = "application/x-npy", "application/x-npz"


def _version() -> str:
    from parco.clients import __version__

    return __version__


def _from_dict(cls: type, d: dict[str, Any]) -> Any:
    """A dataclass from a JSON object, ignoring fields a newer server may add."""
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(**{k: v for k, v in d.items() if k in names})


@dataclass(frozen=True)
class SessionInfo:
    """A session's state, as ``GET /v1/sessions/{id}`` returns it."""

    id: str
    window: int
    frames_held: int
    frames_seen: int
    last_frame_idx: int | None
    frame_indices: list[int]
    center: list[float]
    """The domain centre now (m); it follows the band in "observed" mode."""
    idle_ttl_s: float
    created_at: str
    last_used_at: str
    expires_at: str
    model_id: str
    center_mode: str = "fixed"
    """"fixed" (a given centre, or a fixed-anchor model) or "observed" (follows the observations)."""
    reanchors: int = 0
    """How often the domain re-centred on a moved band."""
    sensor_pose: list[list[float]] | None = None
    """The session's default world-from-sensor transform (4x4), if any."""


@dataclass(frozen=True)
class SessionSummary:
    """A live session in ``GET /v1/sessions`` (admin keys): its id and owner, frames and times."""

    id: str
    owner: str | None
    """Name of the API key that created it (None: made on a server without keys)."""
    frames_seen: int
    created_at: str
    last_used_at: str
    expires_at: str


@dataclass(frozen=True)
class FrameAck:
    """What a push did."""

    session_id: str
    frame_idx: int
    """The frame's index (given, or numbered by the server)."""
    frames_held: int
    """Frames in the window after the push."""
    window: int
    frames_seen: int
    points_received: int
    points_inside: int
    """Points inside the model domain (the rest were dropped)."""
    replayed: bool = False
    """True when the server had this frame_idx already and replayed its answer."""


@dataclass(frozen=True)
class MeshInfo:
    """The facts the server sends with a mesh (its headers)."""

    empty: bool
    genus: int
    components: int
    watertight: bool
    n_vertices: int
    n_faces: int
    resolution: int
    method: str
    frame_idx: int | None
    """Newest frame the mesh reflects (None for ``reconstruct``)."""
    timings: dict[str, float]
    """Server seconds per stage."""
    residual_median_mm: float | None = None
    """Median |SDF| (mm) at the newest frame's points: how well the surface explains what was seen."""
    residual_p90_mm: float | None = None
    """90th percentile of the same (mm)."""
    fits: bool | None = None
    """False when the server flags the surface as not explaining the observations (e.g. not a band)."""
    center: list[float] | None = None
    """World point (m) at the centre of the model domain used."""
    feedforward_residual_mm: float | None = None
    """The median residual before test-time refinement (None when the server did not refine)."""
    refinement: str | None = None
    """What test-time refinement did: "off", "applied", "shortened" (a shorter refinement, as the full
    one changed the surface's genus or components) or "reverted" (the feed-forward surface came back);
    None from a server that does not say."""
    view: int | None = None
    """Which test-time view was served (0: the window as sent); None from a server that does not say."""
    blend: int | None = None
    """How many test-time views the surface averages (1: the served view alone); None from a server that
    does not say."""
    views: int | None = None
    """How many test-time views were refined to choose from (the call's ``views``, or the server's);
    None from a server that does not say."""
    surface_variation: float | None = None
    """Median surface variation of the newest cloud: near 0 when its points sample a surface, about 0.2
    and more when they fill a volume (then ``fits`` is False); None from a server that does not say."""
    refine_frames: int | None = None
    """How many frames' points the refinement fitted: 1 (the newest frame), more when the newest was
    sparse and the window's older frames lent theirs, 0 when nothing was refined; None from a server
    that does not say."""
    scale: float | None = None
    """The scale the window was served at: 1 as sent; above 1 the window was shown to the network that
    many times smaller (a model's scale frame, or a band far larger than the trained ones), below 1
    larger; None from a server that does not say."""
    companion: str | None = None
    """Whether the server's companion model's surface was averaged in: "off", "blended" or "declined"
    (the topologies differed, or the mean changed it or left the points), or with shared views "chosen"
    (the served view is the companion's); None from a server that does not say."""

    @classmethod
    def from_headers(cls, h: httpx.Headers) -> MeshInfo:
        timings = {}
        for part in h.get("server-timing", "").split(","):
            name, _, dur = part.strip().partition(";dur=")
            if name and dur:
                timings[name] = float(dur) / 1e3
        idx = h.get("parco-frame-index")
        med, p90, fit = (h.get(f"parco-observation-{k}") for k in ("residual-mm", "residual-p90-mm", "fit"))
        center = h.get("parco-domain-center")
        ff = h.get("parco-observation-residual-feedforward-mm")
        sv = h.get("parco-observation-surface-variation")
        return cls(
            empty=h.get("parco-empty") == "true",
            genus=int(h.get("parco-genus", 0)),
            components=int(h.get("parco-components", 0)),
            watertight=h.get("parco-watertight") == "true",
            n_vertices=int(h.get("parco-vertices", 0)),
            n_faces=int(h.get("parco-faces", 0)),
            resolution=int(h.get("parco-resolution", 0)),
            method=h.get("parco-method", ""),
            frame_idx=None if idx is None else int(idx),
            timings=timings,
            residual_median_mm=None if med is None else float(med),
            residual_p90_mm=None if p90 is None else float(p90),
            fits=None if fit is None else fit == "true",
            center=None if center is None else [float(v) for v in center.split(",")],
            feedforward_residual_mm=None if ff is None else float(ff),
            refinement=h.get("parco-refinement"),
            view=None if h.get("parco-view") is None else int(h["parco-view"]),
            blend=None if h.get("parco-blend") is None else int(h["parco-blend"]),
            views=None if h.get("parco-views") is None else int(h["parco-views"]),
            surface_variation=None if sv is None else float(sv),
            refine_frames=None if h.get("parco-refine-frames") is None else int(h["parco-refine-frames"]),
            scale=None if h.get("parco-scale") is None else float(h["parco-scale"]),
            companion=h.get("parco-companion"),
        )


def _points(points: Any, name: str = "points") -> np.ndarray:
    p = np.asarray(points, dtype=np.float32)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {p.shape}")
    return np.ascontiguousarray(p)


def _pose(pose: Any) -> np.ndarray:
    """A 4x4 world-from-sensor transform as float64 (the server checks that it is rigid)."""
    t = np.asarray(pose, dtype=np.float64)
    if t.size != 16:
        raise ValueError(f"sensor_pose must be a 4x4 matrix (16 numbers), got shape {t.shape}")
    return t.reshape(4, 4)


def pose_param(pose: Any) -> str:
    """The ``sensor_pose`` query parameter: 16 comma-separated numbers, row-major (exact round trip)."""
    return ",".join(repr(float(v)) for v in _pose(pose).ravel())


def quality_params(views: int | None, blend: int | None) -> dict[str, int]:
    """The query parameters of a call's test-time quality: ``views`` (1 up to the server's) and ``blend``
    (1 up to the server's); None leaves each at the server's."""
    return {k: int(v) for k, v in (("views", views), ("blend", blend)) if v is not None}


def npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def load_npy(data: bytes) -> np.ndarray:
    return np.load(io.BytesIO(data), allow_pickle=False)


def load_trimesh(data: bytes, format: str) -> Any:
    """Mesh bytes -> one ``trimesh.Trimesh`` (a GLB scene is flattened; an empty file gives an empty mesh):
    ``parco.core.mesh.load_trimesh``, imported only when asked for (it needs trimesh)."""
    from parco.core.mesh import load_trimesh

    return load_trimesh(data, format)


def _retry_after(r: httpx.Response) -> float | None:
    value = r.headers.get("retry-after")
    if value is None:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


class Conveniences:
    """What both transports' clients make of their calls (``ParcoClient``, ``ParcoGrpcClient``):
    a subclass gives ``ready`` and ``reconstruct_with_info``."""

    target: str
    _sleep: Callable[[float], None]

    def ready(self) -> bool:  # pragma: no cover - every subclass has its own
        raise NotImplementedError

    def reconstruct_with_info(self, frames: Sequence[Any], **kwargs: Any) -> tuple[bytes, MeshInfo]:
        raise NotImplementedError  # pragma: no cover

    def wait_ready(self, timeout: float = 60.0, interval: float = 0.2) -> None:
        """Poll ``ready`` until the model is loaded; ``APITimeoutError`` after ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        while not self.ready():
            if time.monotonic() > deadline:
                raise APITimeoutError(f"{self.target} not ready after {timeout:g} s")
            self._sleep(interval)

    def reconstruct(
        self,
        frames: Sequence[Any],
        *,
        format: str = "glb",
        resolution: int | None = None,
        method: str = "sparse",
        center: Sequence[float] | None = None,
        as_trimesh: bool = False,
        sensor_pose: Any = None,
        views: int | None = None,
        blend: int | None = None,
    ) -> Any:
        """The newest frame's surface from a whole window of clouds: bytes, or a trimesh if ``as_trimesh``.
        ``views`` / ``blend``: fewer test-time views or less blending than the server's, for a faster
        answer (None: the server's)."""
        data, _ = self.reconstruct_with_info(
            frames,
            format=format,
            resolution=resolution,
            method=method,
            center=center,
            sensor_pose=sensor_pose,
            views=views,
            blend=blend,
        )
        return load_trimesh(data, format) if as_trimesh else data


class SessionConveniences:
    """What both transports' sessions make of their calls (``Session``, ``GrpcSession``): a subclass
    gives ``mesh_with_info`` and ``close``; a session is a context manager that deletes it on exit."""

    def mesh_with_info(
        self,
        format: str = "glb",
        resolution: int | None = None,
        method: str = "sparse",
        *,
        views: int | None = None,
        blend: int | None = None,
    ) -> tuple[bytes, MeshInfo]:
        raise NotImplementedError  # pragma: no cover

    def close(self) -> None:
        raise NotImplementedError  # pragma: no cover

    def mesh(
        self,
        format: str = "glb",
        resolution: int | None = None,
        as_trimesh: bool = False,
        method: str = "sparse",
        *,
        views: int | None = None,
        blend: int | None = None,
    ) -> Any:
        """The current window's surface: GLB / PLY / OBJ bytes, or a ``trimesh.Trimesh`` if ``as_trimesh``.

        ``resolution`` None: the server's default (128). ``views`` / ``blend``: fewer test-time views or
        less blending than the server's, for a faster answer (None: the server's)."""
        data, _ = self.mesh_with_info(format, resolution, method, views=views, blend=blend)
        return load_trimesh(data, format) if as_trimesh else data

    def __enter__(self) -> Any:
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        try:
            self.close()
        except (APIStatusError, APIConnectionError):
            if exc_type is None:  # do not hide the error that ended the block
                raise


class ParcoClient(Conveniences):
    """A connection to one ParCo-SDF service.

    ``base_url`` defaults to ``$PARCO_URL`` (else http://127.0.0.1:8000), ``api_key`` to ``$PARCO_API_KEY``.
    ``transport`` replaces httpx's (tests use ``httpx.MockTransport``).
    """

    def __init__(
        self,
        base_url: str | None = None,
        *,
        timeout: float = DEFAULT_TIMEOUT,
        api_key: str | None = None,
        max_retries: int = DEFAULT_MAX_RETRIES,
        transport: httpx.BaseTransport | None = None,
    ):
        self.base_url = (base_url or os.environ.get("PARCO_URL") or DEFAULT_URL).rstrip("/")
        self.target = self.base_url
        api_key = api_key if api_key is not None else os.environ.get("PARCO_API_KEY")
        self.max_retries = int(max_retries)
        self.user_agent = (
            f"parco-client/{_version()} httpx/{httpx.__version__} python/{platform.python_version()}"
        )
        headers = {"User-Agent": self.user_agent}
        if api_key:
            headers["Authorization"] = f"Bearer {api_key}"
        self._http = httpx.Client(
            base_url=self.base_url, timeout=timeout, headers=headers, transport=transport
        )
        self._sleep: Callable[[float], None] = time.sleep

    # ---- plumbing ------------------------------------------------------------------------------------

    def _backoff(self, attempt: int) -> float:
        return min(MAX_RETRY_WAIT, 0.25 * 2**attempt) * (0.75 + 0.5 * random.random())

    def _request(self, method: str, path: str, *, idempotent: bool, **kwargs: Any) -> httpx.Response:
        """Send; retry an idempotent call on connection errors and 429 / 503; raise typed errors."""
        attempt = 0
        while True:
            try:
                r = self._http.request(method, path, **kwargs)
            except httpx.TransportError as e:
                kind = APITimeoutError if isinstance(e, httpx.TimeoutException) else APIConnectionError
                if not idempotent or attempt >= self.max_retries:
                    what = "no answer within the timeout" if kind is APITimeoutError else type(e).__name__
                    raise kind(f"{method} {self.base_url}{path}: {what}: {e}") from e
                self._sleep(self._backoff(attempt))
                attempt += 1
                continue
            if r.status_code in (429, 503) and idempotent and attempt < self.max_retries:
                wait = _retry_after(r)
                self._sleep(min(MAX_RETRY_WAIT, self._backoff(attempt) if wait is None else wait))
                attempt += 1
                continue
            self._raise_for_status(r)
            return r

    @staticmethod
    def _raise_for_status(r: httpx.Response) -> None:
        """The one place an error status becomes an exception carrying the server's message."""
        if r.status_code < 400:
            return
        problem: dict[str, Any] = {}
        if "json" in r.headers.get("content-type", ""):
            try:
                doc = r.json()
                problem = doc if isinstance(doc, dict) else {}
            except ValueError:
                pass
        message = str(problem.get("detail") or r.text[:500] or r.reason_phrase)
        rid = r.headers.get("x-request-id") or problem.get("request_id")
        raise error_class(r.status_code)(r.status_code, message, rid, problem, _retry_after(r))

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> ParcoClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- API -----------------------------------------------------------------------------------------

    def health(self) -> dict[str, Any]:
        """``GET /healthz``."""
        return self._request("GET", "/healthz", idempotent=True).json()

    def ready(self) -> bool:
        """True when ``/readyz`` answers 200 (no retries: a poll)."""
        try:
            r = self._http.get("/readyz")
        except httpx.TransportError:
            return False
        return r.status_code == 200

    def model(self) -> dict[str, Any]:
        """``GET /v1/model``: the loaded model and the service's limits."""
        return self._request("GET", "/v1/model", idempotent=True).json()

    def create_session(
        self,
        window: int | None = None,
        center: Sequence[float] | None = None,
        idle_ttl_s: float | None = None,
        sensor_pose: Any = None,
    ) -> Session:
        """``POST /v1/sessions`` (not retried: a retry could create a second session).

        ``sensor_pose``: the default 4x4 world-from-sensor transform of the session's clouds."""
        body = {
            k: v
            for k, v in {
                "window": window,
                "center": None if center is None else [float(c) for c in center],
                "idle_ttl_s": idle_ttl_s,
                "sensor_pose": None if sensor_pose is None else _pose(sensor_pose).tolist(),
            }.items()
            if v is not None
        }
        info = self._request("POST", "/v1/sessions", idempotent=False, json=body).json()
        return Session(self, info["id"])

    def session(self, session_id: str) -> Session:
        """A handle on an existing session (no request is made)."""
        return Session(self, session_id)

    def sessions(self) -> list[SessionSummary]:
        """``GET /v1/sessions``: every live session, most recently used first (an admin key's call:
        ``PermissionDeniedError`` for a client key)."""
        doc = self._request("GET", "/v1/sessions", idempotent=True).json()
        return [_from_dict(SessionSummary, s) for s in doc["sessions"]]

    def reconstruct_with_info(
        self,
        frames: Sequence[Any],
        *,
        format: str = "glb",
        resolution: int | None = None,
        method: str = "sparse",
        center: Sequence[float] | None = None,
        sensor_pose: Any = None,
        views: int | None = None,
        blend: int | None = None,
    ) -> tuple[bytes, MeshInfo]:
        """``POST /v1/reconstruct`` with an .npz of the clouds (oldest first): mesh bytes and facts.

        ``sensor_pose``: the clouds are in that sensor's frame (4x4 world-from-sensor). ``views`` /
        ``blend``: the call's test-time quality (None: the server's)."""
        arrays = {f"frame_{i:04d}": _points(f, f"frames[{i}]") for i, f in enumerate(frames)}
        if center is not None:
            arrays["center"] = np.asarray(center, dtype=np.float64)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        params: dict[str, Any] = {"format": format, "method": method, **quality_params(views, blend)}
        if resolution:
            params["resolution"] = resolution
        if sensor_pose is not None:
            params["sensor_pose"] = pose_param(sensor_pose)
        r = self._request(
            "POST",
            "/v1/reconstruct",
            idempotent=True,
            params=params,
            content=buf.getvalue(),
            headers={"Content-Type": NPZ},
        )
        return r.content, MeshInfo.from_headers(r.headers)


class Session(SessionConveniences):
    """One streaming session; a context manager that deletes it on exit."""

    def __init__(self, client: ParcoClient, session_id: str):
        self.client = client
        self.id = session_id
        self.path = f"/v1/sessions/{session_id}"

    def __repr__(self) -> str:
        return f"Session({self.id!r})"

    def info(self) -> SessionInfo:
        """``GET /v1/sessions/{id}``."""
        return _from_dict(SessionInfo, self.client._request("GET", self.path, idempotent=True).json())

    def push(self, points: Any, frame_idx: int | None = None, sensor_pose: Any = None) -> FrameAck:
        """Send one (N, 3) cloud in world meters, or in a sensor's frame with its 4x4 world-from-sensor
        ``sensor_pose`` (default: the session's). Retried only with an explicit ``frame_idx``."""
        params: dict[str, Any] = {} if frame_idx is None else {"frame_idx": int(frame_idx)}
        if sensor_pose is not None:
            params["sensor_pose"] = pose_param(sensor_pose)
        r = self.client._request(
            "POST",
            f"{self.path}/frames",
            idempotent=frame_idx is not None,
            params=params,
            content=npy_bytes(_points(points)),
            headers={"Content-Type": NPY},
        )
        return _from_dict(FrameAck, {**r.json(), "replayed": r.headers.get("parco-replayed") == "true"})

    def mesh_with_info(
        self,
        format: str = "glb",
        resolution: int | None = None,
        method: str = "sparse",
        *,
        views: int | None = None,
        blend: int | None = None,
    ) -> tuple[bytes, MeshInfo]:
        """The current window's surface as file bytes, and its facts (genus, frame index, residual ...);
        ``views`` / ``blend``: the call's test-time quality (None: the server's)."""
        params: dict[str, Any] = {"format": format, "method": method, **quality_params(views, blend)}
        if resolution:
            params["resolution"] = resolution
        r = self.client._request("GET", f"{self.path}/mesh", idempotent=True, params=params)
        return r.content, MeshInfo.from_headers(r.headers)

    def sdf_grid(
        self, resolution: int = 64, *, views: int | None = None, blend: int | None = None
    ) -> tuple[np.ndarray, np.ndarray, float]:
        """(grid (R, R, R) float32 meters indexed [ix, iy, iz], origin (3,) meters, voxel size meters)."""
        params = {"resolution": resolution, "format": "npy", **quality_params(views, blend)}
        r = self.client._request("GET", f"{self.path}/sdf", idempotent=True, params=params)
        origin = np.array([float(v) for v in r.headers["parco-origin"].split(",")])
        return load_npy(r.content), origin, float(r.headers["parco-voxel-size"])

    def query(self, points: Any, *, views: int | None = None, blend: int | None = None) -> np.ndarray:
        """Signed distances (Q,) float32, meters (negative inside), at (Q, 3) world points."""
        r = self.client._request(
            "POST",
            f"{self.path}/sdf",
            idempotent=True,
            params={"format": "npy", **quality_params(views, blend)},
            content=npy_bytes(_points(points)),
            headers={"Content-Type": NPY},
        )
        return load_npy(r.content)

    def close(self) -> None:
        """``DELETE /v1/sessions/{id}`` (idempotent; a session that already ended is fine)."""
        try:
            self.client._request("DELETE", self.path, idempotent=True)
        except GoneError:
            pass


__all__ = [
    "DEFAULT_URL",
    "Conveniences",
    "FrameAck",
    "MeshInfo",
    "ParcoClient",
    "Session",
    "SessionConveniences",
    "SessionInfo",
    "SessionSummary",
    "load_trimesh",
]
