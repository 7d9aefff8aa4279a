"""The torch-free inference engine: an exported bundle (``bundle``) evaluated with onnxruntime and
numpy (``engine``, ``siren``), with typed errors the HTTP service maps to status codes (``errors``)
and one timing record per call (``timing``).

    engine = Engine.load()                       # service/bundled/, sha256-checked
    rec = engine.reconstruct(clouds_in_meters)   # window (oldest first) -> world-frame mesh
    glb = rec.to_bytes("glb")
"""

from parco.service.engine.bundle import COMPANION_MODEL_DIR, DEFAULT_MODEL_DIR, Bundle, load_bundle
from parco.service.engine.engine import (
    BACKENDS,
    MAX_POINTS,
    MAX_RESOLUTION,
    METHODS,
    MIN_POINTS,
    MIN_RESOLUTION,
    Engine,
    EngineConfig,
    Grid,
    PreparedFrame,
    Quality,
    Reconstruction,
    Residual,
    SDFField,
    SdfValues,
    WindowFit,
)
from parco.service.engine.errors import (
    BundleError,
    BundleIntegrityError,
    EngineError,
    InvalidCenterError,
    InvalidInputError,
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
    WorkCancelledError,
)
from parco.service.engine.stream import FrameStream
from parco.service.engine.timing import Timings

__all__ = [
    "BACKENDS",
    "COMPANION_MODEL_DIR",
    "DEFAULT_MODEL_DIR",
    "MAX_POINTS",
    "MAX_RESOLUTION",
    "METHODS",
    "MIN_POINTS",
    "MIN_RESOLUTION",
    "Bundle",
    "BundleError",
    "BundleIntegrityError",
    "Engine",
    "EngineConfig",
    "EngineError",
    "FrameStream",
    "Grid",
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
    "PreparedFrame",
    "Quality",
    "Reconstruction",
    "Residual",
    "SDFField",
    "SdfValues",
    "Timings",
    "TooFewPointsError",
    "TooManyPointsError",
    "WindowFit",
    "WorkCancelledError",
    "load_bundle",
]
