"""Loading a model bundle (``manifest.json`` + ONNX graphs written by ``parco export``) into onnxruntime.

Every file is read once, its sha256 compared with the manifest, and the session built from exactly
those verified bytes, so a file changed after export is refused with ``BundleIntegrityError`` and can
never be half-loaded. The bundled default model lives at ``DEFAULT_MODEL_DIR`` (``service/bundled/``).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import onnxruntime as ort

from parco.core.frames import ModelFrame
from parco.core.manifest import GRAPHS, MANIFEST_NAME, Manifest
from parco.service.engine.errors import BundleError, BundleIntegrityError

DEFAULT_MODEL_DIR = Path(__file__).resolve().parents[1] / "bundled"
"""The bundled default model (``service/bundled/``): what the service loads when given no model."""
COMPANION_MODEL_DIR = Path(__file__).resolve().parents[1] / "companion"
"""A companion for the bundled model (``service/companion/``: stage 7's weights, the default before stage
14, without a frame of scale), served beside it only when the ``companion_model`` setting names it
(``EngineConfig.companion``)."""


def session_options(threads: int) -> ort.SessionOptions:
    """onnxruntime settings for this 2-core machine: ``threads`` intra-op threads that sleep instead of
    spinning when idle (spinning threads steal the core the other request or the BLAS pool needs;
    measured slower), one inter-op thread, sequential execution, all graph optimisations."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = int(threads)
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    so.log_severity_level = 3  # errors only
    return so


@dataclass
class Bundle:
    """A verified bundle in memory: its manifest, frame and the bytes of each graph."""

    directory: Path
    """Where it was loaded from."""
    manifest: Manifest
    """The parsed manifest."""
    frame: ModelFrame
    """World (m) <-> model units."""
    graphs: dict[str, bytes]
    """Role -> verified ONNX bytes."""

    def session(self, role: str, threads: int = 1) -> ort.InferenceSession:
        """An onnxruntime CPU session for one graph, checked against the manifest's input/output names."""
        entry = self.manifest.files[role]
        try:
            sess = ort.InferenceSession(
                self.graphs[role], sess_options=session_options(threads), providers=["CPUExecutionProvider"]
            )
        except Exception as e:  # onnxruntime raises its own exception types
            raise BundleError(f"{self.directory / entry.path}: onnxruntime cannot load it: {e}") from e
        ins = [i.name for i in sess.get_inputs()]
        outs = [o.name for o in sess.get_outputs()]
        if ins != entry.inputs or outs != entry.outputs:
            raise BundleError(
                f"{self.directory / entry.path}: graph has inputs {ins} / outputs {outs}, "
                f"manifest says {entry.inputs} / {entry.outputs}"
            )
        return sess


def load_bundle(directory: str | Path = DEFAULT_MODEL_DIR) -> Bundle:
    """Read and verify a bundle folder; ``BundleError`` / ``BundleIntegrityError`` name the problem."""
    directory = Path(directory)
    path = directory / MANIFEST_NAME
    if not path.is_file():
        raise BundleError(
            f"no model bundle at {directory} (missing {MANIFEST_NAME}); write one with "
            f"`parco export --checkpoint CKPT --out {directory}`"
        )
    try:
        manifest = Manifest.from_dict(json.loads(path.read_text()))
        frame = ModelFrame.from_dict(manifest.frame)
    except (ValueError, KeyError, TypeError) as e:
        raise BundleError(f"{path}: {e}") from e
    missing = [g for g in GRAPHS if g not in manifest.files]
    if missing:
        raise BundleError(f"{path}: no file for graph(s) {missing}")
    graphs = {}
    for role in GRAPHS:
        entry = manifest.files[role]
        if Path(entry.path).name != entry.path:
            raise BundleError(f"{path}: file {entry.path!r} is not a plain name inside the bundle folder")
        file = directory / entry.path
        try:
            data = file.read_bytes()
        except OSError as e:
            raise BundleError(f"{file}: cannot read it ({e.strerror})") from e
        digest = hashlib.sha256(data).hexdigest()
        if digest != entry.sha256:
            raise BundleIntegrityError(
                f"{file}: sha256 {digest} does not match the manifest's "
                f"{entry.sha256} (the file changed after export; re-export it)"
            )
        graphs[role] = data
    return Bundle(directory=directory, manifest=manifest, frame=frame, graphs=graphs)
