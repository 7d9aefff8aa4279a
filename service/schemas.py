"""Request and response schemas of the HTTP API, one pydantic model per resource representation.

Binary bodies (point clouds, meshes, grids) are not modelled here: ``parco.service.bodies`` parses them and
the routes describe them in OpenAPI with ``openapi_extra`` / ``responses=``.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from parco.service.settings import MIN_IDLE_TTL_S

Finite = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]
Row4 = Annotated[list[Finite], Field(min_length=4, max_length=4)]
Pose = Annotated[list[Row4], Field(min_length=4, max_length=4)]
"""A 4x4 world-from-sensor rigid transform (rows; meters): world = R @ sensor + t."""


class SessionCreate(BaseModel):
    """Optional settings of a new session (every field may be left out)."""

    model_config = ConfigDict(extra="forbid", strict=True)  # JSON types as documented: no "2", no true

    window: int | None = Field(None, ge=1, description="Frames kept, 1..T of the model (default T).")
    center: Vec3 | None = Field(
        None,
        description="World point (m) at the centre of the model's domain, fixed for the session. "
        "Without it the domain is the model's: for canonical models (anchor observed_median in "
        "/v1/model) it follows the observations, centred on the newest cloud's coordinate-wise median "
        "and re-centred when the band moves farther than reanchor_m; for fixed-anchor models it is "
        "the manifest's frame centre.",
    )
    sensor_pose: Pose | None = Field(
        None,
        description="Default 4x4 world-from-sensor rigid transform (meters) of the session's clouds: "
        "they are in the sensor's frame and world = R @ p + t. A frame's own sensor_pose overrides it. "
        "Default: clouds are in world coordinates.",
    )
    idle_ttl_s: float | None = Field(
        None,
        ge=MIN_IDLE_TTL_S,
        allow_inf_nan=False,
        description=f"Idle time-to-live in seconds, at least {MIN_IDLE_TTL_S:g} (default: the server's "
        "idle_ttl_s, at most max_idle_ttl_s).",
    )


class SessionInfo(BaseModel):
    """A session's state."""

    id: str = Field(description="Session id.")
    window: int = Field(description="Frames the window keeps.")
    frames_held: int = Field(description="Frames in the window now (<= window).")
    frames_seen: int = Field(description="Frames accepted since creation.")
    last_frame_idx: int | None = Field(description="Index of the newest frame, null before the first.")
    frame_indices: list[int] = Field(description="Indices of the frames in the window, oldest first.")
    center: list[float] = Field(
        description="World point (m) mapped to the model origin now (the centre of the model domain; "
        "in observed mode it moves with the band, and is the manifest's centre before the first frame)."
    )
    center_mode: Literal["fixed", "observed"] = Field(
        description='"fixed": the client gave a centre, or the model is a fixed-anchor model; '
        '"observed": the domain follows the observations.'
    )
    reanchors: int = Field(description="How often the domain re-centred on a moved band (observed mode).")
    sensor_pose: list[list[float]] | None = Field(
        description="The session's default world-from-sensor transform (4x4), or null (world clouds)."
    )
    idle_ttl_s: float = Field(description="Idle time-to-live, seconds.")
    created_at: str = Field(description="Creation time, ISO 8601 UTC.")
    last_used_at: str = Field(description="Last successful request on the session, ISO 8601 UTC.")
    expires_at: str = Field(description="When it ends unless used again (idle TTL or maximum lifetime).")
    model_id: str = Field(description="The loaded model (method and a digest of its graphs).")


class SessionSummary(BaseModel):
    """A live session in the list of every session (``GET /v1/sessions``)."""

    id: str = Field(description="Session id.")
    owner: str | None = Field(
        description="Name of the API key that created it (null: created on a server without keys)."
    )
    frames_seen: int = Field(description="Frames accepted since creation.")
    created_at: str = Field(description="Creation time, ISO 8601 UTC.")
    last_used_at: str = Field(description="Last successful request on the session, ISO 8601 UTC.")
    expires_at: str = Field(description="When it ends unless used again (idle TTL or maximum lifetime).")


class SessionList(BaseModel):
    """Every live session, most recently used first (at most max_sessions: the store holds no more)."""

    sessions: list[SessionSummary] = Field(description="The live sessions, most recently used first.")
    max_sessions: int = Field(description="The server's cap on live sessions (max_sessions).")


class FrameAck(BaseModel):
    """What a push did: the frame's index and the window's fill."""

    session_id: str = Field(description="Session id.")
    frame_idx: int = Field(description="Index of this frame (given, or numbered by the server).")
    frames_held: int = Field(description="Frames in the window after this push.")
    window: int = Field(description="Window length of the session.")
    frames_seen: int = Field(description="Frames accepted since creation.")
    points_received: int = Field(description="Points in the body.")
    points_inside: int = Field(description="Of those, inside the model domain (the rest are dropped).")


class ObservationResidual(BaseModel):
    """How well the surface explains what was seen: |SDF| at the newest frame's points."""

    median_mm: float = Field(description="Median |SDF| (mm) over the newest frame's points in the domain.")
    p90_mm: float = Field(description="90th percentile of the same (mm).")
    fits: bool = Field(
        description="median_mm and p90_mm (and the held-out residuals) are within the server's residual "
        "alarms and the newest cloud samples a surface (surface_variation within volume_alarm); false: "
        "e.g. a blob of points, not a band."
    )
    held_out_median_mm: float | None = Field(
        None,
        description="Median |SDF| (mm) at up to N more of the newest frame's points, which neither the "
        "network nor the refinement saw (absent when the frame had no more); fits needs these within the "
        "alarms too, so a surface refined through the N points it was given is not taken for a fit.",
    )
    held_out_p90_mm: float | None = Field(None, description="90th percentile of the same (mm).")
    surface_variation: float | None = Field(
        None,
        description="Median surface variation of the newest frame's points (smallest eigenvalue of each "
        "point's 32-neighbourhood covariance over their sum): near 0 when they sample a surface, about 0.2 "
        "and more when they fill a volume; fits needs it within the server's volume_alarm.",
    )
    feedforward_median_mm: float | None = Field(
        None,
        description="The median before test-time refinement (mm); absent when the server does not refine.",
    )
    refinement: Literal["off", "applied", "shortened", "reverted"] = Field(
        "off",
        description="What test-time refinement did: off (the server does not refine), applied (the surface "
        "was moved onto the newest frame's points), shortened (the full refinement changed the surface's "
        "genus or components, a shorter stretch of it did not and is served) or reverted (every stretch "
        "changed them and no hole was asked for, so the feed-forward surface is served).",
    )
    view: int = Field(
        0,
        description="Which test-time view was served (0: the window as sent; see the model's views).",
    )
    blend: int = Field(
        1,
        description="How many test-time views the surface averages (1: the served view alone; at most the "
        "request's or the model's blend, fewer where the views disagree on the topology).",
    )
    views: int = Field(
        1,
        description="How many test-time views were refined to choose from (the request's views, or the "
        "model's).",
    )
    refine_frames: int = Field(
        0,
        description="How many frames' points the refinement fitted: 1 (the newest frame), more when the "
        "newest had fewer than the model's refine_window_below points and the window's older frames lent "
        "theirs; 0 when nothing was refined (no refinement, or one that was reverted).",
    )
    scale: float = Field(
        1.0,
        description="The scale s the window was served at: 1 as sent; above 1 the network saw the window s "
        "times smaller, below 1 larger: a model with a scale frame (scale_reference) shows every window at "
        "its newest cloud's size over that reference, and test-time rescaling (rescale_outside) a window "
        "whose first surface was far larger than the model's trained bands (the surface and the residuals "
        "are in the window's own metres either way).",
    )
    companion: Literal["off", "blended", "declined", "chosen"] = Field(
        "off",
        description="Whether the companion model's surface (companion_model) was averaged in: off (no "
        "companion, or a request without blending), blended, or declined (the surfaces' topologies "
        "differed, or the mean changed it or left the newest frame); with companion_views, chosen (the "
        "served view is the companion's), blended (one of its views is in the blend) or declined (none).",
    )


class SdfQuery(BaseModel):
    """Signed distances at query points."""

    session_id: str = Field(description="Session id.")
    frame_idx: int = Field(description="Newest frame of the window the distances reflect.")
    n_points: int = Field(description="Query points.")
    outside_domain: int = Field(
        description="Query points outside the model domain (values there are "
        "extrapolated by the network, not reconstructed)."
    )
    sdf: list[float] = Field(description="Signed distance per point, meters, negative inside.")
    center: list[float] = Field(description="World point (m) at the centre of the model domain.")
    residual: ObservationResidual = Field(description="Observation residual of the window's newest frame.")


class SdfGrid(BaseModel):
    """An SDF grid (JSON form; the .npy form carries the same facts in headers)."""

    session_id: str = Field(description="Session id.")
    frame_idx: int = Field(description="Newest frame of the window the grid reflects.")
    resolution: int = Field(description="Lattice points per axis R.")
    shape: list[int] = Field(description="[R, R, R], indexed [ix, iy, iz].")
    origin: list[float] = Field(description="World position (m) of grid[0, 0, 0].")
    voxel_size: float = Field(
        description="Lattice spacing, meters: grid[i, j, k] is at origin + voxel * (i, j, k)."
    )
    sdf: list[float] = Field(description="R^3 signed distances in meters, C order (z fastest).")
    center: list[float] = Field(description="World point (m) at the centre of the model domain.")
    residual: ObservationResidual = Field(description="Observation residual of the window's newest frame.")


class ModelInfo(BaseModel):
    """The loaded model and the limits the service applies."""

    model_config = ConfigDict(protected_namespaces=())

    model_id: str = Field(description="Method and a digest of the graphs' sha256s.")
    method: str = Field(description="Model family.")
    window: int = Field(description="Window length T the model was trained on (sessions keep 1..T frames).")
    points_per_frame: int = Field(
        description="Points per frame the encoder sees (each cloud is reduced to it)."
    )
    code_dim: int = Field(description="Width of a frame code.")
    frame: dict[str, Any] = Field(description="World (m) -> model transform: center, scale, half_extent.")
    domain_world: dict[str, list[float]] = Field(
        description="The model domain in world meters around the manifest's centre: min and max corners "
        "(canonical models move it with the observations; see anchor)."
    )
    anchor: str = Field(
        description='Where a window\'s domain sits: "fixed" at frame.center, or "observed_median", '
        "centred on the coordinate-wise median of the window's newest cloud (a client's centre always "
        "overrides)."
    )
    residual_alarm_mm: float = Field(
        description="Median observation residual (mm) above which a surface is flagged fits: false."
    )
    residual_p90_alarm_mm: float = Field(
        description="90th-percentile observation residual (mm) above which a surface is flagged too."
    )
    volume_alarm: float = Field(
        description="Surface variation of the newest cloud above which it is taken for a volume of points, "
        "not a band's surface, and flagged fits: false."
    )
    refine_steps: int = Field(description="Test-time refinement steps per window (0: feed-forward only).")
    refine_reference_points: int = Field(
        description="Points over the domain whose feed-forward values each refinement step keeps."
    )
    refine_guard_resolution: int = Field(
        description="Lattice resolution at which a refinement's topology is compared with the feed-forward "
        "field's (a change shortens or reverts it); 0: no guard."
    )
    refine_fallback_steps: list[int] = Field(
        description="Shorter refinements the guard tries, longest first, before reverting."
    )
    refine_open_ratio: float = Field(
        description="The guard keeps a refinement that gives a genus-0 feed-forward surface the ring's hole "
        "(genus 1) when its median residual is at most this share of the feed-forward one (and within the "
        "alarms); 0: never."
    )
    refine_window_below: int = Field(
        description="When the newest frame has fewer than this many points in the domain, the refinement "
        "fits the window's older frames' points too (residual.refine_frames); 0: the newest frame's alone. "
        "By default the model's points per frame."
    )
    rescale_outside: list[float] = Field(
        description="[low, high]: a window whose served surface's size over the model's band_size_m is "
        "below low or above high is served again scaled into the trained sizes (residual.scale); [0, 0]: "
        "never (also when band_size_m is 0)."
    )
    band_size_m: float = Field(
        description="Mean size (m) of the model's trained bands (standard deviation of a true surface along "
        "its principal axis); 0: not known."
    )
    scale_reference: float = Field(
        0.0,
        description="The model's scale frame (model units): every window is shown to the network divided "
        "by its newest cloud's in-plane size over this reference, kept within scale_bounds, and its "
        "surface scaled back (residual.scale); 0: none, windows are shown as sent.",
    )
    scale_bounds: list[float] = Field(
        default_factory=lambda: [1.0, 1.0], description="[low, high] of that scale."
    )
    scale_dead_zone: list[float] = Field(
        default_factory=lambda: [1.0, 1.0],
        description="[low, high] of the newest cloud's size over scale_reference within which a window "
        "is shown as sent (scale 1); outside it a window is brought to the nearer edge. [1, 1]: none.",
    )
    scale_power: float = Field(
        1.0,
        description="The scale frame's power: the newest cloud's size over scale_reference is raised to "
        "it before the bounds, so a window is brought that share (in log) of the way to the reference; "
        "1: all the way.",
    )
    views: int = Field(
        description="Test-time views per window: the window is reconstructed in this many orientations "
        "and the one that fits the newest frame best is served, preferring those whose surface has a "
        "hole (1: the window as sent). The default of a request's views, and the most it may ask for.",
    )
    blend: int = Field(
        description="Test-time views averaged into the served surface (1: the chosen view alone). The "
        "default of a request's blend, and the most it may ask for.",
    )
    reanchor_m: float = Field(
        description="observed_median: a session re-centres when the band's median moves farther (m)."
    )
    opset: int = Field(description="ONNX opset.")
    created_at: str = Field(description="Export time.")
    versions: dict[str, str] = Field(description="Library versions at export.")
    metrics: dict[str, Any] = Field(description="The checkpoint's evaluation summary.")
    checkpoint: dict[str, Any] = Field(description="Where the weights came from.")
    companion: dict[str, Any] | None = Field(
        None,
        description="The companion model (companion_model): its method and where its weights came from; "
        "null when there is none.",
    )
    limits: dict[str, Any] = Field(description="Service limits: points, resolutions, body size, sessions.")


class Health(BaseModel):
    """Liveness."""

    status: str = Field(description='"ok".')


class Ready(BaseModel):
    """Readiness: the model is loaded."""

    status: str = Field(description='"ready".')
    model_id: str = Field(description="The loaded model.")


__all__ = [
    "FrameAck",
    "Health",
    "ModelInfo",
    "ObservationResidual",
    "Pose",
    "Ready",
    "SdfGrid",
    "SdfQuery",
    "SessionCreate",
    "SessionInfo",
    "SessionList",
    "SessionSummary",
]
