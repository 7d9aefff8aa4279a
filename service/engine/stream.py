"""A session's sliding window: ``FrameStream`` keeps the last T frames' codes, and what it derives
from its window (the served field per test-time quality, its residual, the last mesh) until a frame
arrives. The window itself is one immutable ``WindowState``, which a store persists
(``parco.service.redis_store``) so that any replica rebuilds the same field."""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from parco.core.frames import observation_anchor
from parco.core.sampling import fixed_count
from parco.service.engine import cancel
from parco.service.engine.engine import (
    Engine,
    PreparedFrame,
    Quality,
    Reconstruction,
    Residual,
    SDFField,
)
from parco.service.engine.errors import InvalidWindowError
from parco.service.engine.timing import Timings


@dataclass(frozen=True)
class WindowState:
    """What a stream's window is: the frames' codes, their prepared points (kept to re-encode them
    around a new anchor, and the newest to refine the field and measure it against) and the centre
    they are expressed around. Everything a stream derives comes from this alone, so a store that
    persists it (``parco.service.redis_store``) lets any replica rebuild the same field."""

    center: np.ndarray
    """(3,) float64 world point (m) at the model origin of every held frame."""
    frames: tuple[PreparedFrame, ...] = ()
    """The held frames in model units around ``center``, oldest first."""
    codes: tuple[np.ndarray, ...] = ()
    """Their codes, (code_dim,) float32 each, oldest first."""
    frames_seen: int = 0
    """Frames added since the stream began: the window's version (nothing else changes a window)."""
    reanchors: int = 0
    """How often the stream re-centred on a moved band."""


@dataclass
class _Served:
    """What a stream serves its current window at one quality, each computed on first use."""

    quality: Quality
    """The test-time views and blend it was served with."""
    field: SDFField
    """The window's served (refined, chosen, maybe blended) SDF."""
    residual: Residual | None = None
    """Its observation residual at the newest frame."""
    surface: tuple[tuple[int, str], Reconstruction] | None = None
    """((resolution, method), the surface) last asked for; the reconstruction keeps its files."""


QUALITIES_KEPT = 2
"""Qualities (``Quality``) whose products a stream keeps for its current window, the most recently asked
for: the engine's own and one other (a client mixing quick previews with full meshes), so a session
holds at most two surfaces whatever its clients ask."""


@dataclass
class _Window:
    """What a stream derives from its current window: the one cache of a session's products, dropped
    whole when the window changes."""

    views: dict[int, tuple[SDFField, Residual | None]] = field(default_factory=dict)
    """The test-time views refined so far, by index, with their residuals (``Engine.served_field``):
    shared by every quality, so asking for more views refines only the views not yet refined."""
    served: dict[Quality, _Served] = field(default_factory=dict)
    """Per quality, least recently used first (at most ``QUALITIES_KEPT``)."""


class FrameStream:
    """The last T frames of one stream as cached codes: adding a frame encodes only that frame.

    The stream's centre is the caller's fixed ``center``, or (for canonical models) the anchor of
    its newest frame, kept while the newest anchor stays within ``EngineConfig.reanchor_m`` of it;
    when the band moves farther the stream re-centres and re-encodes the frames it holds (their
    prepared points are kept for that), so every window is seen in the frame the model was trained
    in. A ``sensor_pose`` (4x4 world-from-sensor) maps each cloud into the world first.

    The window is one immutable ``WindowState``: ``advance`` computes the next one without touching
    the stream, ``restore`` makes a state the stream's (``add_world`` is the two in a row). What the
    window gives (its field, residual and last mesh) is computed once and kept until the state changes.
    """

    def __init__(
        self,
        engine: Engine,
        center: Sequence[float] | np.ndarray | None = None,
        window: int | None = None,
        sensor_pose: Any = None,
    ):
        self.engine = engine
        self.fixed_center = None if center is None else engine.center(center)
        """The caller's centre override (m), or None: the stream follows its observations."""
        self.sensor_pose = engine.sensor_pose(sensor_pose)
        """Default world-from-sensor transform of this stream's clouds (None: clouds are in the world)."""
        self.window = engine.window if window is None else int(window)
        """Frames kept (the model's T unless a shorter window was asked for)."""
        engine._check_window_length(self.window)
        start = self.fixed_center if self.fixed_center is not None else engine.center(None)
        self._state = WindowState(np.asarray(start, np.float64))
        self._window: _Window | None = None
        self._view_codes: dict[tuple[int, int], tuple[PreparedFrame, np.ndarray]] = {}
        """(id of a held frame, view) -> (that frame, its code in the view): the turned views' codes."""
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._state.codes)

    @property
    def state(self) -> WindowState:
        """The current window (immutable: a later frame replaces it, never changes it)."""
        return self._state

    @property
    def center(self) -> np.ndarray:
        """World point (m) currently mapped to the model origin (the manifest's centre until a frame)."""
        return self._state.center

    @property
    def frames_seen(self) -> int:
        """Frames added since creation."""
        return self._state.frames_seen

    @property
    def reanchors(self) -> int:
        """How often the stream re-centred on a moved band."""
        return self._state.reanchors

    @property
    def follows(self) -> bool:
        """Whether the domain follows the observations (no fixed centre, a canonical model)."""
        return self.fixed_center is None and self.engine.anchor_mode == "observed_median"

    def to_world(self, points: Any, sensor_pose: Any = None, max_points: int | None = None) -> np.ndarray:
        """``Engine.to_world`` with the stream's default pose: a validated cloud in world meters."""
        pose = self.sensor_pose if sensor_pose is None else sensor_pose
        return self.engine.to_world(points, pose, max_points)

    def add_frame(self, points: Any, sensor_pose: Any = None) -> PreparedFrame:
        """Validate and encode one cloud and push its code (the oldest drops out at T).

        Everything that can fail (validation, encoding) runs before the stream changes."""
        return self.add_world(self.to_world(points, sensor_pose))

    def add_world(self, world: np.ndarray) -> PreparedFrame:
        """``add_frame`` of a cloud that ``to_world`` already validated and mapped to the world."""
        state, prepared = self.advance(world)
        self.restore(state)
        return prepared

    def advance(self, world: np.ndarray) -> tuple[WindowState, PreparedFrame]:
        """The window after a validated world cloud joins the current one, and the cloud as prepared;
        the stream itself is unchanged (anything that fails, fails before it would)."""
        e = self.engine
        s = self._state
        world = np.asarray(world, np.float64)
        moved = None
        if self.follows:
            a = observation_anchor(world)
            if not s.frames or np.linalg.norm(a - s.center) > e.cfg.reanchor_m:
                moved = a
        new_center = s.center if moved is None else np.asarray(moved, np.float64)
        prepared = e.prepare(world, new_center, validated=True)
        code = e.encode_prepared(prepared)
        frames, codes = s.frames, s.codes
        if moved is not None and frames:
            # Re-centre the frames still held on the new anchor. Points that leave the domain are
            # dropped, as the crop does; a frame left with too few keeps them all (a band that jumped
            # that far between frames), so the stream holds the same frames as before.
            shift = e.frame.to_model(s.center, new_center)  # the old origin in the new frame, model units
            regrid = []
            for fr in frames[-(self.window - 1) :] if self.window > 1 else ():
                x = fr.points + shift
                inside = x[e.frame.contains(x)]
                if len(np.unique(inside, axis=0)) >= e.min_points:
                    x = fixed_count(inside, e.points_per_frame, np.random.default_rng(e.cfg.seed))
                regrid.append(PreparedFrame(x.astype(np.float32), fr.n_input, fr.n_inside, tuple(new_center)))
            frames = tuple(regrid)
            codes = tuple(e.encode_prepared(fr) for fr in frames)
        keep = self.window - 1
        nxt = WindowState(
            center=new_center,
            frames=(*(frames[-keep:] if keep else ()), prepared),
            codes=(*(codes[-keep:] if keep else ()), code),
            frames_seen=s.frames_seen + 1,
            reanchors=s.reanchors + (1 if moved is not None and s.frames_seen else 0),
        )
        return nxt, prepared

    def restore(self, state: WindowState) -> None:
        """Make ``state`` the stream's window (``advance``'s result, or one a store kept); the products
        of the previous window are dropped unless it is the same state."""
        with self._lock:
            if state is not self._state:
                self._state = state
                self._window = None

    def _current(self, quality: Quality | None = None) -> _Served:
        """The current window's products at ``quality`` (default the engine's), its field made on first
        use (under ``_lock``)."""
        e = self.engine
        q = e.default_quality if quality is None else quality
        if self._window is None:
            s = self._state
            if not s.codes:
                raise InvalidWindowError("the stream has no frames yet; add a frame first")
            held = {id(f) for f in s.frames}
            self._view_codes = {k: c for k, c in self._view_codes.items() if k[0] in held}
            self._window = _Window()
        w, s = self._window, self._state
        served = w.served.pop(q, None)  # put back last: the most recently used
        if served is None:
            turned = [
                None if v in w.views else np.stack([self._view_code(f, v) for f in s.frames])
                for v in range(1, q.views - e.shared_views(q))  # the companion's views are its own
            ]
            codes = [np.stack(s.codes), *turned]
            served = _Served(q, e.served_field(s.frames, codes, quality=q, refined=w.views))
        w.served[q] = served
        while len(w.served) > QUALITIES_KEPT:
            del w.served[next(iter(w.served))]
        return served

    def _view_code(self, frame: PreparedFrame, view: int) -> np.ndarray:
        """The code of a held frame as a turned view sees it, encoded once per frame (the stream's own
        cache, derived like the field: a replica that adopts a stored window encodes them anew)."""
        key = (id(frame), view)
        if key not in self._view_codes or self._view_codes[key][0] is not frame:
            self._view_codes[key] = (frame, self.engine.encode_prepared(self.engine.view_frame(frame, view)))
        return self._view_codes[key][1]

    def _residual(self, w: _Served) -> Residual:
        if w.residual is None:
            w.residual = self.engine.residual(w.field, self._state.frames[-1], views=w.quality.views)
        return w.residual

    def field(self, quality: Quality | None = None) -> SDFField:
        """The current window's SDF at ``quality`` (default the engine's; aggregated, modulated and
        refined once per new frame)."""
        with self._lock:
            return self._current(quality).field

    def residual(self, quality: Quality | None = None) -> Residual:
        """Observation residual of the current window at its newest frame (once per new frame)."""
        with self._lock:
            return self._residual(self._current(quality))

    def mesh(
        self,
        resolution: int = 128,
        method: str = "sparse",
        timings: Timings | None = None,
        quality: Quality | None = None,
    ) -> Reconstruction:
        """The current window's surface in world meters at ``quality`` (default the engine's), with its
        observation residual; the last one asked for at each quality kept is kept until the next frame.
        Stages ``aggregate`` (the field) and ``mesh`` go into ``timings``, taken whether or not they were
        cached."""
        t = Timings() if timings is None else timings
        with self._lock:
            with t.stage("aggregate"):
                w = self._current(quality)
            with t.stage("mesh"):
                key = (resolution, method)
                if w.surface is None or w.surface[0] != key:
                    cancel.check(cancel.token())
                    rec = self.engine.mesh(w.field, resolution, method, self.center)
                    rec.residual = self._residual(w)
                    w.surface = (key, rec)
                return w.surface[1]
