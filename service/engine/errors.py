"""The engine's typed errors. Caller mistakes derive from ``InvalidInputError`` (the HTTP service
answers them with a 4xx and the message, which names the problem); a bad model bundle is a
``BundleError`` (the service refuses to start)."""

from __future__ import annotations


class EngineError(Exception):
    """Base of every error the engine raises on purpose."""


class InvalidInputError(EngineError, ValueError):
    """The request is wrong; the message says what and how to fix it."""


class InvalidPointsError(InvalidInputError):
    """A point cloud is not a finite (N, 3) array of meters, or lies outside the model domain."""


class PointsShapeError(InvalidPointsError):
    """A point array does not have shape (N, 3)."""


class NonFinitePointsError(InvalidPointsError):
    """Some points have NaN or infinite coordinates."""


class TooFewPointsError(InvalidPointsError):
    """Fewer points than the engine's ``min_points`` (after cropping to the model domain)."""


class NoPointsError(TooFewPointsError):
    """An empty point array (shape (0, 3))."""


class TooManyPointsError(InvalidPointsError):
    """More points than the limit of their kind (the service maps this to 413)."""

    def __init__(self, message: str, what: str = "points"):
        super().__init__(message)
        self.what = what
        """What was counted: "points" (a frame's cloud) or "query points"."""


class InvalidCenterError(InvalidInputError):
    """A per-request / per-session centre is not a finite 3-vector of meters."""


class InvalidSensorPoseError(InvalidInputError):
    """A sensor pose is not a finite 4x4 rigid transform (world from sensor, meters)."""


class InvalidWindowError(InvalidInputError):
    """A window is empty, longer than the model's T, or its codes have the wrong width."""


class InvalidMeshRequestError(InvalidInputError):
    """Unknown meshing method or format, or a resolution outside the supported range."""


class InvalidQualityError(InvalidInputError):
    """A request's test-time views or blend is not a whole number between 1 and the engine's own."""

    def __init__(self, message: str, what: str = "views"):
        super().__init__(message)
        self.what = what
        """Which one: "views" or "blend"."""


class WorkCancelledError(EngineError):
    """The caller withdrew the work while it ran (its client went away; ``cancel.py``): it stopped at
    a checkpoint, keeping what it had finished (a window's refined views) for the next request."""


class BundleError(EngineError):
    """A model bundle is missing, malformed, or not loadable by onnxruntime."""


class BundleIntegrityError(BundleError):
    """A bundle file's sha256 does not match its manifest (tampered with, truncated or replaced)."""


__all__ = [
    "BundleError",
    "BundleIntegrityError",
    "EngineError",
    "InvalidCenterError",
    "InvalidInputError",
    "InvalidMeshRequestError",
    "InvalidPointsError",
    "InvalidQualityError",
    "InvalidSensorPoseError",
    "InvalidWindowError",
    "NoPointsError",
    "NonFinitePointsError",
    "PointsShapeError",
    "TooFewPointsError",
    "TooManyPointsError",
    "WorkCancelledError",
]
