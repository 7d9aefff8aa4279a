"""The torch-free inference engine: world-frame point clouds in, a window's SDF and its mesh out.

One frame's path: ``validate_points`` checks the cloud (a finite (N, 3) array of meters within the
point-count limits: the one validation every cloud and query passes; a ``sensor_pose`` then maps it
from the sensor's frame to the world), ``prepare`` maps it to model units with the manifest's
``ModelFrame`` around the window's anchor (the canonical frame: ``observation_anchor`` of the
window's newest cloud, for models trained that way; the manifest's fixed centre for older ones; a
caller's ``center`` always wins), crops it to the model domain and brings it to the trained point
count with ``fixed_count`` and a fixed seed (the training windows use the same function with a random
generator), then ``encoder.onnx`` turns it into a code. A window of cached codes goes through
``aggregator.onnx`` to z and ``modulator.onnx`` to the window's sine-MLP parameters: an ``SDFField``.
Meshing is ``parco.core.meshing.mesh_sdf`` (sparse narrow band by default, dense as the reference) on
the field, with normals from the exact SDF gradient; the mesh comes back in the caller's world frame
(meters), with the observation residual of the window's newest frame (``Residual``). A ``FrameStream``
(``stream.py``) keeps what it derives from its window (the field, the residual, the last mesh) until a
frame arrives; every stage is written into the caller's ``Timings``.

The field's SDF runs in numpy on a thread pool (``parco.service.engine.siren``, the fast path) or through
``decoder.onnx`` in onnxruntime (the reference; ``EngineConfig.backend``). Both compute the exported
function; the tests hold them to 1e-4 model units of each other and of torch.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from parco.core.frames import ModelFrame, observation_anchor, observation_scale
from parco.core.layer import surface_variation
from parco.core.manifest import AGGREGATOR, DECODER, DECODER_GRAD, ENCODER, MODULATOR, Manifest
from parco.core.mesh import FORMATS, Mesh
from parco.core.meshing import MeshingStats, dense_grid, mesh_sdf
from parco.core.metrics import principal_size
from parco.core.sampling import cap, fixed_count, split_count
from parco.core.topology import TopologyFacts
from parco.service.engine import cancel, siren
from parco.service.engine.bundle import DEFAULT_MODEL_DIR, Bundle, load_bundle
from parco.service.engine.errors import (
    InvalidCenterError,
    InvalidMeshRequestError,
    InvalidPointsError,
    InvalidQualityError,
    InvalidSensorPoseError,
    InvalidWindowError,
    NonFinitePointsError,
    NoPointsError,
    PointsShapeError,
    TooFewPointsError,
    TooManyPointsError,
)
from parco.service.engine.refine import RefineConfig, refine_path
from parco.service.engine.rescale import RescaleConfig, scaled_points
from parco.service.engine.timing import Timings
from parco.service.engine.views import beyond_cube, view_rotations

if TYPE_CHECKING:
    from parco.service.engine.stream import FrameStream

MIN_POINTS = 16
"""Fewest points a frame may have (inside the domain); raised to the encoder's k-NN size if larger."""
MAX_POINTS = 250_000
"""Most points a frame may have (bounds the work and memory of one request)."""
MAX_COORDINATE_M = 1e6
"""Largest |x|, |y| or |z| of a point, in meters (422 beyond): far past any scene, and far short of
where the field's float32 arithmetic overflows into NaN (1e300 m, 3e38 m)."""
MIN_RESOLUTION, MAX_RESOLUTION = 8, 512
"""Lattice points per axis accepted by ``mesh``."""
METHODS = ("sparse", "dense")
BACKENDS = ("numpy", "onnxruntime")


def _check_resolution(resolution: Any) -> None:
    if isinstance(resolution, bool) or not isinstance(resolution, int | np.integer):
        raise InvalidMeshRequestError(f"resolution must be an integer, got {resolution!r}")
    if not MIN_RESOLUTION <= resolution <= MAX_RESOLUTION:
        raise InvalidMeshRequestError(
            f"resolution must be in [{MIN_RESOLUTION}, {MAX_RESOLUTION}], got {resolution}"
        )


def as_point(c: Any) -> tuple[float, float, float]:
    """A world point (3 numbers) as a tuple of Python floats, for answers and snapshots."""
    x, y, z = (float(v) for v in c)
    return x, y, z


@dataclass(frozen=True)
class EngineConfig:
    """How the engine runs; the defaults are tuned for the 2-core CPU this project targets."""

    backend: str = "numpy"
    """SDF evaluator: "numpy" (fast path) or "onnxruntime" (decoder.onnx, the reference)."""
    workers: int = 0
    """Threads evaluating SDF blocks (0: min(2, cpu count))."""
    view_workers: int = 0
    """Threads refining and guarding a window's test-time views side by side (0: as many as ``workers``,
    at most one per view; 1: one view after another). The served field is the same either way."""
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
    reanchor_m: float = 0.01
    """A stream keeps its anchor (and its cached codes) until the newest cloud's anchor moves farther
    than this (m); the models are trained with the centre jittered by as much."""
    residual_alarm_mm: float = 5.0
    """A reconstruction whose median observation residual exceeds this is flagged ``fits: false``."""
    residual_p90_alarm_mm: float = 8.0
    """... and so is one whose 90th-percentile residual exceeds this: a cloud that fills a volume (a
    blob of points) leaves many points off any surface even after refinement."""
    volume_alarm: float = 0.14
    """... and so is a newest cloud whose surface variation (``core/layer.py``: 0 for points on a
    surface, about 0.2 and more for a volume) exceeds this, whatever the residual: the refinement and the
    views can pass a surface through a few hundred points of a blob. Measured on the prepared points
    (the N the network sees and the held-out ones): at most 0.104 on 2,479 camera and masking clouds of
    the training data, ``data/select`` and both suites, at least 0.189 on 40 blobs and boxes
    (``python -m parco.bench.layer``, ``results/v2/layer.json``)."""
    refine: RefineConfig = RefineConfig(
        steps=40,
        reference_points=512,
        guard_resolution=48,
        fallback_steps=(20, 10),
        open_ratio=0.5,
        window_below=None,
    )
    """Test-time refinement of each window's FiLM shifts towards its newest frame (``refine.py``),
    shortened or undone when it changes the surface's topology at 48^3 (the guard, which lets it open
    a hole the points ask for). A newest frame with fewer points than the bundle's trained count (512
    for the bundled model; below it the prepared points repeat) is fitted with the window's older
    frames' points too (``window_below`` None, ``Engine.window_below``: on ``data/select`` at 512, CD
    6.16 -> 6.05 mm with TSR and F up, against never;
    always was worse). ``RefineConfig(steps=0)`` serves the feed-forward field alone."""
    blend: int = 3
    """Test-time views averaged into the served field (``BlendedField``): the chosen view and up to
    ``blend`` - 1 more whose guarded surface has its topology, closest to the newest frame first, served
    where the mean's surface keeps that topology at the guard's resolution and fits the newest frame
    where the chosen view does; 1: the chosen view alone. 3 was chosen over 1 on ``data/select`` (CD
    6.70 -> 6.45 mm, F +0.009, one window's genus lost) for one evaluation per blended view of every SDF
    value."""
    views: int = 5
    """Test-time views (``views.py``): the window is encoded, modulated and refined in this many
    orientations (the first is the window as sent) and, of the views whose surface has a hole, the one
    with the lowest median residual at the newest frame is served (``served_field``); 1: the window as
    sent, alone. Each view costs one encoding of the window and one refinement (and its guard); 5 was
    chosen over 3 on ``data/select`` (CD 6.97 -> 6.70 mm) for about 1.3-1.5x the end-to-end time."""
    rescale: RescaleConfig = RescaleConfig()
    """Test-time rescaling (``rescale.py``): a window whose served surface is far larger or smaller than
    the bundle's trained bands (``Manifest.band_size_m``) is served again scaled into their sizes."""
    companion: str | None = None
    """A second bundle folder (``Engine.companion``): its served field, from the same prepared window
    with the same refinement and views, is averaged with this bundle's where their guarded surfaces
    have the same topology, the mean's surface keeps it and still fits the newest frame where this
    bundle's does (``Engine._blend``); else this bundle's field alone. Off (None) by default: twice the
    work of a window. With stage 14's weights beside stage 7's (the default then), on ``data/select``
    and ``data/select_shifted``: TSR unchanged, CD -0.24 and -0.47 mm (README "A companion model")."""
    companion_views: int = 0
    """With a companion: 0 averages its whole served field with this bundle's (above); k > 0 shares the
    test-time views instead: the companion serves the last k of a request's views (at most all but the
    first), this bundle the others, and the choice and the blend run over all of them together, so a
    window costs about what it costs without a companion (``Engine.served_field``)."""
    blend_resolution: int = 0
    """The grid at which a blend's surface must keep the chosen view's topology (``Engine._blend``; the
    chosen view's is the guard's, at ``refine.guard_resolution``); 0: the guard's resolution. A finer grid
    catches a mean that keeps the topology at the guard's 48^3 and changes it at a mesh's 128^3, for one
    more mesh of the blend at that resolution per window."""
    choose_on_fit: bool = False
    """Where the refinement fitted the window's points (a sparse newest frame: ``WindowFit``), rank the
    views by their median |SDF| at those points instead of at the newest frame's (a few dozen points
    tell the guesses of the unseen side apart less well). The residual reported stays the newest
    frame's. Off: on the 69 windows of ``data/select`` below 600 points it lost one window's genus, CD
    +0.03 mm, F -0.001 (``parco evaluate --choose-on-fit``; README "A sparse newest frame")."""


@dataclass(frozen=True)
class PreparedFrame:
    """A validated frame in model units, at the trained point count."""

    points: np.ndarray
    """(N_trained, 3) float32 model units."""
    n_input: int
    """Points received."""
    n_inside: int
    """Of those, inside the model domain (the rest were dropped)."""
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """World point (m) the model origin sat at for this frame."""
    held_out: np.ndarray | None = None
    """(H, 3) float32 model units: up to N_trained more of the frame's points inside the domain, ones
    the network and the refinement never see, so the residual can tell a surface that passes through
    the cloud from one refined to pass through the N_trained points it was given. None when the frame
    has no more points (or after a re-centring: only the newest frame's are used)."""

    @property
    def kept_points(self) -> np.ndarray:
        """(N + H, 3) float32: the frame's N points, then its held-out ones: all of the cloud the engine
        keeps (and a store persists)."""
        if self.held_out is None:
            return self.points
        return np.concatenate([self.points, self.held_out])

    @cached_property
    def surface_variation(self) -> float:
        """Surface variation (``core/layer.py``) of ``kept_points``: near 0 when they sample a surface,
        about 0.2 and more when they fill a volume. Unchanged by a view's rotation."""
        return surface_variation(self.kept_points)


@dataclass(frozen=True)
class WindowFit:
    """What the refinement of a window with a sparse newest frame fits instead of that frame's own
    points (``Engine.fit_points``, ``RefineConfig.window_below``)."""

    points: np.ndarray
    """(M, 3) float32 model units of the window, M at most the trained count: distinct points of its
    frames."""
    frames: int
    """How many frames they come from (the window's)."""


@dataclass(frozen=True)
class Quality:
    """How much test-time work one reconstruction gets: the first ``views`` of the engine's test-time
    views are refined and guarded, and the served surface averages up to ``blend`` of them
    (``Engine.served_field``). The engine's own (``EngineConfig.views``, ``blend``) is the default and
    the most a request may ask for (``Engine.quality``): fewer views and no blend answer faster."""

    views: int
    """Test-time views refined (the first is the window as sent)."""
    blend: int
    """Most views averaged into the served surface (at most ``views``; 1: the chosen view alone)."""


@dataclass(frozen=True)
class Residual:
    """How well a reconstruction explains what was seen: |SDF| at the newest frame's points (mm)."""

    median_mm: float
    """Median of |SDF| over the newest frame's points inside the domain (at the trained count)."""
    p90_mm: float
    """90th percentile of the same."""
    fits: bool
    """``median_mm`` and ``p90_mm`` (and the held-out residuals) are within the engine's alarms, so the
    surface passes through the observations, and the newest cloud samples a surface (its
    ``surface_variation`` is within ``volume_alarm``). False for a volume of points (a blob: not a
    band) or a band the model cannot explain. A surface-like cloud that is not a band (a plane, a rod)
    can still fit."""
    feedforward_median_mm: float | None = None
    """The same median before test-time refinement (None when the field was not refined)."""
    refinement: str = "off"
    """What refinement did (``SDFField.refinement``): "off", "applied", "shortened" or "reverted"."""
    view: int = 0
    """Which test-time view was served (``EngineConfig.views``; 0: the window as sent); with a blend,
    the chosen one (the closest of those with a hole)."""
    blend: int = 1
    """How many views the served surface averages (``EngineConfig.blend``; 1: the view alone)."""
    views: int = 1
    """How many test-time views were refined to choose from (``Quality.views``)."""
    refine_frames: int = 0
    """How many frames' points the refinement fitted: 1 (the newest frame), the window's when the
    newest had fewer than ``Engine.window_below`` points (``WindowFit``); 0 when nothing was
    refined (no refinement, or one the guard reverted)."""
    scale: float = 1.0
    """The scale s the window was served at (the bundle's scale frame, ``Engine.window_scale``, or
    ``EngineConfig.rescale``): 1 as sent; above 1 the network saw it s times smaller (a band larger than
    the trained ones), below 1 larger."""
    companion: str = "off"
    """Whether the companion bundle's surface was averaged in (``SDFField.companion``)."""
    size_ratio: float | None = None
    """The served surface's size over the bundle's trained one that the gate measured (``Engine.size_ratio``;
    None with rescaling off). Evaluation reads it; responses carry ``scale``."""
    held_out_median_mm: float | None = None
    """Median |SDF| at the newest frame's held-out points (``PreparedFrame.held_out``), which the
    refinement did not fit to; ``fits`` needs these within the alarms too. None without such points."""
    held_out_p90_mm: float | None = None
    """90th percentile of the same."""
    surface_variation: float | None = None
    """Median surface variation of the newest frame's prepared points (``core/layer.py``): near 0 when
    they sample a surface, about 0.2 and more when they fill a volume; ``fits`` needs it within the
    engine's ``volume_alarm``. None where it was not measured (the guard's weighing of a refinement)."""

    def to_dict(self) -> dict[str, Any]:
        d = {"median_mm": round(self.median_mm, 3), "p90_mm": round(self.p90_mm, 3), "fits": self.fits}
        if self.held_out_median_mm is not None and self.held_out_p90_mm is not None:
            d["held_out_median_mm"] = round(self.held_out_median_mm, 3)
            d["held_out_p90_mm"] = round(self.held_out_p90_mm, 3)
        if self.surface_variation is not None:
            d["surface_variation"] = round(self.surface_variation, 4)
        if self.feedforward_median_mm is not None:
            d["feedforward_median_mm"] = round(self.feedforward_median_mm, 3)
        d["refinement"] = self.refinement
        d["view"] = self.view
        d["blend"] = self.blend
        d["views"] = self.views
        d["refine_frames"] = self.refine_frames
        d["scale"] = round(self.scale, 4)
        d["companion"] = self.companion
        return d


@dataclass
class Reconstruction:
    """One extracted surface in world meters, with what it cost."""

    mesh: Mesh
    """World-frame mesh (meters) with unit outward vertex normals from the SDF gradient."""
    stats: MeshingStats
    """Resolution, method, SDF evaluations and meshing times (the mesher's own report)."""
    timings: Timings = field(default_factory=Timings)
    """Seconds per stage of the call that made it (``reconstruct``: encode, aggregate, modulate, refine,
    mesh; and ``total``): the caller's timing record when it passed one."""
    center: tuple[float, float, float] | None = None
    """World point (m) at the centre of the meshed domain (the window's anchor)."""
    residual: Residual | None = None
    """Observation residual of the window's newest frame, where the caller had it."""
    _files: dict[str, bytes] = field(default_factory=dict, init=False, repr=False)

    @property
    def is_empty(self) -> bool:
        """True when the field has no zero crossing in the domain (no surface, not an error)."""
        return self.mesh.is_empty

    @property
    def topology(self) -> TopologyFacts:
        return self.mesh.topology

    def to_bytes(self, format: str = "glb") -> bytes:
        """GLB (``model/gltf-binary``), PLY or OBJ bytes of the world-frame mesh (written once per format:
        a reconstruction is not changed after it is made)."""
        fmt = str(format).lower().lstrip(".")
        if fmt not in FORMATS:
            raise InvalidMeshRequestError(f"unknown mesh format {format!r}; expected one of {list(FORMATS)}")
        if fmt not in self._files:
            self._files[fmt] = self.mesh.to_bytes(fmt)
        return self._files[fmt]

    def file(self, format: str, timings: Timings) -> bytes:
        """``to_bytes(format)`` with the topology computed as well, on the calling thread: what a caller
        sending the file with its facts needs (stages ``serialize`` and ``topology``)."""
        with timings.stage("serialize"):
            data = self.to_bytes(format)
        with timings.stage("topology"):
            self.topology  # noqa: B018 - computed (and kept by the mesh) here, not where it is read
        return data


@dataclass(frozen=True)
class Grid:
    """A field sampled on the model domain's lattice, in world meters."""

    sdf: np.ndarray
    """(R, R, R) float32 signed distance, meters, indexed [ix, iy, iz]."""
    origin: np.ndarray
    """(3,) world position (m) of ``sdf[0, 0, 0]``: the domain's lower corner."""
    voxel_size: float
    """Lattice spacing, meters: ``sdf[i, j, k]`` is at ``origin + voxel_size * (i, j, k)``."""
    center: tuple[float, float, float]
    """World point (m) at the centre of the domain."""


@dataclass(frozen=True)
class SdfValues:
    """A field's signed distances at world points."""

    sdf: np.ndarray
    """(Q,) float32 meters, negative inside."""
    outside: int
    """Points outside the model domain (their values are extrapolated by the network, not reconstructed)."""
    center: tuple[float, float, float]
    """World point (m) at the centre of the domain."""


def _unit(g: np.ndarray) -> np.ndarray:
    g = np.asarray(g, np.float64)
    return g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)


def _level_set_topology(sdf_fn: Any, engine: Engine, resolution: int) -> tuple[int, int]:
    """(genus, components) of an SDF's zero level set over the model domain at ``resolution``."""
    mesh, _ = mesh_sdf(sdf_fn, engine.frame, resolution, chunk=engine.cfg.chunk)
    return mesh.topology.genus, mesh.topology.components


class SDFField:
    """One window's signed distance function; model units in, model units out."""

    companion: str = "off"
    """Whether the companion bundle's field was averaged in (``Engine.served_field``): "off" (no
    companion, or a quality without blending), "blended" or "declined" (the blend rules kept this
    bundle's alone)."""
    size_ratio: float | None = None
    """Its surface's size over the bundle's trained one, as the rescaling gate measured it
    (``Engine.served_field``); None where no gate ran."""

    def __init__(
        self,
        engine: Engine,
        z: np.ndarray,
        onnx_params: list[np.ndarray],
        center: np.ndarray | None = None,
        rotation: np.ndarray | None = None,
        view: int = 0,
    ):
        self.engine = engine
        self.z = z
        """(d,) the window's latent code."""
        self.rotation = None if rotation is None else np.asarray(rotation, np.float32).reshape(3, 3)
        """The view's rotation R (``views.py``): the network saw the window's points x as R x, so this
        field is f(x) = g(R x) with g the sine MLP; None for the identity view."""
        self.view = int(view)
        """Which of the engine's views this is (0: the window as it was sent)."""
        self.center = engine.center(None) if center is None else np.asarray(center, np.float64)
        """World point (m) at the model origin of this field (the window's anchor)."""
        self.onnx_params = dict(zip(engine.manifest.siren.param_names, onnx_params, strict=True))
        """The modulator's outputs, as decoder.onnx takes them."""
        self.params = siren.SirenParams.from_onnx(engine.manifest.siren.param_names, onnx_params)
        """The same parameters laid out for the numpy evaluator."""
        self.feedforward_residual_mm: float | None = None
        """Median |SDF| (mm) at the refined-to frame's points before refinement."""
        self.refinement = "off"
        """What ``refine_to`` did: "off" (not asked to), "applied", "shortened" (the full refinement
        changed the surface's genus or components, a shorter stretch of it did not), or "reverted"
        (every stretch did, so the feed-forward field stays)."""
        self.refine_steps = 0
        """Refinement steps the served biases took (0: feed-forward)."""
        self.refine_frames = 0
        """How many frames' points the served biases were refined to (``Residual.refine_frames``)."""
        self.guard_topology: tuple[int, int] | None = None
        """(genus, components) of the served parameters' surface at the guard's resolution, as the guard
        measured it; None where no guard ran (no refinement, or ``guard_resolution`` 0)."""
        self.scale = 1.0
        """The scale the window was served at (``ScaledField``; 1: as sent)."""

    @property
    def blended(self) -> int:
        """How many views the field averages (``BlendedField``; 1: one view)."""
        return 1

    def refine_to(
        self, frame: PreparedFrame, timings: Timings | None = None, fit: WindowFit | None = None
    ) -> SDFField:
        """Refine this field's biases towards a frame's points (``EngineConfig.refine``), in place,
        unless the topology guard undoes it; stages ``refine`` and ``guard`` go into ``timings``.
        ``fit``: the points to fit instead of ``frame.points`` (``Engine.fit_points``: a sparse newest
        frame's with the window's older ones); the residuals the guard weighs stay ``frame``'s.

        The guard meshes the feed-forward field and the refined one at ``guard_resolution``; when
        the refined surface does not pass (``_passes_guard``) it tries the shorter stretches of the
        same refinement (``fallback_steps``, longest first) and keeps the first that passes
        ("shortened"), or the feed-forward field ("reverted")."""
        cfg = self.engine.cfg.refine
        if cfg.steps <= 0 or self.refinement != "off":
            return self
        t = Timings() if timings is None else timings
        at = (*reversed(cfg.shorter_steps), cfg.steps)
        with t.stage("refine"):
            self.feedforward_residual_mm = self.engine.residual(self, frame).median_mm
            target = frame.points if fit is None else fit.points
            path = refine_path(self.params, self.local(target), self.engine.frame.half_extent, cfg, at)
        steps, p = at[-1], path[-1]
        if cfg.guard_resolution:
            with t.stage("guard"):
                reference = self._topology(self.params, cfg.guard_resolution)
                measured = (
                    (s, q, self._topology(q, cfg.guard_resolution))
                    for s, q in zip(reversed(at), reversed(path), strict=True)
                )
                passing = (
                    (s, q, topo) for s, q, topo in measured if self._passes_guard(q, topo, reference, frame)
                )
                steps, p, self.guard_topology = next(passing, (0, self.params, reference))
            if steps == 0:
                self.refinement = "reverted"
                return self
        self.params = p
        # The same parameters for decoder.onnx (names as in SirenParams.from_onnx: b0 .. b{L-1}, b_out;
        # with a refined scale also w0, transposed there, and w_out).
        for i, b in enumerate(p.biases):
            self.onnx_params[f"b{i}"] = b.reshape(self.onnx_params[f"b{i}"].shape)
        self.onnx_params["b_out"] = np.asarray(p.b_out, np.float32).reshape(self.onnx_params["b_out"].shape)
        if cfg.scale_lr > 0:
            w0, w_out = self.onnx_params["w0"], self.onnx_params["w_out"]
            self.onnx_params["w0"] = np.ascontiguousarray(p.weights[0].T).reshape(w0.shape)
            self.onnx_params["w_out"] = p.w_out.reshape(w_out.shape)
        self.refine_steps = steps
        self.refine_frames = 1 if fit is None else fit.frames
        self.refinement = "applied" if steps == cfg.steps else "shortened"
        return self

    @property
    def holeless(self) -> bool:
        """Whether the guard measured this field's served surface without a hole (genus 0), which a
        band's surface almost never is (a ring has genus 1, a contact adds more; 1 of the 420 true
        surfaces of both suites and ``data/select`` has none, a tight twist). False where no guard ran."""
        return self.guard_topology is not None and self.guard_topology[0] == 0

    @property
    def refined(self) -> bool:
        """Whether ``refine_to`` moved the biases (both evaluators then use the refined ones)."""
        return self.refine_steps > 0

    def _passes_guard(
        self,
        params: siren.SirenParams,
        topology: tuple[int, int],
        reference: tuple[int, int],
        frame: PreparedFrame,
    ) -> bool:
        """Whether refined parameters may be served: their surface's (genus, components) ``topology``
        is the feed-forward ``reference``, or it opens the ring's hole in a feed-forward surface that has
        none (genus 0 -> one connected surface of genus 1, as a band is) and that opening is what the
        points ask for: the refined field fits them within the alarms and its median residual is at
        most ``open_ratio`` of the feed-forward one. (Not genus 2 or more in one go: that is how
        refinement wraps surfaces around clouds that are not bands, a blob or a box of points.)"""
        cfg = self.engine.cfg
        genus, components = topology
        if (genus, components) == reference:
            return True
        if not (cfg.refine.open_ratio > 0 and reference[0] == 0 and genus == 1 and components == 1):
            return False
        r = self.engine.residual(self, frame, params)
        return r.fits and r.median_mm <= cfg.refine.open_ratio * (self.feedforward_residual_mm or 0.0)

    def _topology(self, params: siren.SirenParams, resolution: int) -> tuple[int, int]:
        """(genus, components) of the zero level set of this field with other sine-MLP parameters."""
        e = self.engine
        return _level_set_topology(
            lambda x: siren.evaluate(e.pool, params, np.ascontiguousarray(x, np.float32), e.cfg.block),
            e,
            resolution,
        )

    def local(self, points: np.ndarray) -> np.ndarray:
        """(Q, 3) model units of the window -> the same points in this view's frame (R x), float32."""
        x = np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3))
        return x if self.rotation is None else np.ascontiguousarray(x @ self.rotation.T)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """(Q, 3) model units -> (Q,) float32 signed distance (negative inside).

        A turned view answers g(R x). Where R x leaves the domain the network was trained on (the
        corners of the window's cube are outside the view's), the value is at least the distance to
        that domain, g taken at the nearest point of it: positive, so no surface is invented there."""
        x = np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3))
        if self.rotation is None:
            return self.sdf_local(x)
        y, h = self.local(x), self.engine.frame.half_extent
        d = beyond_cube(y, h)[1]
        out = d > 0
        if not out.any():
            return self.sdf_local(y)
        f = self.sdf_local(np.clip(y, -h, h))
        f[out] = np.maximum(f[out], d[out])
        return f

    def sdf_and_grad(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Q, 3) -> f (Q,), exact spatial gradient (Q, 3) in the window's frame (``sdf``'s field)."""
        x = np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3))
        if self.rotation is None:
            return self.sdf_and_grad_local(x)
        y, h = self.local(x), self.engine.frame.half_extent
        excess, d = beyond_cube(y, h)
        f, g = self.sdf_and_grad_local(np.clip(y, -h, h))
        g[excess > 0] = 0.0  # the clamped coordinates do not move g
        box = (d > 0) & (d > f)  # beyond the view's cube, where the distance to it is the larger
        if box.any():
            f[box] = d[box]
            g[box] = (np.sign(y[box]) * excess[box] / d[box, None]).astype(np.float32)
        return f, np.ascontiguousarray(g @ self.rotation)

    def sdf_local(self, points: np.ndarray) -> np.ndarray:
        """(Q, 3) points in this view's frame -> g (Q,) float32: the sine MLP itself."""
        x = np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3))
        e = self.engine
        if e.cfg.backend == "numpy":
            return siren.evaluate(e.pool, self.params, x, e.cfg.block)
        out = np.empty(len(x), np.float32)

        def run(s: int, t: int) -> None:
            out[s:t] = e.sessions[DECODER].run(None, {"points": x[s:t], **self.onnx_params})[0]

        e.pool.map(run, len(x), e.cfg.ort_block)
        return out

    def sdf_and_grad_local(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Q, 3) in this view's frame -> g (Q,), its exact spatial gradient (Q, 3) in that frame."""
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
        return _unit(self.sdf_and_grad(points)[1])

    def normals_local(self, points: np.ndarray) -> np.ndarray:
        """``normals`` of points in this view's frame, in that frame."""
        return _unit(self.sdf_and_grad_local(points)[1])

    def query(self, points_world: Any, max_points: int | None = None) -> SdfValues:
        """(Q, 3) world meters, validated (finite, 1 <= Q <= ``max_points``) -> signed distances in
        meters and how many points lie outside the domain."""
        e = self.engine
        x = e.frame.to_model(e.validate_points(points_world, "query points", max_points), self.center)
        outside = int((~e.frame.contains(x)).sum())
        return SdfValues(self.sdf(x) * np.float32(e.frame.scale), outside, as_point(self.center))

    def sdf_world(self, points_world: Any, center: np.ndarray | None = None) -> np.ndarray:
        """(Q, 3) meters -> (Q,) signed distance in meters (``center``: another model origin, m)."""
        e = self.engine
        c = self.center if center is None else e.center(center)
        x = e.frame.to_model(e.validate_points(points_world, "query points"), c)
        return self.sdf(x) * np.float32(e.frame.scale)

    def grid(self, resolution: int) -> Grid:
        """The field on the ``resolution``^3 lattice over its domain (``ModelFrame.grid_axis``), meters."""
        e = self.engine
        _check_resolution(resolution)
        f = e.frame
        grid = dense_grid(self.sdf, f, int(resolution), chunk=e.cfg.chunk) * np.float32(f.scale)  # (R, R, R)
        lo, _ = f.world_bounds(self.center)
        return Grid(grid, lo, f.world_voxel_size(int(resolution)), as_point(self.center))


class BlendedField(SDFField):
    """The mean of several test-time views' signed distances, in the window's frame (``EngineConfig.
    blend``): each view is a guess of the side nobody saw, and their mean is a better one on average
    than the closest view's alone. The first member is the view the engine chose (``served_field``);
    the blend reports its facts (view, refinement, feed-forward residual, guard topology), and is
    served only where its own surface keeps that view's topology and fits the newest frame where that
    view does. Evaluation only: nothing to refine."""

    def __init__(self, members: Sequence[SDFField]):
        if len(members) < 2:
            raise ValueError("a blend needs at least two views")
        first = members[0]
        self.members = tuple(members)
        self.engine, self.center, self.rotation, self.view = first.engine, first.center, None, first.view
        self.feedforward_residual_mm = first.feedforward_residual_mm
        self.refinement, self.refine_steps = first.refinement, first.refine_steps
        self.refine_frames = first.refine_frames
        self.guard_topology = first.guard_topology
        self.scale = 1.0

    @property
    def blended(self) -> int:
        return len(self.members)

    @property
    def views(self) -> tuple[int, ...]:
        """The blended views, the chosen one first."""
        return tuple(m.view for m in self.members)

    def refine_to(
        self, frame: PreparedFrame, timings: Timings | None = None, fit: WindowFit | None = None
    ) -> SDFField:
        return self  # its members were refined before they were blended

    def sdf_local(self, points: np.ndarray) -> np.ndarray:
        """(Q, 3) in the window's frame (a blend is not turned) -> the members' mean signed distance."""
        x = np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3))
        out = self.members[0].sdf(x)
        for m in self.members[1:]:
            out += m.sdf(x)
        return out / np.float32(len(self.members))

    def sdf_and_grad_local(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Q, 3) -> the mean f (Q,) and its gradient, the mean of the members' (Q, 3)."""
        f, g = self.members[0].sdf_and_grad(points)
        for m in self.members[1:]:
            fm, gm = m.sdf_and_grad(points)
            f, g = f + fm, g + gm
        n = np.float32(len(self.members))
        return f / n, g / n

    def topology(self, resolution: int) -> tuple[int, int]:
        """(genus, components) of the blend's surface at ``resolution`` (as the guard measures a view's)."""
        return _level_set_topology(self.sdf_local, self.engine, resolution)


class ScaledField(SDFField):
    """A field served for the window scaled by 1/s (a bundle's scale frame, ``Engine.scaled_window``, or
    test-time rescaling, ``rescale.py``), answering in the window's own frame: f(x) = s g(x / s), exact
    for a signed distance. Where x / s leaves the domain the network was trained on (s < 1), the value
    is at least s times the distance to that domain, g taken at its nearest point (as a turned view's:
    no surface is invented there). The facts (view, blend, refinement, guard topology) are the inner
    field's; the feed-forward residual is in the window's mm."""

    def __init__(self, inner: SDFField, scale: float):
        if not scale > 0:
            raise ValueError(f"scale must be > 0, got {scale}")
        self.inner, self.scale = inner, float(scale)
        self.engine, self.center, self.rotation, self.view = inner.engine, inner.center, None, inner.view
        self._facts()

    def _facts(self) -> None:
        """The inner field's facts, its feed-forward residual in the window's mm."""
        inner = self.inner
        ff = inner.feedforward_residual_mm
        self.feedforward_residual_mm = None if ff is None else ff * self.scale
        self.refinement, self.refine_steps = inner.refinement, inner.refine_steps
        self.refine_frames = inner.refine_frames
        self.guard_topology = inner.guard_topology

    @property
    def blended(self) -> int:
        return self.inner.blended

    def refine_to(
        self, frame: PreparedFrame, timings: Timings | None = None, fit: WindowFit | None = None
    ) -> SDFField:
        """Refine the inner field towards a frame of the window's own units (nothing to do for one
        refined before, as ``served_field``'s are): its points divided by s, as the network saw them."""
        s = np.float32(self.scale)
        held = None if frame.held_out is None else frame.held_out / s
        self.inner.refine_to(
            replace(frame, points=frame.points / s, held_out=held),
            timings,
            None if fit is None else replace(fit, points=fit.points / s),
        )
        self._facts()
        return self

    def sdf_local(self, points: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3))
        s, h = np.float32(self.scale), self.engine.frame.half_extent
        y = x / s
        d = beyond_cube(y, h)[1]
        out = d > 0
        f = self.inner.sdf(np.clip(y, -h, h) if out.any() else y) * s
        if out.any():
            f[out] = np.maximum(f[out], d[out] * s)
        return f

    def sdf_and_grad_local(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """f (Q,) and its gradient (Q, 3): d/dx [s g(x / s)] = g'(x / s), beyond the domain the
        distance's."""
        x = np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3))
        s, h = np.float32(self.scale), self.engine.frame.half_extent
        y = x / s
        excess, d = beyond_cube(y, h)
        f, g = self.inner.sdf_and_grad(np.clip(y, -h, h))
        f = f * s
        g[excess > 0] = 0.0  # the clamped coordinates do not move g
        box = (d > 0) & (d * s > f)
        if box.any():
            f[box] = d[box] * s
            g[box] = (np.sign(y[box]) * excess[box] / d[box, None]).astype(np.float32)
        return f, np.ascontiguousarray(g, np.float32)


class Engine:
    """Loads a bundle once; then encodes frames, aggregates windows and meshes their surfaces.

    Thread-safe: onnxruntime sessions and the block pool may be used from several request threads.
    """

    def __init__(self, bundle: Bundle, cfg: EngineConfig = EngineConfig()):
        if cfg.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {cfg.backend!r}")
        if cfg.blend_resolution < 0:
            raise ValueError(f"blend_resolution must be >= 0, got {cfg.blend_resolution}")
        if cfg.companion_views < 0:
            raise ValueError(f"companion_views must be >= 0, got {cfg.companion_views}")
        if cfg.companion_views and cfg.rescale.enabled:
            raise ValueError("companion_views and test-time rescaling cannot be combined")
        self.bundle = bundle
        self.cfg = cfg
        self.manifest: Manifest = bundle.manifest
        self.frame: ModelFrame = bundle.frame
        self.window = int(self.manifest.window)
        self.points_per_frame = int(self.manifest.points_per_frame)
        below = self.cfg.refine.window_below
        self.window_below = self.points_per_frame if below is None else int(below)
        """The newest frame's point count below which the refinement fits the window's points
        (``RefineConfig.window_below``; None there: the bundle's points per frame); 0: never."""
        self.code_dim = int(self.manifest.code_dim)
        self.anchor_mode = str(getattr(self.manifest, "anchor", "fixed"))
        """"observed_median": windows are centred on their newest cloud (``observation_anchor``)."""
        self.min_points = max(int(cfg.min_points), int(self.manifest.neighbours))
        self.band_size_m = float(getattr(self.manifest, "band_size_m", 0.0) or 0.0)
        """The mean size of the bundle's trained bands (``Manifest.band_size_m``; 0: not known)."""
        self.scale_reference = float(getattr(self.manifest, "scale_reference", 0.0) or 0.0)
        """The bundle's scale frame (``Manifest.scale_reference``, model units; 0: none): every window is
        shown to the network divided by ``window_scale`` and served as s g(x / s)."""
        self.scale_bounds = tuple(float(v) for v in getattr(self.manifest, "scale_bounds", (1.0, 1.0)))
        self.scale_dead_zone = tuple(float(v) for v in getattr(self.manifest, "scale_dead_zone", (1.0, 1.0)))
        """Measured sizes (over ``scale_reference``) the scale frame shows as sent
        (``Manifest.scale_dead_zone``; (1, 1): none)."""
        self.scale_power = float(getattr(self.manifest, "scale_power", 1.0))
        """The scale frame's power (``Manifest.scale_power``; 1: the full frame)."""
        if not 0 < self.scale_power <= 1:
            raise ValueError(f"manifest scale_power {self.scale_power} must be in (0, 1]")
        if self.scale_reference > 0 and cfg.rescale.enabled:
            raise ValueError(
                "test-time rescaling (rescale_outside) is for bundles without a scale frame; this bundle "
                f"scales every window itself (scale_reference {self.scale_reference}): leave it at [0, 0]"
            )
        self.max_points = int(cfg.max_points)
        self.pool = siren.BlockPool(cfg.workers or None)
        self.sessions = {
            role: bundle.session(role, cfg.encoder_threads) for role in (ENCODER, AGGREGATOR, MODULATOR)
        }
        self.sessions.update({role: bundle.session(role, 1) for role in (DECODER, DECODER_GRAD)})
        self.rotations = view_rotations(cfg.views)
        """(views, 3, 3) the test-time views' rotations, the identity first."""
        self.view_pool = siren.BlockPool(min(len(self.rotations), cfg.view_workers or self.pool.workers))
        """Threads that refine and guard the views of one window side by side (``served_field``),
        each with one BLAS thread, as the block pool's: a refinement's products are small, and one thread
        of multi-threaded BLAS left a core idle in its sin and cos (1.6x measured for five views on two
        cores, the same bits). Its tasks use the block pool, never their own."""
        self.companion: Engine | None = None
        """The companion bundle's engine (``EngineConfig.companion``; None: off): same frame, anchor,
        window and point count, its own weights, this engine's refinement, views and blend."""
        if cfg.companion:
            try:
                own = replace(cfg, companion=None, companion_views=0, rescale=RescaleConfig())
                self.companion = Engine(load_bundle(cfg.companion), own)
            except Exception:
                self.close()
                raise
            mismatch = self._companion_mismatch(self.companion)
            if mismatch:
                self.close()
                raise ValueError(f"companion bundle {cfg.companion}: {mismatch} differs from this bundle's")

    @classmethod
    def load(cls, directory: str | Path = DEFAULT_MODEL_DIR, cfg: EngineConfig = EngineConfig()) -> Engine:
        """Verify and load a bundle folder (default: the bundled model)."""
        return cls(load_bundle(directory), cfg)

    def close(self) -> None:
        if self.companion is not None:
            self.companion.close()
            self.companion = None
        self.view_pool.close()
        self.pool.close()

    def _companion_mismatch(self, other: Engine) -> str:
        """What keeps ``other`` from reading this engine's prepared windows ("" when nothing does)."""
        facts = {
            "frame": lambda e: e.frame.to_dict(),
            "anchor": lambda e: e.anchor_mode,
            "window": lambda e: e.window,
            "points_per_frame": lambda e: e.points_per_frame,
            "min_points": lambda e: e.min_points,
        }
        return ", ".join(name for name, fact in facts.items() if fact(self) != fact(other))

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

    @staticmethod
    def sensor_pose(pose: Any) -> np.ndarray | None:
        """A validated 4x4 world-from-sensor rigid transform (or None)."""
        if pose is None:
            return None
        try:
            t = np.asarray(pose, dtype=np.float64)
        except (TypeError, ValueError):
            raise InvalidSensorPoseError("sensor_pose must be a 4x4 matrix of numbers") from None
        if t.size == 16:
            t = t.reshape(4, 4)
        if t.shape != (4, 4):
            raise InvalidSensorPoseError(
                f"sensor_pose must be a 4x4 matrix (16 numbers), got shape {t.shape}"
            )
        if not np.isfinite(t).all():
            raise InvalidSensorPoseError("sensor_pose contains non-finite values")
        if not np.allclose(t[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
            raise InvalidSensorPoseError(f"sensor_pose's last row must be [0, 0, 0, 1], got {t[3].tolist()}")
        r = t[:3, :3]
        if not np.allclose(r.T @ r, np.eye(3), atol=1e-3) or np.linalg.det(r) < 0:
            raise InvalidSensorPoseError(
                "sensor_pose's upper-left 3x3 block must be a rotation (orthonormal, det +1, to 1e-3)"
            )
        if np.abs(t[:3, 3]).max() > 1e4:
            raise InvalidSensorPoseError("sensor_pose's translation is beyond 10 km; are the units meters?")
        return t

    def validate_points(
        self, points: Any, what: str = "points", max_points: int | None = None, min_points: int = 1
    ) -> np.ndarray:
        """The one validation of a cloud or of query points: a finite (N, 3) array (meters) with
        ``min_points`` <= N <= ``max_points`` (None: no upper bound) -> float64. Each error names
        ``what`` and the problem."""
        try:
            p = np.asarray(points, dtype=np.float64)
        except (TypeError, ValueError):
            raise InvalidPointsError(f"{what} must be a numeric array of shape (N, 3), meters") from None
        if p.ndim != 2 or p.shape[1] != 3:
            raise PointsShapeError(f"{what} must have shape (N, 3), got {p.shape}")
        if len(p) == 0:
            raise NoPointsError(f"the array holds no {what} (shape (0, 3))")
        if max_points is not None and len(p) > max_points:
            raise TooManyPointsError(f"{len(p)} {what}; at most {max_points} are accepted", what)
        bad = ~np.isfinite(p).all(axis=1)
        if bad.any():
            raise NonFinitePointsError(
                f"{int(bad.sum())} of {len(p)} {what} have non-finite coordinates (NaN or Inf)"
            )
        far = np.abs(p) > MAX_COORDINATE_M
        if far.any():
            raise InvalidPointsError(
                f"{what} must lie within {MAX_COORDINATE_M:g} m of the origin in x, y and z; "
                f"{int(far.any(axis=1).sum())} of {len(p)} {what} lie farther"
            )
        if len(p) < min_points:
            raise TooFewPointsError(f"{len(p)} {what} in one frame; at least {min_points} are needed")
        return p

    def _frame_points(self, points: Any, max_points: int | None = None) -> np.ndarray:
        """``validate_points`` with a frame's limits: the engine's, or a caller's smaller ``max_points``."""
        limit = self.max_points if max_points is None else min(self.max_points, int(max_points))
        return self.validate_points(points, "points", limit, self.min_points)

    def to_world(self, points: Any, sensor_pose: Any = None, max_points: int | None = None) -> np.ndarray:
        """Validate a cloud (M, 3) (at most ``max_points`` as well as the engine's limit) and map it from
        the sensor's frame to the world (m), float64."""
        p = self._frame_points(points, max_points)
        t = self.sensor_pose(sensor_pose)
        return p if t is None else p @ t[:3, :3].T + t[:3, 3]

    def anchor(
        self, points_world: np.ndarray, center: Sequence[float] | np.ndarray | None = None
    ) -> np.ndarray:
        """The world point (m) a window whose newest cloud is ``points_world`` is centred on."""
        if center is not None:
            return self.center(center)
        if self.anchor_mode == "observed_median":
            return observation_anchor(points_world)
        return self.center(None)

    def prepare(
        self, points: Any, center: Sequence[float] | np.ndarray | None = None, validated: bool = False
    ) -> PreparedFrame:
        """Validate a world-frame cloud (M, 3) meters and bring it to the model's input (N_trained, 3)
        around ``center`` (None: this cloud's own anchor). ``validated``: ``points`` already went
        through ``to_world``."""
        p = np.asarray(points, np.float64) if validated else self._frame_points(points)
        c = self.anchor(p, center)
        x = self.frame.to_model(p, c)  # (M, 3) float32
        inside = self.frame.contains(x)
        n_inside = int(inside.sum())
        if n_inside < self.min_points:
            h = self.frame.world_half_extent
            raise TooFewPointsError(
                f"only {n_inside} of {len(p)} points lie inside the model domain (a cube of half side "
                f"{h:.3f} m around {np.round(c, 4).tolist()} m); at least {self.min_points} are needed. "
                "Are the coordinates meters in the table frame, and is the centre right?"
            )
        x, held = self._model_input(x[inside] if n_inside < len(x) else x)
        return PreparedFrame(
            points=x, n_input=len(p), n_inside=n_inside, center=tuple(float(v) for v in c), held_out=held
        )

    def _model_input(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Model-unit points inside the domain -> the trained count of them (a seeded subset, or the
        cloud repeated) and the rest held out (at most as many again; None when none are left)."""
        rng = np.random.default_rng(self.cfg.seed)  # fresh per frame: the same cloud gives the same subset
        x, rest = split_count(x, self.points_per_frame, rng)
        if len(rest) > self.points_per_frame:  # held out: at most N more, their own seeded subset
            rest = fixed_count(rest, self.points_per_frame, np.random.default_rng(self.cfg.seed + 1))
        held = np.ascontiguousarray(rest, np.float32) if len(rest) else None
        return np.ascontiguousarray(x, np.float32), held

    def fit_points(self, frames: Sequence[PreparedFrame]) -> WindowFit | None:
        """What a prepared window's refinement fits (``SDFField.refine_to``'s ``fit``): None (the newest
        frame's own points) unless it holds fewer than ``window_below`` points inside the domain
        and the window has older frames; then the distinct points of every frame, a seeded subset of them
        where there are more than the trained count (so the refinement costs no more than for a dense
        frame)."""
        below = self.window_below
        if not below or len(frames) < 2 or frames[-1].n_inside >= below or self.cfg.refine.steps <= 0:
            return None
        # Each frame's prepared points repeat a sparse cloud up to the trained count: one of each.
        pts = np.concatenate([np.unique(f.kept_points, axis=0) for f in frames])
        pts = cap(pts, self.points_per_frame, np.random.default_rng(self.cfg.seed + 2))
        return WindowFit(np.ascontiguousarray(pts, np.float32), len(frames))

    def residual(
        self,
        sdf_field: SDFField,
        frame: PreparedFrame,
        params: siren.SirenParams | None = None,
        views: int = 1,
    ) -> Residual:
        """|SDF| (mm) of a field at a prepared frame's points (model units around the field's centre),
        and at its held-out points; ``fits`` needs both within the alarms, and the frame's surface
        variation within ``volume_alarm`` (a cloud that fills a volume is not a band). ``params``: other
        sine-MLP parameters for that field (numpy evaluator), as the guard weighs them: at the frame's
        points alone, those the refinement fitted to (no volume test there). ``views``: how many test-time
        views the field was chosen from (``Quality.views``), as reported."""
        f = (
            sdf_field.sdf(frame.points)
            if params is None
            else siren.evaluate(self.pool, params, sdf_field.local(frame.points), self.cfg.block)
        )
        mm = self.frame.scale * 1000.0

        def spread(sdf: np.ndarray) -> tuple[float, float, bool]:  # median, p90 (mm), within the alarms
            d = np.abs(sdf).astype(np.float64) * mm
            m, p = float(np.median(d)), float(np.percentile(d, 90))
            return m, p, m <= self.cfg.residual_alarm_mm and p <= self.cfg.residual_p90_alarm_mm

        med, p90, within = spread(f)
        h_med = h_p90 = variation = None
        if params is None:
            if frame.held_out is not None and len(frame.held_out):
                h_med, h_p90, held_within = spread(sdf_field.sdf(frame.held_out))
                within = within and held_within
            variation = frame.surface_variation
            within = within and variation <= self.cfg.volume_alarm
        return Residual(
            median_mm=med,
            p90_mm=p90,
            fits=within,
            held_out_median_mm=h_med,
            held_out_p90_mm=h_p90,
            surface_variation=variation,
            feedforward_median_mm=sdf_field.feedforward_residual_mm,
            refinement=sdf_field.refinement,
            view=sdf_field.view,
            blend=sdf_field.blended,
            views=int(views),
            refine_frames=sdf_field.refine_frames,
            scale=sdf_field.scale,
            companion=sdf_field.companion,
            size_ratio=sdf_field.size_ratio,
        )

    # ---- codes -------------------------------------------------------------------------------------

    def encode_prepared(self, frame: PreparedFrame) -> np.ndarray:
        """(N, 3) model units -> code (d,)."""
        return self.sessions[ENCODER].run(None, {"points": frame.points})[0]

    def encode_frame(self, points: Any, center: Sequence[float] | np.ndarray | None = None) -> np.ndarray:
        """One world-frame cloud (M, 3) meters -> its frame code (d,)."""
        return self.encode_prepared(self.prepare(points, center))

    def prepare_window(
        self,
        clouds: Sequence[Any],
        center: Sequence[float] | np.ndarray | None = None,
        sensor_pose: Any = None,
        max_points: int | None = None,
    ) -> list[PreparedFrame]:
        """A window of clouds, oldest first, prepared around one centre: ``center`` if given, else
        the newest cloud's anchor. Every cloud is validated (``to_world``) before any work."""
        self._check_window_length(len(clouds))
        world = [self.to_world(c, sensor_pose, max_points) for c in clouds]
        c = self.anchor(world[-1], center)
        return [self.prepare(p, c, validated=True) for p in world]

    def encode_frames(self, frames: Sequence[PreparedFrame]) -> np.ndarray:
        """Prepared frames, oldest first -> codes (T', d)."""
        return np.stack([self.encode_prepared(f) for f in frames])

    def encode_window(
        self, clouds: Sequence[Any], center: Sequence[float] | np.ndarray | None = None
    ) -> np.ndarray:
        """A window of world-frame clouds, oldest first -> codes (T', d)."""
        return self.encode_frames(self.prepare_window(clouds, center))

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

    def field(
        self, z: np.ndarray, center: Sequence[float] | np.ndarray | None = None, view: int = 0
    ) -> SDFField:
        """z (d,) -> the window's SDF around ``center`` (m; default the manifest's); runs the modulator.
        ``view``: z came from the window turned by that view's rotation."""
        z = np.ascontiguousarray(np.asarray(z, np.float32).reshape(self.code_dim))
        r = self.rotations[view] if view else None
        return SDFField(self, z, self.sessions[MODULATOR].run(None, {"z": z}), center, r, view)

    @property
    def default_quality(self) -> Quality:
        """The engine's own test-time quality (``EngineConfig.views`` and ``blend``): what a request gets
        unless it asks for less, and the most it may ask for."""
        views = len(self.rotations)
        return Quality(views, max(1, min(int(self.cfg.blend), views)))

    def quality(self, views: Any = None, blend: Any = None) -> Quality:
        """A request's test-time quality: the engine's own (``default_quality``) unless it asks for fewer
        views or less blending. More than the engine's own is refused (``InvalidQualityError``): each
        view costs an encoding of the window and a refinement, each blended view one evaluation per SDF
        value, and the engine's setting is what its operator budgeted for. A blend beyond the views asked
        for is the views (as the engine's setting is)."""
        d = self.default_quality

        def whole(name: str, value: Any, most: int) -> int | None:
            if value is None:
                return None
            ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
            if not ok or not 1 <= int(value) <= most:
                raise InvalidQualityError(
                    f"{name} must be a whole number between 1 and {most} (this server's {name}), "
                    f"got {value!r}",
                    name,
                )
            return int(value)

        v = whole("views", views, d.views)
        b = whole("blend", blend, d.blend)
        v = d.views if v is None else v
        return Quality(v, min(d.blend if b is None else b, v))

    def served_field(
        self,
        frames: Sequence[PreparedFrame],
        codes: Sequence[np.ndarray | None] | None = None,
        timings: Timings | None = None,
        quality: Quality | None = None,
        refined: dict[int, tuple[SDFField, Residual | None]] | None = None,
    ) -> SDFField:
        """The field the engine serves for a prepared window: this bundle's (``own_field``), averaged
        with the companion bundle's (``EngineConfig.companion``) where the blend rules let it
        (``_blend``), or with ``companion_views`` the views shared between the two (``shared_field``);
        ``companion`` on the field says which ("off", "blended", "declined", "chosen"). A quality asking
        for no blend (``blend`` 1) serves this bundle's alone when the whole fields are averaged. Stage
        ``companion``: the companion's work and the blend's checks."""
        t = Timings() if timings is None else timings
        q = self.default_quality if quality is None else self.quality(quality.views, quality.blend)
        if self.companion is not None and self.shared_views(q):
            return self.shared_field(frames, codes, t, q, refined)
        own = self.own_field(frames, codes, t, quality, refined)
        if self.companion is None or q.blend < 2 or self.cfg.companion_views:
            return own
        newest = frames[-1]
        cancel.check(cancel.token())
        with t.stage("companion"):
            other = self.companion.own_field(frames, None, Timings(), q)
            served = self._blend(own, self.residual(own, newest), [other], newest, 2)
        if served is own:  # a copy: ``own`` may be a stream's cached view, served to other qualities too
            served = copy.copy(own)
            served.companion = "declined"
        else:
            served.companion = "blended"
        return served

    def shared_views(self, quality: Quality) -> int:
        """How many of ``quality``'s views the companion serves (``EngineConfig.companion_views``, at most
        all but the first; 0 without a companion or a shared split)."""
        if self.companion is None:
            return 0
        return min(self.cfg.companion_views, quality.views - 1)  # both >= 0 (checked at start-up)

    def shared_field(
        self,
        frames: Sequence[PreparedFrame],
        codes: Sequence[np.ndarray | None] | None,
        t: Timings,
        q: Quality,
        refined: dict[int, tuple[SDFField, Residual | None]] | None,
    ) -> SDFField:
        """The views shared with the companion: this bundle serves views 0 .. V - k - 1 of the quality's
        V, the companion the last k (``shared_views``; the same rotations either way), each in its
        bundle's scale frame (``frame_views``), and the one served is chosen and blended over all V as
        ``_served_views`` does over one bundle's (``_choose``). ``companion`` on the field: "chosen" (the
        chosen view is the companion's), "blended" (one of its views is in the blend), "declined" (none
        is). ``codes`` and ``refined`` cache this bundle's views only."""
        k = self.shared_views(q)
        fit = self.fit_points(frames)  # the companion's is the same: it shares the window and point count
        scored = self.frame_views(frames, range(q.views - k), codes, t, refined, fit)
        cancel.check(cancel.token())
        with t.stage("companion"):
            theirs_views = range(q.views - k, q.views)
            scored += self.companion.frame_views(frames, theirs_views, None, Timings(), None, fit)
        served = self._choose(scored, frames[-1], fit, q.blend, t)
        members = served.members if isinstance(served, BlendedField) else (served,)
        theirs = [m.engine is self.companion for m in members]
        if not isinstance(served, BlendedField) and not theirs[0]:
            served = copy.copy(served)  # ``served`` may be a stream's cached view: marked as a copy
        served.companion = "chosen" if theirs[0] else "blended" if any(theirs) else "declined"
        return served

    def frame_views(
        self,
        frames: Sequence[PreparedFrame],
        views: Sequence[int],
        codes: Sequence[np.ndarray | None] | None,
        t: Timings,
        refined: dict[int, tuple[SDFField, Residual | None]] | None,
        fit: WindowFit | None,
    ) -> list[tuple[SDFField, Residual]]:
        """Views ``views`` of a prepared window as this bundle serves them (``_scored_views``), in its
        scale frame where it has one (each a ``ScaledField``, ``codes``, ``refined`` and ``fit``, the
        window's ``fit_points``, then unused), with their residuals at the window's newest frame as sent."""
        if self.scale_reference > 0:
            shown, s = self.scaled_window(frames)
            if s != 1.0:
                inner = self._scored_views(shown, views, None, t, None, self.fit_points(shown))
                out = [ScaledField(f, s) for f, _ in inner]
                return [(f, self.residual(f, frames[-1])) for f in out]
        return self._scored_views(frames, views, codes, t, refined, fit)

    def own_field(
        self,
        frames: Sequence[PreparedFrame],
        codes: Sequence[np.ndarray | None] | None = None,
        timings: Timings | None = None,
        quality: Quality | None = None,
        refined: dict[int, tuple[SDFField, Residual | None]] | None = None,
    ) -> SDFField:
        """This bundle's field for a prepared window (``_served_views``), and with rescaling
        (``EngineConfig.rescale``) the same window served again scaled by 1/s when the first surface's
        size leaves the gate (a ``ScaledField``; stage ``rescale`` measures the size). A bundle with a
        scale frame serves every window at its ``window_scale`` instead, as it was trained. ``codes`` and
        ``refined`` cache the window as sent; a rescaled window is encoded afresh."""
        t = Timings() if timings is None else timings
        if self.scale_reference > 0:  # the bundle's scale frame: the window as the network was trained
            shown, s = self.scaled_window(frames)
            if s != 1.0:
                return ScaledField(self._served_views(shown, None, t, quality, None), s)
        served = self._served_views(frames, codes, t, quality, refined)
        if not self.rescales:
            return served
        with t.stage("rescale"):
            ratio = self.size_ratio(served)
            s = self.cfg.rescale.scale_for(ratio)
            scaled = self.rescaled_window(frames, s) if s != 1.0 else None
        served.size_ratio = ratio
        if scaled is None:
            return served
        field = ScaledField(self._served_views(scaled, None, t, quality, None), s)
        field.size_ratio = ratio
        return field

    @property
    def rescales(self) -> bool:
        """Whether windows may be rescaled: the gate is set and the bundle knows its bands' size."""
        return self.cfg.rescale.enabled and self.band_size_m > 0

    def size_ratio(self, served: SDFField) -> float:
        """The size of ``served``'s surface at the gate's resolution (``core.metrics.principal_size``)
        over the bundle's ``band_size_m``: what ``RescaleConfig.scale_for`` gates on (NaN for an empty
        surface, or a bundle that does not know its bands' size)."""
        if self.band_size_m <= 0:
            return float("nan")
        mesh, _ = mesh_sdf(served.sdf, self.frame, self.cfg.rescale.resolution, chunk=self.cfg.chunk)
        if mesh.is_empty:
            return float("nan")
        return principal_size(mesh.vertices) * self.frame.scale / self.band_size_m

    def window_scale(self, frames: Sequence[PreparedFrame]) -> float:
        """The scale frame's s for a prepared window (``core.frames.observation_scale`` of its newest
        frame's kept points, as training measured its newest cropped cloud); 1 without a scale frame."""
        return observation_scale(
            frames[-1].kept_points,
            self.scale_reference,
            self.scale_bounds,
            self.scale_dead_zone,
            self.scale_power,
        )

    def scaled_window(self, frames: Sequence[PreparedFrame]) -> tuple[Sequence[PreparedFrame], float]:
        """A prepared window as the bundle's scale frame shows it to the network, and its scale s: the
        window divided by ``window_scale`` (``rescaled_window``); as sent with s = 1 without a scale
        frame, or when too few of the newest frame's points stay in the domain."""
        s = self.window_scale(frames)
        shown = self.rescaled_window(frames, s) if s != 1.0 else None
        return (frames, 1.0) if shown is None else (shown, s)

    def rescaled_window(self, frames: Sequence[PreparedFrame], scale: float) -> list[PreparedFrame] | None:
        """A prepared window as the window scaled by 1/``scale`` about its anchor shows it: each frame's
        distinct kept points divided by ``scale``, those that leave the domain dropped, then brought to the
        trained count as ``prepare`` does (its held-out points too). Frames left with too few points
        leave the window (the oldest first: a window keeps its newest frames); None when the newest does."""
        h = self.frame.half_extent
        out: list[PreparedFrame] = []
        for f in frames:
            y = scaled_points(np.unique(f.kept_points, axis=0), scale, h)
            if len(y) < self.min_points:
                out = []  # a gap: only the frames after it stay, as a stream keeps its newest
                continue
            x, held = self._model_input(y)
            out.append(replace(f, points=x, n_inside=len(y), held_out=held))
        return out or None

    def _served_views(
        self,
        frames: Sequence[PreparedFrame],
        codes: Sequence[np.ndarray | None] | None = None,
        timings: Timings | None = None,
        quality: Quality | None = None,
        refined: dict[int, tuple[SDFField, Residual | None]] | None = None,
    ) -> SDFField:
        """A prepared window (oldest first, around one centre) -> the field the engine serves: each
        test-time view (the first ``quality.views`` of the engine's; default ``default_quality``)
        encoded, aggregated, modulated and refined towards the newest frame, and of those the one with
        the lowest median residual there (the first on a tie) among the views whose surface has a hole
        as the guard measured it (``holeless``): a band's surface almost always has one, so a view
        without is served only when every view is without; then blended with up to ``quality.blend`` - 1
        others (``_blend``). The views' refinements and guards run side by side on ``view_pool``; each
        view's result does not depend on the others, on the threads or on how many views were asked for.
        ``codes``: per view, the window's codes (T', d) when a stream has them cached (None: encode them
        here). ``refined``: the window's views refined so far, by index, with their residuals at the
        newest frame (None where not measured), read and filled in (a stream's cache: a later request
        of the same window with more views refines only those it lacks). Stages ``encode``,
        ``aggregate``, ``modulate``, ``refine``, ``guard`` and (with several views) ``views``, the
        choice, go into ``timings``, summed over the views (so with views side by side, more than the
        wall time)."""
        t = Timings() if timings is None else timings
        q = self.default_quality if quality is None else self.quality(quality.views, quality.blend)
        done: dict[int, tuple[SDFField, Residual | None]] = {} if refined is None else refined
        newest = frames[-1]
        fit = self.fit_points(frames)
        if q.views == 1:
            if 0 not in done:
                cancel.check(cancel.token())
                f = self._view_fields(frames, [0], codes, t)[0]
                done[0] = (f.refine_to(newest, t, fit), None)
            return done[0][0]
        scored = self._scored_views(frames, range(q.views), codes, t, done, fit)
        return self._choose(scored, newest, fit, q.blend, t)

    def _view_fields(
        self,
        frames: Sequence[PreparedFrame],
        views: Sequence[int],
        codes: Sequence[np.ndarray | None] | None,
        t: Timings,
    ) -> list[SDFField]:
        """Views ``views`` of a prepared window, feed-forward: encoded (or ``codes[v]`` where a stream has
        them), aggregated and modulated. Stages ``encode``, ``aggregate``, ``modulate``."""
        stop = cancel.token()
        out = []
        for v in views:
            cancel.check(stop)
            with t.stage("encode"):
                if codes is not None and v < len(codes) and codes[v] is not None:
                    c = np.asarray(codes[v], np.float32)
                else:
                    c = self.encode_frames([self.view_frame(f, v) for f in frames])
            with t.stage("aggregate"):
                z = self.aggregate(c)
            with t.stage("modulate"):
                out.append(self.field(z, frames[-1].center, v))
        return out

    def _scored_views(
        self,
        frames: Sequence[PreparedFrame],
        views: Sequence[int],
        codes: Sequence[np.ndarray | None] | None,
        t: Timings,
        refined: dict[int, tuple[SDFField, Residual | None]] | None,
        fit: WindowFit | None,
    ) -> list[tuple[SDFField, Residual]]:
        """Views ``views`` of a prepared window refined towards its newest frame and scored there (their
        residuals), in the order asked, side by side on ``view_pool``. ``refined``: views refined so far,
        read and filled in (a stream's cache). Stages ``refine``, ``guard``, ``views``."""
        done: dict[int, tuple[SDFField, Residual | None]] = {} if refined is None else refined
        newest = frames[-1]
        stop = cancel.token()
        fresh = self._view_fields(frames, [v for v in views if v not in done], codes, t)
        _ = newest.surface_variation  # computed once here, not by each view's residual at once

        def finish(f: SDFField) -> Timings:
            """Refine and score one view, kept in ``done`` as soon as it is (a cancelled window keeps
            the views it finished)."""
            cancel.check(stop)
            own = Timings()
            f.refine_to(newest, own, fit)  # nothing to do for a view refined before
            with own.stage("views"):
                done[f.view] = (f, self.residual(f, newest))
            return own

        unscored = [done[v][0] for v in views if v in done and done[v][1] is None]
        for own in self.view_pool.each(finish, [*fresh, *unscored]):
            for stage in own:
                if stage != "total":
                    t.add(stage, own[stage])
        scored: list[tuple[SDFField, Residual]] = []
        for v in views:
            f, r = done[v]
            assert r is not None  # every view was scored above
            scored.append((f, r))
        return scored

    def _choose(
        self,
        scored: Sequence[tuple[SDFField, Residual]],
        newest: PreparedFrame,
        fit: WindowFit | None,
        blend: int,
        t: Timings,
    ) -> SDFField:
        """Of scored views, the one served: the lowest ``_choice_mm`` among those with a hole (the first
        on a tie), blended with up to ``blend`` - 1 of the rest (``_blend``). Stage ``blend``."""
        keys = [(f.holeless, self._choice_mm(f, r, fit)) for f, r in scored]
        order = sorted(range(len(scored)), key=keys.__getitem__)  # stable: the first on a tie
        chosen, residual = scored[order[0]]
        if blend < 2:
            return chosen
        cancel.check(cancel.token())
        with t.stage("blend"):
            return self._blend(chosen, residual, [scored[i][0] for i in order[1:]], newest, blend)

    def _choice_mm(self, f: SDFField, r: Residual, fit: WindowFit | None) -> float:
        """What ranks a refined view (``served_field``): its median residual at the newest frame, or with
        ``choose_on_fit`` and a window fit, its median |SDF| (mm) at the fitted points."""
        if not (self.cfg.choose_on_fit and fit is not None):
            return r.median_mm
        return float(np.median(np.abs(f.sdf(fit.points)))) * self.frame.scale * 1000.0

    def _blend(
        self, chosen: SDFField, fit: Residual, others: Sequence[SDFField], newest: PreparedFrame, blend: int
    ) -> SDFField:
        """The chosen view blended with up to ``blend`` - 1 of the ``others`` (closest to the newest frame
        first) whose guarded surface has the chosen one's topology, if the blend's surface has it too at
        the guard's resolution, or ``blend_resolution`` (averaging can open or close a hole the members
        agree on) and it still fits the newest frame within the alarms where the chosen view does (a
        member far from the points somewhere can pull the mean off them); else the chosen view alone.
        Without a guard, topology is not known and nothing is blended. ``fit``: the chosen view's residual
        at ``newest``."""
        resolution = self.cfg.refine.guard_resolution
        if not resolution or chosen.guard_topology is None:
            return chosen
        alike = [f for f in others if f.guard_topology == chosen.guard_topology][: blend - 1]
        if not alike:
            return chosen
        blended = BlendedField([chosen, *alike])
        if fit.fits and not self.residual(blended, newest).fits:
            return chosen
        check = self.cfg.blend_resolution or resolution
        return blended if blended.topology(check) == chosen.guard_topology else chosen

    def view_frame(self, frame: PreparedFrame, view: int) -> PreparedFrame:
        """A prepared frame as test-time view ``view`` shows it to the network (its points turned)."""
        if view == 0:
            return frame
        return replace(frame, points=frame.points @ self.rotations[view].T.astype(np.float32))

    def window_field(
        self, clouds: Sequence[Any], center: Sequence[float] | np.ndarray | None = None
    ) -> SDFField:
        """World-frame clouds, oldest first -> the window's feed-forward SDF around its anchor
        (``reconstruct`` and streams refine it; ``SDFField.refine_to`` does so here)."""
        frames, s = self.scaled_window(self.prepare_window(clouds, center))
        field = self.field(self.aggregate(self.encode_frames(frames)), frames[-1].center)
        return field if s == 1.0 else ScaledField(field, s)

    # ---- surfaces ----------------------------------------------------------------------------------

    def mesh(
        self,
        sdf_field: SDFField,
        resolution: int = 128,
        method: str = "sparse",
        center: Sequence[float] | np.ndarray | None = None,
    ) -> Reconstruction:
        """Marching cubes of a field over the model domain, returned in world meters around ``center``
        (default: the field's own centre); its ``timings`` hold the ``mesh`` stage."""
        if method not in METHODS:
            raise InvalidMeshRequestError(f"method must be one of {list(METHODS)}, got {method!r}")
        _check_resolution(resolution)
        c = sdf_field.center if center is None else self.center(center)
        timings = Timings()
        with timings.stage("mesh"):
            # A turned view is meshed in its own frame (the cube its network was trained on), then
            # turned back: x = R^T y.
            mesh, stats = mesh_sdf(
                sdf_field.sdf_local,
                self.frame,
                int(resolution),
                method=method,
                normals_fn=sdf_field.normals_local,
                chunk=self.cfg.chunk,
            )
            if sdf_field.rotation is not None:
                mesh = mesh.rotated(sdf_field.rotation.T)
            world = mesh.transformed(self.frame.scale, c)  # normals are unchanged by a similarity transform
        return Reconstruction(mesh=world, stats=stats, timings=timings, center=as_point(c))

    def reconstruct(
        self,
        clouds: Sequence[Any],
        center: Sequence[float] | np.ndarray | None = None,
        resolution: int = 128,
        method: str = "sparse",
        sensor_pose: Any = None,
        max_points: int | None = None,
        timings: Timings | None = None,
        quality: Quality | None = None,
    ) -> Reconstruction:
        """A window of clouds (oldest first; world meters, or the sensor's frame with ``sensor_pose``;
        each at most ``max_points`` as well as the engine's limit) -> the newest frame's surface, world
        meters, with its observation residual. Its stages go into ``timings`` (default a new record),
        which becomes the reconstruction's. ``quality``: test-time views and blend (``Engine.quality``;
        default the engine's own)."""
        t = Timings() if timings is None else timings
        q = self.default_quality if quality is None else self.quality(quality.views, quality.blend)
        stages = Timings()  # the views' stages summed, then recorded once each (one metric per request)
        with stages.stage("encode"):
            frames = self.prepare_window(clouds, center, sensor_pose, max_points)
        f = self.served_field(frames, timings=stages, quality=q)
        for name in stages:
            if name != "total":
                t.add(name, stages[name])
        cancel.check(cancel.token())
        with t.stage("mesh"):
            rec = self.mesh(f, resolution, method, frames[-1].center)
        rec.timings = t
        rec.residual = self.residual(f, frames[-1], views=q.views)
        return rec

    def stream(
        self,
        center: Sequence[float] | np.ndarray | None = None,
        window: int | None = None,
        sensor_pose: Any = None,
    ) -> FrameStream:
        """A sliding window of cached frame codes (one per session), ``window`` <= T frames long."""
        from parco.service.engine.stream import FrameStream

        return FrameStream(self, center, window, sensor_pose)
