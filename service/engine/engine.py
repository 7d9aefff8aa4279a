"""The torch-free inference engine: world-frame point clouds in, a window's SDF and its mesh out.

One frame's path: ``prepare`` validates the cloud (finite (N, 3) meters), maps it to model units with
the manifest's ``ModelFrame`` (optionally around a per-request / per-session centre), crops it to the
model domain and brings it to the trained point count with ``fixed_count`` and a fixed seed (the
training windows use the same function with a random generator), then ``encoder.onnx`` turns it into a
code. A window of cached codes goes through ``aggregator.onnx`` to z and ``modulator.onnx`` to the
window's sine-MLP parameters: an ``SDFField``. Meshing is ``model.geometry.meshing.mesh_sdf`` (sparse
narrow band by default, dense as the reference) on the field, with normals from the exact SDF gradient;
the mesh comes back in the caller's world frame (meters).

The field's SDF runs in numpy on a thread pool (``service.engine.siren``, the fast path) or through
``decoder.onnx`` in onnxruntime (the reference; ``EngineConfig.backend``). Both compute the exported
function; the tests hold them to 1e-4 model units of each other and of torch.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from export.manifest import AGGREGATOR, DECODER, DECODER_GRAD, ENCODER, MODULATOR, Manifest
from model.geometry.frames import ModelFrame
from model.geometry.mesh import FORMATS, Mesh
from model.geometry.meshing import MeshingStats, mesh_sdf
from model.geometry.sampling import fixed_count
from model.geometry.topology import TopologyFacts
from service.engine import siren
from service.engine.bundle import DEFAULT_MODEL_DIR, Bundle, load_bundle
from service.engine.errors import (
    InvalidCenterError,
    InvalidMeshRequestError,
    InvalidPointsError,
    InvalidWindowError,
    TooFewPointsError,
    TooManyPointsError,
)

MIN_POINTS = 16
"""Fewest points a frame may have (inside the domain); raised to the encoder's k-NN size if larger."""
MAX_POINTS = 250_000
"""Most points a frame may have (bounds the work and memory of one request)."""
MIN_RESOLUTION, MAX_RESOLUTION = 8, 512
"""Lattice points per axis accepted by ``mesh``."""
METHODS = ("sparse", "dense")
BACKENDS = ("numpy", "onnxruntime")


@dataclass(frozen=True)
class EngineConfig:
    """How the engine runs; the defaults are tuned for the 2-core CPU this project targets."""

    backend: str = "numpy"
    """SDF evaluator: "numpy" (fast path) or "onnxruntime" (decoder.onnx, the reference)."""
    workers: int = 0
    """Threads evaluating SDF blocks (0: min(2, cpu count))."""
    block: int = siren.DEFAULT_BLOCK
    """Query rows per numpy task."""
    ort_block: int = 8192
    """Query rows per onnxruntime decoder call."""
    encoder_threads: int = 2
    """onnxruntime intra-op threads of the encoder / aggregator / modulator sessions."""
    min_points: int = MIN_POINTS
    """Fewest points per frame (raised to the encoder's k if that is larger)."""
    max_points: int = MAX_POINTS
    """Most points per frame."""
    seed: int = 0
    """Seed of the deterministic reduction to the trained point count (same cloud -> same subset)."""
    chunk: int = 65536
    """Points per call from the mesher to the field (bounds memory; the field splits it into blocks)."""


@dataclass(frozen=True)
class PreparedFrame:
    """A validated frame in model units, at the trained point count."""

    points: np.ndarray
    """(N_trained, 3) float32 model units."""
    n_input: int
    """Points received."""
    n_inside: int
    """Of those, inside the model domain (the rest were dropped)."""


@dataclass
class Reconstruction:
    """One extracted surface in world meters, with what it cost."""

    mesh: Mesh
    """World-frame mesh (meters) with unit outward vertex normals from the SDF gradient."""
    stats: MeshingStats
    """Resolution, method, SDF evaluations and meshing times."""
    timings: dict[str, float] = field(default_factory=dict)
    """Seconds per stage (encode, aggregate, modulate, mesh, total) where this call ran them."""

    @property
    def is_empty(self) -> bool:
        """True when the field has no zero crossing in the domain (no surface, not an error)."""
        return self.mesh.is_empty

    @property
    def topology(self) -> TopologyFacts:
        return self.mesh.topology

    def to_bytes(self, format: str = "glb") -> bytes:
        """GLB (``model/gltf-binary``), PLY or OBJ bytes of the world-frame mesh."""
        fmt = str(format).lower().lstrip(".")
        if fmt not in FORMATS:
            raise InvalidMeshRequestError(f"unknown mesh format {format!r}; expected one of {list(FORMATS)}")
        return self.mesh.to_bytes(fmt)

    def summary(self) -> dict[str, Any]:
        """JSON-ready facts: emptiness, topology, sizes, cost."""
        return {
            "empty": self.is_empty,
            "topology": self.topology.to_dict(),
            "stats": self.stats.to_dict(),
            "timings": dict(self.timings),
        }


class SDFField:
    """One window's signed distance function; model units in, model units out."""

    def __init__(self, engine: Engine, z: np.ndarray, onnx_params: list[np.ndarray]):
        self.engine = engine
        self.z = z
        """(d,) the window's latent code."""
        self.onnx_params = dict(zip(engine.manifest.siren.param_names, onnx_params, strict=True))
        """The modulator's outputs, as decoder.onnx takes them."""
        self.params = siren.SirenParams.from_onnx(engine.manifest.siren.param_names, onnx_params)
        """The same parameters laid out for the numpy evaluator."""

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """(Q, 3) model units -> (Q,) float32 signed distance (negative inside)."""
        x = np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3))
        e = self.engine
        if e.cfg.backend == "numpy":
            return siren.evaluate(e.pool, self.params, x, e.cfg.block)
        out = np.empty(len(x), np.float32)

        def run(s: int, t: int) -> None:
            out[s:t] = e.sessions[DECODER].run(None, {"points": x[s:t], **self.onnx_params})[0]

        e.pool.map(run, len(x), e.cfg.ort_block)
        return out

    def sdf_and_grad(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Q, 3) -> f (Q,), exact spatial gradient (Q, 3)."""
        x = np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3))
        e = self.engine
        if e.cfg.backend == "numpy":
            return siren.evaluate_grad(e.pool, self.params, x, e.cfg.block)
        f = np.empty(len(x), np.float32)
        g = np.empty((len(x), 3), np.float32)

        def run(s: int, t: int) -> None:
            f[s:t], g[s:t] = e.sessions[DECODER_GRAD].run(None, {"points": x[s:t], **self.onnx_params})

        e.pool.map(run, len(x), e.cfg.ort_block)
        return f, g

    def normals(self, points: np.ndarray) -> np.ndarray:
        """(Q, 3) unit outward normals: the normalised SDF gradient."""
        g = self.sdf_and_grad(points)[1].astype(np.float64)
        return g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)

    def sdf_world(self, points_world: np.ndarray, center: np.ndarray | None = None) -> np.ndarray:
        """(Q, 3) meters -> (Q,) signed distance in meters."""
        e = self.engine
        x = e.frame.to_model(e._points(points_world, check_count=False), e.center(center))
        return self.sdf(x) * np.float32(e.frame.scale)


class Engine:
    """Loads a bundle once; then encodes frames, aggregates windows and meshes their surfaces.

    Thread-safe: onnxruntime sessions and the block pool may be used from several request threads.
    """

    def __init__(self, bundle: Bundle, cfg: EngineConfig = EngineConfig()):
        if cfg.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {cfg.backend!r}")
        self.bundle = bundle
        self.cfg = cfg
        self.manifest: Manifest = bundle.manifest
        self.frame: ModelFrame = bundle.frame
        self.window = int(self.manifest.window)
        self.points_per_frame = int(self.manifest.points_per_frame)
        self.code_dim = int(self.manifest.code_dim)
        self.min_points = max(int(cfg.min_points), int(bundle.config.encoder.k))
        self.max_points = int(cfg.max_points)
        self.pool = siren.BlockPool(cfg.workers or None)
        self.sessions = {
            role: bundle.session(role, cfg.encoder_threads) for role in (ENCODER, AGGREGATOR, MODULATOR)
        }
        self.sessions.update({role: bundle.session(role, 1) for role in (DECODER, DECODER_GRAD)})

    @classmethod
    def load(cls, directory: str | Path = DEFAULT_MODEL_DIR, cfg: EngineConfig = EngineConfig()) -> Engine:
        """Verify and load a bundle folder (default: the bundled model)."""
        return cls(load_bundle(directory), cfg)

    def close(self) -> None:
        self.pool.close()

    # ---- inputs ------------------------------------------------------------------------------------

    def center(self, center: Sequence[float] | np.ndarray | None) -> np.ndarray:
        """The world point (m) that maps to the model origin: the manifest's, or a validated override."""
        if center is None:
            return np.asarray(self.frame.center, np.float64)
        try:
            c = np.asarray(center, dtype=np.float64)
        except (TypeError, ValueError):
            raise InvalidCenterError("center must be three numbers (meters)") from None
        if c.shape != (3,):
            raise InvalidCenterError(f"center must have shape (3,), got {c.shape}")
        if not np.isfinite(c).all():
            raise InvalidCenterError("center contains non-finite values")
        return c

    def _points(self, points: Any, check_count: bool = True) -> np.ndarray:
        try:
            p = np.asarray(points, dtype=np.float64)
        except (TypeError, ValueError):
            raise InvalidPointsError("points must be a numeric array of shape (N, 3), meters") from None
        if p.ndim != 2 or p.shape[1] != 3:
            raise InvalidPointsError(f"points must have shape (N, 3), got {p.shape}")
        if check_count and len(p) > self.max_points:
            raise TooManyPointsError(f"{len(p)} points in one frame; at most {self.max_points} are accepted")
        bad = ~np.isfinite(p).all(axis=1)
        if bad.any():
            raise InvalidPointsError(
                f"{int(bad.sum())} of {len(p)} points have non-finite coordinates (NaN or inf)"
            )
        if check_count and len(p) < self.min_points:
            raise TooFewPointsError(f"{len(p)} points in one frame; at least {self.min_points} are needed")
        return p

    def prepare(self, points: Any, center: Sequence[float] | np.ndarray | None = None) -> PreparedFrame:
        """Validate a world-frame cloud (M, 3) meters and bring it to the model's input (N_trained, 3)."""
        p = self._points(points)
        c = self.center(center)
        x = self.frame.to_model(p, c)  # (M, 3) float32
        inside = self.frame.contains(x)
        n_inside = int(inside.sum())
        if n_inside < self.min_points:
            h = self.frame.half_extent * self.frame.scale
            raise TooFewPointsError(
                f"only {n_inside} of {len(p)} points lie inside the model domain (a cube of half side "
                f"{h:.3f} m around {np.round(c, 4).tolist()} m); at least {self.min_points} are needed. "
                "Are the coordinates meters in the table frame, and is the centre right?"
            )
        rng = np.random.default_rng(self.cfg.seed)  # fresh per frame: the same cloud gives the same subset
        x = fixed_count(x[inside] if n_inside < len(x) else x, self.points_per_frame, rng)
        return PreparedFrame(points=np.ascontiguousarray(x, np.float32), n_input=len(p), n_inside=n_inside)

    # ---- codes -------------------------------------------------------------------------------------

    def encode_prepared(self, frame: PreparedFrame) -> np.ndarray:
        """(N, 3) model units -> code (d,)."""
        return self.sessions[ENCODER].run(None, {"points": frame.points})[0]

    def encode_frame(self, points: Any, center: Sequence[float] | np.ndarray | None = None) -> np.ndarray:
        """One world-frame cloud (M, 3) meters -> its frame code (d,)."""
        return self.encode_prepared(self.prepare(points, center))

    def encode_window(
        self, clouds: Sequence[Any], center: Sequence[float] | np.ndarray | None = None
    ) -> np.ndarray:
        """A window of world-frame clouds, oldest first -> codes (T', d)."""
        self._check_window_length(len(clouds))
        return np.stack([self.encode_frame(c, center) for c in clouds])

    def _check_window_length(self, n: int) -> None:
        if n < 1:
            raise InvalidWindowError("a window needs at least one frame")
        if n > self.window:
            raise InvalidWindowError(f"{n} frames in one window; the model takes at most T = {self.window}")

    def aggregate(self, codes: np.ndarray) -> np.ndarray:
        """Codes (T', d), oldest first, 1 <= T' <= T -> z (d,)."""
        c = np.asarray(codes, np.float32)
        if c.ndim != 2 or c.shape[1] != self.code_dim:
            raise InvalidWindowError(f"codes must have shape (T', {self.code_dim}), got {c.shape}")
        self._check_window_length(len(c))
        return self.sessions[AGGREGATOR].run(None, {"codes": np.ascontiguousarray(c)})[0]

    def field(self, z: np.ndarray) -> SDFField:
        """z (d,) -> the window's SDF (the modulator runs once here)."""
        z = np.ascontiguousarray(np.asarray(z, np.float32).reshape(self.code_dim))
        return SDFField(self, z, self.sessions[MODULATOR].run(None, {"z": z}))

    def window_field(
        self, clouds: Sequence[Any], center: Sequence[float] | np.ndarray | None = None
    ) -> SDFField:
        """World-frame clouds, oldest first -> the window's SDF."""
        return self.field(self.aggregate(self.encode_window(clouds, center)))

    # ---- surfaces ----------------------------------------------------------------------------------

    def mesh(
        self,
        sdf_field: SDFField,
        resolution: int = 128,
        method: str = "sparse",
        center: Sequence[float] | np.ndarray | None = None,
    ) -> Reconstruction:
        """Marching cubes of a field over the model domain, returned in world meters around ``center``."""
        if method not in METHODS:
            raise InvalidMeshRequestError(f"method must be one of {list(METHODS)}, got {method!r}")
        if isinstance(resolution, bool) or not isinstance(resolution, int | np.integer):
            raise InvalidMeshRequestError(f"resolution must be an integer, got {resolution!r}")
        if not MIN_RESOLUTION <= resolution <= MAX_RESOLUTION:
            raise InvalidMeshRequestError(
                f"resolution must be in [{MIN_RESOLUTION}, {MAX_RESOLUTION}], got {resolution}"
            )
        c = self.center(center)
        t0 = time.perf_counter()
        mesh, stats = mesh_sdf(
            sdf_field.sdf,
            self.frame,
            int(resolution),
            method=method,
            normals_fn=sdf_field.normals,
            chunk=self.cfg.chunk,
        )
        world = mesh.transformed(self.frame.scale, c)  # normals are unchanged by a similarity transform
        return Reconstruction(mesh=world, stats=stats, timings={"mesh": time.perf_counter() - t0})

    def reconstruct(
        self,
        clouds: Sequence[Any],
        center: Sequence[float] | np.ndarray | None = None,
        resolution: int = 128,
        method: str = "sparse",
    ) -> Reconstruction:
        """A window of world-frame clouds (oldest first) -> the newest frame's surface, world meters."""
        t0 = time.perf_counter()
        codes = self.encode_window(clouds, center)
        t1 = time.perf_counter()
        z = self.aggregate(codes)
        t2 = time.perf_counter()
        f = self.field(z)
        t3 = time.perf_counter()
        rec = self.mesh(f, resolution, method, center)
        rec.timings = {
            "encode": t1 - t0,
            "aggregate": t2 - t1,
            "modulate": t3 - t2,
            **rec.timings,
            "total": time.perf_counter() - t0,
        }
        return rec

    def stream(
        self, center: Sequence[float] | np.ndarray | None = None, window: int | None = None
    ) -> FrameStream:
        """A sliding window of cached frame codes (one per session), ``window`` <= T frames long."""
        return FrameStream(self, center, window)


class FrameStream:
    """The last T frames of one stream as cached codes: adding a frame encodes only that frame."""

    def __init__(
        self, engine: Engine, center: Sequence[float] | np.ndarray | None = None, window: int | None = None
    ):
        self.engine = engine
        self.center = engine.center(center)
        """World point (m) mapped to the model origin for this stream."""
        self.window = engine.window if window is None else int(window)
        """Frames kept (the model's T unless a shorter window was asked for)."""
        engine._check_window_length(self.window)
        self._codes: collections.deque[np.ndarray] = collections.deque(maxlen=self.window)
        self._field: SDFField | None = None
        self._lock = threading.Lock()
        self.frames_seen = 0
        """Frames added since creation or the last reset."""

    def __len__(self) -> int:
        return len(self._codes)

    @property
    def codes(self) -> np.ndarray:
        """(T', d) cached codes, oldest first."""
        with self._lock:
            if not self._codes:
                return np.zeros((0, self.engine.code_dim), np.float32)
            return np.stack(self._codes)

    def add_frame(self, points: Any) -> PreparedFrame:
        """Validate and encode one world-frame cloud and push its code (the oldest drops out at T)."""
        prepared = self.engine.prepare(points, self.center)
        code = self.engine.encode_prepared(prepared)
        with self._lock:
            self._codes.append(code)
            self._field = None
            self.frames_seen += 1
        return prepared

    def field(self) -> SDFField:
        """The current window's SDF (aggregated once per new frame)."""
        with self._lock:
            if self._field is None:
                if not self._codes:
                    raise InvalidWindowError("the stream has no frames yet; add a frame first")
                self._field = self.engine.field(self.engine.aggregate(np.stack(self._codes)))
            return self._field

    def mesh(self, resolution: int = 128, method: str = "sparse") -> Reconstruction:
        """The current window's surface in world meters."""
        return self.engine.mesh(self.field(), resolution, method, self.center)

    def reset(self) -> None:
        with self._lock:
            self._codes.clear()
            self._field = None
            self.frames_seen = 0
