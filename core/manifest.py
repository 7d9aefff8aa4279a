"""The manifest of an exported model: what each ONNX file computes, how world points become model
inputs, what the model was trained on, and a sha256 per file so the loader can refuse a changed one.

The exporter writes it and the engine reads it, so this module is the one definition of the bundle
format. It never imports torch (the service reads manifests).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

FORMAT = "parco-onnx-bundle"
VERSION = 1
MANIFEST_NAME = "manifest.json"
DEFAULT_OPSET = 17
"""ONNX opset the exporter writes unless told otherwise (17 is the oldest it supports)."""

# The bundle's graphs, by role. "decoder" and "decoder_grad" take the SIREN parameters that "modulator"
# computes from z once per window, so querying a window's surface never re-runs the modulator MLPs.
ENCODER, AGGREGATOR, MODULATOR, DECODER, DECODER_GRAD = (
    "encoder",
    "aggregator",
    "modulator",
    "decoder",
    "decoder_grad",
)
GRAPHS = (ENCODER, AGGREGATOR, MODULATOR, DECODER, DECODER_GRAD)


def sha256_file(path: str | Path, block: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


@dataclass
class FileEntry:
    """One file of the bundle."""

    path: str
    """File name relative to the bundle folder."""
    sha256: str
    """Hex sha256 of the file's bytes."""
    bytes: int
    """File size."""
    inputs: list[str] = field(default_factory=list)
    """Graph input names, in order (ONNX files)."""
    outputs: list[str] = field(default_factory=list)
    """Graph output names, in order (ONNX files)."""


@dataclass
class SirenLayout:
    """How the modulator's outputs feed the decoder: a sine MLP 3 -> hidden (x n_layers) -> 1.

    ``f(x) = w_out . h_L + b_out`` with ``h_0 = x`` and ``h_l = sin(h_{l-1} W_l^T + b_l)``; every frequency
    factor omega is already folded into the weights, so the decoder applies none.
    """

    n_layers: int
    """Sine layers L."""
    hidden: int
    """Width H of every sine layer."""
    param_names: list[str]
    """Names of the modulator outputs = the decoder inputs after ``points``: w0, b0, ..., w_out, b_out."""
    param_shapes: list[list[int]]
    """Their shapes: w_l (H, H_in), b_l (H,), w_out (1, H), b_out (1,)."""


@dataclass
class Manifest:
    """Everything the engine needs to know about an exported model besides the graphs themselves."""

    method: str
    """Model family ("parco", "parco_no_temporal", "inr_dom")."""
    config: dict[str, Any]
    """The full training config (``ParcoConfig.to_dict``) the checkpoint was built from: provenance only;
    everything the runtime needs has a field of its own."""
    window: int
    """Window length T the model was trained on; the aggregator accepts 1 <= T' <= T codes."""
    points_per_frame: int
    """Points per frame the encoder was trained on; the engine brings every cloud to this count."""
    code_dim: int
    """Width d of a frame code and of z."""
    neighbours: int
    """k of the encoder's kNN graph: a frame needs at least this many points."""
    frame: dict[str, Any]
    """The world (m) -> model transform and domain (``ModelFrame.to_dict``)."""
    domain: dict[str, Any]
    """The cubic model domain: ``{"half_extent": h, "min": [-h]*3, "max": [h]*3, "units": "model"}``."""
    siren: SirenLayout
    """Decoder parameter layout."""
    files: dict[str, FileEntry]
    """Graph role (``GRAPHS``) -> file."""
    opset: int
    """ONNX opset of every graph."""
    versions: dict[str, str]
    """Library versions at export (torch, onnx, numpy, python) and the exporter used."""
    metrics: dict[str, Any] = field(default_factory=dict)
    """The checkpoint's evaluation summary (``blob["metrics"]``), as saved by training."""
    checkpoint: dict[str, Any] = field(default_factory=dict)
    """Where the weights came from: file name, sha256, training step, and for a fine-tune ``init``,
    the checkpoint its run started from (file, sha256, step, and that one's own ``init``); for an
    average of checkpoints (``parco average``), ``averaged``: each source's file, sha256, step, init."""
    export_check: dict[str, Any] = field(default_factory=dict)
    """onnxruntime vs torch on a random window at export time (max abs differences)."""
    anchor: str = "fixed"
    """Where a window's model frame sits (``parco.core.frames.ANCHORS``): "fixed" at
    ``frame.center`` (format v1 models) or "observed_median", the canonical frame centred on the
    coordinate-wise median of the window's newest cloud, as the model was trained."""
    scale_reference: float = 0.0
    """The canonical frame's scale (``core.frames.observation_scale``): a window is shown to the network
    divided by its newest cloud's in-plane size over this reference (model units), kept within
    ``scale_bounds``, and served as s g(x / s), as the model was trained; 0: no scale frame."""
    scale_bounds: list[float] = field(default_factory=lambda: [1.0, 1.0])
    """(low, high) of that scale."""
    scale_dead_zone: list[float] = field(default_factory=lambda: [1.0, 1.0])
    """(low, high) of the measured sizes (over the reference) shown as sent; [1, 1]: none."""
    scale_power: float = 1.0
    """The partial frame's power: the measured size over the reference is raised to it; 1: the full frame."""
    band_size_m: float = 0.0
    """The mean size (m) of the training distribution's bands (``core.metrics.principal_size`` of each
    true surface), which test-time rescaling measures served surfaces against
    (``service/engine/rescale.py``); 0: not known, so no window is rescaled."""
    created_at: str = ""
    """UTC time of the export."""
    format: str = FORMAT
    """Bundle format tag."""
    version: int = VERSION
    """Bundle format version."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n"

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Manifest:
        """Inverse of ``to_dict``; raises ValueError naming what is missing or unexpected."""
        if d.get("format") != FORMAT:
            raise ValueError(f"not a {FORMAT} manifest (format={d.get('format')!r})")
        if d.get("version") != VERSION:
            raise ValueError(f"unsupported {FORMAT} version {d.get('version')!r} (expected {VERSION})")
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"manifest has unknown keys {sorted(unknown)}")
        if "neighbours" not in d:  # written before the field existed: the encoder config holds it
            d = {**d, "neighbours": d.get("config", {}).get("encoder", {}).get("k")}
        try:
            files = {role: FileEntry(**e) for role, e in d["files"].items()}
            kwargs = {**d, "files": files, "siren": SirenLayout(**d["siren"])}
            return cls(**kwargs)
        except (KeyError, TypeError) as e:
            raise ValueError(f"malformed manifest: {e}") from None

    @classmethod
    def read(cls, directory: str | Path) -> Manifest:
        path = Path(directory) / MANIFEST_NAME
        return cls.from_dict(json.loads(path.read_text()))

    def write(self, directory: str | Path) -> Path:
        path = Path(directory) / MANIFEST_NAME
        path.write_text(self.to_json())
        return path


__all__ = [
    "AGGREGATOR",
    "DECODER",
    "DECODER_GRAD",
    "DEFAULT_OPSET",
    "ENCODER",
    "FORMAT",
    "GRAPHS",
    "MANIFEST_NAME",
    "MODULATOR",
    "VERSION",
    "FileEntry",
    "Manifest",
    "SirenLayout",
    "sha256_file",
]
