"""The service's settings: every knob, read from ``PARCO_*`` environment variables and validated at start-up.

``parco serve`` turns each field into a flag (``--max-sessions`` for ``max_sessions``); a flag beats the
environment, which beats the default. Tests build ``Settings(...)`` directly.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from parco.service.engine import BACKENDS, MAX_POINTS, MAX_RESOLUTION, MIN_POINTS, MIN_RESOLUTION
from parco.service.engine.bundle import DEFAULT_MODEL_DIR
from parco.service.engine.rescale import RescaleConfig

MIN_IDLE_TTL_S = 1.0
"""The shortest idle time-to-live of a session (a shorter one would end before its first frame)."""


class Settings(BaseSettings):
    """Model, network, limits, lifetimes and threads of one service process."""

    model_config = SettingsConfigDict(env_prefix="PARCO_", extra="forbid", frozen=True)

    # ---- model and network
    model_dir: Path = Field(
        DEFAULT_MODEL_DIR, description="Model bundle folder (manifest.json + ONNX graphs)."
    )
    companion_model: Path | None = Field(
        None,
        description="A second model bundle folder whose surface is averaged with the model's where their "
        "topologies agree and the mean still fits the newest frame (Parco-Companion); twice the work of a "
        "window. Unset: off. It must share the model's frame, anchor, window and point count. The package "
        "ships one for the bundled model: service/companion/ (stage 7's weights, the default before "
        "stage 14).",
    )
    companion_views: int = Field(
        0,
        ge=0,
        le=7,
        description="With a companion model: 0 averages its whole surface with the model's (twice the work); "
        "k > 0 shares the test-time views instead: the companion serves the last k of a request's views (at "
        "most all but the first), the model the others, and the choice and the blend run over all of them "
        "(about the work of a window without a companion; Parco-Companion: chosen, blended or declined). "
        "Not with rescale_outside.",
    )
    host: str = Field("127.0.0.1", description="Interface to listen on (0.0.0.0 in a container).")
    port: int = Field(8000, ge=0, le=65535, description="TCP port.")
    api_key: SecretStr | None = Field(
        None,
        description="One admin key, named 'default': if set (or any of api_keys_file / api_keys), /v1 "
        "requests need 'Authorization: Bearer KEY' (401 otherwise).",
    )
    api_keys_file: Path | None = Field(
        None,
        description="File of API keys, a line 'NAME ROLE sha256:HEX' each (role client or admin; '#' "
        "comments), as 'parco keygen' writes them. A client key uses only the sessions it created (another "
        "key's are 404); an admin key every session, and GET /v1/sessions. A bad file stops the start.",
    )
    api_keys: str | None = Field(
        None,
        description="More API keys, comma-separated 'NAME:ROLE:sha256:HEX' (the keys file's entries, "
        "where a file is awkward).",
    )
    log_level: Literal["critical", "error", "warning", "info", "debug"] = Field(
        "info", description="Log level."
    )

    # ---- gRPC front-end (parco.service.grpc), beside HTTP on the same engine, sessions and limits
    grpc: bool = Field(
        True, description="Serve gRPC (parco.v1, health, reflection) on grpc_port too (false: HTTP only)."
    )
    grpc_port: int = Field(
        50051, ge=0, le=65535, description="gRPC TCP port, on the same host (0: any free one)."
    )
    grpc_max_concurrent_rpcs: int = Field(
        64,
        ge=1,
        description="gRPC calls open at once, streams included; more are refused RESOURCE_EXHAUSTED.",
    )
    grpc_max_send_bytes: int = Field(
        256 * 2**20, ge=1024, description="Largest gRPC message sent (a mesh or SDF grid), in bytes."
    )
    grpc_max_connection_idle_s: float = Field(
        300.0, gt=0, description="Seconds a gRPC connection without calls is kept open."
    )
    grpc_grace_s: float = Field(
        5.0, ge=0, description="Seconds gRPC calls in progress get to end when the service stops."
    )

    # ---- threads and admission
    workers: int = Field(
        2,
        ge=1,
        le=64,
        description="Threads that answer meshes, SDF grids and queries and reconstructions (pushed frames "
        "have frame_workers of their own).",
    )
    max_in_flight: int = Field(
        16,
        ge=1,
        description="Mesh, SDF and reconstruction requests admitted at once (computing or waiting); more "
        "get 503 + Retry-After.",
    )
    frame_workers: int = Field(
        2,
        ge=1,
        le=64,
        description="Threads that parse and encode pushed frames, apart from the workers that answer "
        "meshes, SDF and reconstructions: a push never waits behind a mesh.",
    )
    max_frames_in_flight: int = Field(
        32,
        ge=1,
        description="Frame pushes admitted at once (parsed, waiting for or on a frame worker); more get 503 "
        "+ Retry-After.",
    )
    max_pending_per_session: int = Field(
        4, ge=1, description="Requests one session may have waiting or running; more get 429 + Retry-After."
    )
    retry_after_s: int = Field(1, ge=0, description="Seconds sent in Retry-After with 429 / 503.")

    # ---- connections (slow and idle clients)
    body_timeout_s: float = Field(
        4.0,
        gt=0,
        description="Seconds a request body may take to arrive, plus one second per body_min_rate bytes "
        "that have arrived; a slower body is answered 408 and its connection closed.",
    )
    body_min_rate: int = Field(
        256 * 1024,
        ge=1,
        description="Bytes per second a body must keep up beyond body_timeout_s (each arrived chunk "
        "extends the deadline by its size over this rate).",
    )
    header_timeout_s: float = Field(
        4.0,
        gt=0,
        description="Seconds a request line and headers may take, from the connection opening or the "
        "previous response; then the connection is closed (parco serve).",
    )
    keep_alive_timeout_s: float = Field(
        5.0, gt=0, description="Seconds an idle connection is kept open between requests (parco serve)."
    )
    max_header_bytes: int = Field(
        16 * 1024,
        ge=1024,
        le=1024 * 1024,
        description="Most bytes of a request line and headers held while they are incomplete "
        "(h11_max_incomplete_event_size); more is answered 400 (parco serve).",
    )
    engine_threads: int = Field(
        0, ge=0, description="SDF evaluation threads of the engine (0: min(2, CPUs))."
    )
    encoder_threads: int = Field(
        2, ge=1, description="onnxruntime threads of the encoder / aggregator graphs."
    )
    backend: str = Field("numpy", description=f"SDF evaluator: one of {list(BACKENDS)}.")

    # ---- sessions
    max_sessions: int = Field(
        64,
        ge=1,
        description="Live sessions; creating one more evicts the least "
        "recently used idle session (410 'evicted').",
    )
    idle_ttl_s: float = Field(
        300.0, ge=MIN_IDLE_TTL_S, description="Default idle time-to-live of a session (seconds)."
    )
    max_idle_ttl_s: float = Field(
        3600.0, ge=MIN_IDLE_TTL_S, description="Largest idle_ttl_s a client may ask for."
    )
    max_lifetime_s: float = Field(14400.0, gt=0, description="A session ends this long after creation.")
    tombstone_ttl_s: float = Field(3600.0, ge=0, description="How long an ended session still answers 410.")
    max_tombstones: int = Field(10000, ge=0, description="Ended sessions remembered for 410 answers.")
    sweep_interval_s: float = Field(5.0, gt=0, description="Seconds between background expiry sweeps.")
    redis_url: SecretStr | None = Field(
        None,
        description="Redis URL (redis://[:password@]host:6379/0) of a session store shared by replicas, "
        "so sessions outlive a process; unset: sessions live in this process's memory.",
    )

    # ---- session events (the live viewer)
    max_event_streams: int = Field(
        32,
        ge=1,
        description="Open GET /v1/sessions/{id}/events streams this process serves at once; more get 503 "
        "+ Retry-After (streams hold no max_in_flight slot).",
    )

    # ---- request limits
    min_points: int = Field(MIN_POINTS, ge=1, description="Fewest points per frame inside the model domain.")
    max_points: int = Field(MAX_POINTS, ge=1, description="Most points per frame or cloud (413 beyond).")
    max_query_points: int = Field(1_000_000, ge=1, description="Most query points of one POST .../sdf (413).")
    max_body_bytes: int = Field(64 * 2**20, ge=1024, description="Largest request body in bytes (413).")
    min_resolution: int = Field(16, description="Smallest mesh / SDF grid resolution (422 below).")
    max_resolution: int = Field(256, description="Largest mesh resolution (422 above).")
    max_sdf_resolution: int = Field(128, description="Largest SDF grid resolution (R^3 values; 422 above).")
    default_resolution: int = Field(128, description="Mesh resolution when none is given.")

    # ---- canonical frame and observation residual
    residual_alarm_mm: float = Field(
        5.0,
        gt=0,
        description="A surface whose median distance to the newest frame's points exceeds this (mm) is "
        "flagged Parco-Observation-Fit: false (e.g. a cloud that is not a band).",
    )
    residual_p90_alarm_mm: float = Field(
        8.0,
        gt=0,
        description="... and so is one whose 90th-percentile distance exceeds this (mm): a volume of points "
        "(a blob) leaves many of them off any surface.",
    )
    volume_alarm: float = Field(
        0.14,
        gt=0,
        le=1 / 3,
        description="... and so is a newest cloud whose surface variation exceeds this (0 for points on a "
        "surface, 1/3 at most): a cloud that fills a volume is not a band, whatever surface fits it.",
    )
    reanchor_m: float = Field(
        0.01,
        ge=0,
        description="Canonical (observed_median) models: a session's domain re-centres when the newest "
        "cloud's median moves farther than this (m) from it.",
    )
    refine_steps: int = Field(
        40,
        ge=0,
        le=500,
        description="Test-time refinement: Adam steps moving each window's FiLM shifts so the surface "
        "passes through the newest frame (0: the feed-forward field alone).",
    )
    refine_reference_points: int = Field(
        512,
        ge=16,
        le=4096,
        description="Test-time refinement: points spread over the domain whose feed-forward values each "
        "step keeps (with the newest frame's, the rows of every step: fewer are faster).",
    )
    refine_guard_resolution: int = Field(
        48,
        ge=0,
        le=256,
        description="Topology guard of the refinement: the feed-forward and the refined field are meshed "
        "at this resolution and the refinement is undone when their genus or component counts differ "
        "(0: no guard; else at least 8).",
    )
    refine_fallback_steps: list[int] = Field(
        [20, 10],
        max_length=8,
        description="When the guard undoes the full refinement: shorter stretches of it (steps below "
        "refine_steps; larger ones are ignored), tried longest first; the first that passes is served "
        "(Parco-Refinement: shortened). Empty: revert at once.",
    )
    refine_open_ratio: float = Field(
        0.5,
        ge=0,
        le=1,
        description="The guard also keeps a refinement that gives a genus-0 feed-forward surface (no band "
        "has genus 0) the ring's hole (genus 1, one connected surface) when it fits the newest frame "
        "within the alarms with at most this share of the feed-forward median residual (0: any change "
        "of topology is undone).",
    )
    refine_window_below: int | None = Field(
        None,
        ge=0,
        le=MAX_POINTS,
        description="Test-time refinement of a sparse frame: when the newest frame has fewer than this many "
        "points in the domain, the refinement fits the distinct points of the window's frames (at most the "
        "model's point count of them) instead of the newest frame's alone (Parco-Refine-Frames); 0: never; "
        "unset: the model's points per frame (GET /v1/model reports the number in use).",
    )

    rescale_outside: list[float] = Field(
        [0.0, 0.0],
        min_length=2,
        max_length=2,
        description="Test-time rescaling: a window whose served surface's size over the model's band_size_m "
        "is below the first or above the second is served again scaled into the trained bands' sizes "
        "(Parco-Scale); 0,0: never (the default); 0,1.125: larger bands only.",
    )

    views: int = Field(
        5,
        ge=1,
        le=8,
        description="Test-time views: each window is encoded, modulated and refined in this many "
        "orientations (the first is the window as sent; the others a fixed seeded set of rotations) and "
        "the one whose surface passes closest to the newest frame is served (Parco-View), preferring views "
        "whose surface has a hole (a band's does). Each view costs one encoding and one refinement; 1: "
        "the window as sent, alone.",
    )
    blend: int = Field(
        3,
        ge=1,
        le=8,
        description="Test-time views averaged into the served surface: the chosen view and up to blend - 1 "
        "more whose surface has its topology, closest to the newest frame first (the mean of their signed "
        "distances, served where its surface keeps that topology and fits the newest frame as the chosen "
        "view does; Parco-Blend says how many). Each blended view costs one more evaluation of every SDF "
        "value; 1: the chosen view alone. At most the views there are can be blended.",
    )

    @property
    def max_drain_bytes(self) -> int:
        """The most bytes of a body left unread by an early answer (401, 404, 413, ...) that the server
        still reads and discards, so the client sees the answer rather than a reset; a larger declared
        body gets the answer with its connection closed."""
        return 4 * self.max_body_bytes

    @model_validator(mode="after")
    def _check(self) -> Settings:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {list(BACKENDS)}, got {self.backend!r}")
        if not MIN_RESOLUTION <= self.min_resolution <= self.max_resolution <= MAX_RESOLUTION:
            raise ValueError(
                f"need {MIN_RESOLUTION} <= min_resolution <= max_resolution <= {MAX_RESOLUTION}, "
                f"got {self.min_resolution}, {self.max_resolution}"
            )
        if not self.min_resolution <= self.default_resolution <= self.max_resolution:
            raise ValueError(
                f"default_resolution={self.default_resolution} is outside "
                f"[{self.min_resolution}, {self.max_resolution}]"
            )
        if not self.min_resolution <= self.max_sdf_resolution <= MAX_RESOLUTION:
            raise ValueError(
                f"max_sdf_resolution={self.max_sdf_resolution} is outside "
                f"[{self.min_resolution}, {MAX_RESOLUTION}]"
            )
        if self.min_points > self.max_points:
            raise ValueError(f"min_points={self.min_points} exceeds max_points={self.max_points}")
        if self.refine_guard_resolution and self.refine_guard_resolution < MIN_RESOLUTION:
            raise ValueError(
                f"refine_guard_resolution={self.refine_guard_resolution} must be 0 (no guard) or at least "
                f"{MIN_RESOLUTION}"
            )
        if any(s < 1 for s in self.refine_fallback_steps):
            raise ValueError(
                f"refine_fallback_steps={self.refine_fallback_steps} must be positive step counts"
            )
        try:
            RescaleConfig(outside=tuple(self.rescale_outside))
        except ValueError as e:
            raise ValueError(f"rescale_outside={self.rescale_outside}: {e}") from e
        if self.idle_ttl_s > self.max_idle_ttl_s:
            raise ValueError(f"idle_ttl_s={self.idle_ttl_s} exceeds max_idle_ttl_s={self.max_idle_ttl_s}")
        return self


__all__ = ["MIN_IDLE_TTL_S", "Settings"]
