"""Configuration of the network, its losses, the data it is fed and its training, plus named presets.

Every component has a dataclass with a one-line docstring under each field. A ``ParcoConfig`` holds
them all and travels inside every checkpoint (``to_dict``/``from_dict``), so export and evaluation
rebuild the exact model without the training script. Presets are whole objects (``paper()``,
``cpu()``); command-line tweaks go through ``apply_overrides``, which rejects unknown or mistyped keys.

One pydantic ``TypeAdapter`` over these (standard-library) dataclasses does the (de)serialising and
the type checks, the same way for a checkpoint's saved config and for ``key=value`` overrides: what
stays here is only the dotted-key plumbing and the wording of the errors ("did you mean ...").
The model domain is not a config field: it is the ``ModelFrame``'s (``half_extent``), which travels
from the dataset through the checkpoint into the manifest.

This module never imports torch: the service and the data engine may read a config too.
"""

from __future__ import annotations

import dataclasses
import difflib
import typing
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal, get_args

from pydantic import BeforeValidator, ConfigDict, TypeAdapter, ValidationError, with_config

from parco.core.frames import NO_DEAD_ZONE, SCALE_BOUNDS

Method = Literal["parco", "parco_no_temporal", "inr_dom"]
METHODS: tuple[str, ...] = get_args(Method)


def _comma_separated(v: Any) -> Any:
    """``"16,16,32"`` (or ``"(16, 16, 32)"``) -> ``["16", "16", "32"]``, for tuple fields set on the
    command line; anything else passes through to pydantic unchanged."""
    if isinstance(v, str):
        return [s.strip() for s in v.strip("()[] ").split(",") if s.strip()]
    return v


Widths = Annotated[tuple[int, ...], BeforeValidator(_comma_separated)]
"""Layer widths: a tuple of ints, given as a list in a saved config or ``32,32,64`` in an override."""

PointRange = Annotated[tuple[int, int], BeforeValidator(_comma_separated)]
"""A (low, high) point count, given as a list in a saved config or ``50,400`` in an override."""

ScaleRange = Annotated[tuple[float, float], BeforeValidator(_comma_separated)]
"""A (low, high) scale, given as a list in a saved config or ``0.7,1.5`` in an override."""

_STRICT_KEYS = with_config(ConfigDict(extra="forbid"))
"""Unknown keys in a saved config or an override are errors, at every level."""


@_STRICT_KEYS
@dataclass
class EncoderConfig:
    """Per-observation encoder: learnable Fourier features, then a DGCNN, then global pooling."""

    n_fourier: int = 32
    """Number of Fourier bases m (B is m x 3); the lifted point has 2m features (paper: 32)."""
    fourier_std: float = 1.0
    """Std of the Gaussian init of B, in cycles per model unit (ours; the paper gives no value)."""
    k: int = 20
    """Neighbours per point in each EdgeConv k-NN graph (DGCNN default 20); needs points >= k."""
    edge_widths: Widths = (64, 64, 128, 256)
    """Output width of each EdgeConv layer (DGCNN classification widths)."""
    first_graph: Literal["xyz", "features"] = "xyz"
    """Space of the first k-NN graph: raw coordinates (as DGCNN's first layer) or the Fourier features."""
    emb_dim: int = 1024
    """Width of the pointwise MLP applied to the concatenated EdgeConv outputs before pooling."""
    pooling: Literal["max", "max_mean"] = "max_mean"
    """Global pooling over points: max, or max and mean concatenated (DGCNN)."""
    head_hidden: int = 512
    """Hidden width of the MLP mapping the pooled feature to the frame code."""
    norm: Literal["layer", "none"] = "layer"
    """Per-point LayerNorm after each EdgeConv and the pointwise MLP (batch-independent, unlike BN)."""
    code_dim: int = 256
    """Latent dimensionality d of a frame code and of z^t (the paper does not give d)."""
    distinct: bool = False
    """Repeated points count once (``encoder.repeats``): the k-NN graphs rank a point's repeats after
    every distinct point and the mean pooling weighs each distinct point once, so a sparse cloud brought
    up to the trained count by repetition is encoded as its own points (without it, a point's
    neighbours in a 32-point cloud repeated to 512 are mostly its own copies). A cloud without repeats
    gets the same code as without it."""


@_STRICT_KEYS
@dataclass
class AggregatorConfig:
    """Self-attention over the window's stacked frame codes; the output at the newest frame is z^t."""

    n_layers: int = 2
    """Number of self-attention layers (paper: unspecified)."""
    n_heads: int = 1
    """Attention heads; 1 is the paper's single softmax(QK^T / sqrt(d)) V."""
    block: Literal["transformer", "plain"] = "transformer"
    """"transformer": pre-LN residual attention + output projection + FFN; "plain": Z <- Attn(Z) only."""
    ffn_mult: int = 2
    """FFN hidden width as a multiple of d (transformer blocks only)."""
    positional: Literal["learned", "none"] = "learned"
    """Frame-order encoding: a learned embedding indexed from the window's end (0 = newest frame)."""
    max_window: int = 16
    """Longest window the positional embedding supports; windows of 1..max_window frames work."""
    causal: bool = False
    """Mask attention so a frame only sees older frames (changes only intermediate layers' outputs)."""


@_STRICT_KEYS
@dataclass
class DecoderConfig:
    """FiLM (shift-only) conditioned SIREN: omega_0 on the first layer only, linear output."""

    hidden: int = 256
    """Width of every hidden layer (paper: 256)."""
    n_hidden: int = 5
    """Number of sine hidden layers, each shifted by its own modulator (paper: 5)."""
    omega_0: float = 8.0
    """Frequency factor of the first layer only (paper: 8)."""
    mod_hidden: int = 256
    """Hidden width of each modulator MLP (paper: two hidden layers of 256, ReLU)."""
    mod_layers: int = 2
    """Hidden layers of each modulator MLP (paper: 2)."""
    mod_init_scale: float = 1e-3
    """Scale of the modulators' last-layer init; near zero so the decoder starts unconditioned."""
    init: Literal["siren", "sphere"] = "siren"
    """"siren": SIREN init; "sphere" (ours): SIREN init, then a short fit of the bare net to a sphere SDF."""
    sphere_radius: float = 0.8
    """Radius (model units) of the sphere fitted when init == "sphere"."""
    sphere_fit_steps: int = 200
    """Adam steps of that sphere fit (about 10 s on 2 CPU cores)."""


@_STRICT_KEYS
@dataclass
class InrDomConfig:
    """Our re-implementation of the INR-DOM baseline: hypernetwork-predicted SIREN + skeleton loss."""

    encoder: Literal["dgcnn", "pointnet"] = "dgcnn"
    """Single-frame encoder: the same DGCNN as ParCo-SDF (its EncoderConfig), or a PointNet."""
    pointnet_widths: Widths = (64, 128, 256)
    """Pointwise MLP widths of the PointNet encoder (encoder == "pointnet")."""
    siren_hidden: int = 128
    """Width of the predicted SIREN's hidden layers."""
    siren_layers: int = 3
    """Number of hidden sine layers of the predicted SIREN."""
    first_omega: float = 8.0
    """omega_0 of the predicted SIREN's first layer: ParCo-SDF's 8, so both fields have the same band
    limit over the domain. SIREN's usual 30 spans 48 rad over +-1.6 and left stray zero sets (held-out
    CD 94 mm after 1500 cpu-preset steps, with the sphere init not yet applied to INR-DOM)."""
    hidden_omega: float = 1.0
    """omega of its hidden layers (1, as in ParCo-SDF's decoder; original SIREN uses 30 everywhere)."""
    hyper_hidden: int = 256
    """Hidden width of the hypernetwork trunk."""
    hyper_layers: int = 2
    """Hidden layers of the hypernetwork trunk (ReLU)."""
    hyper_init_scale: float = 0.1
    """Heads' weight std relative to each layer's SIREN scale: at init z moves the SIREN init this much."""


@_STRICT_KEYS
@dataclass
class LossConfig:
    """Weights of L = L_surface + lambda_eik L_eik + lambda_z L_z (+ our optional additions)."""

    lambda_surface: float = 3000.0
    """Weight of Focal(|f(p)|, 0) on surface points (paper: 3000)."""
    lambda_normal: float = 50.0
    """Weight of Focal(grad f(p)/|grad f(p)| . n_p, 1) on surface points (paper: 50)."""
    lambda_eik: float = 50.0
    """Weight of the Eikonal term mean | |grad f(x)| - 1 | on off-surface queries (paper: 50)."""
    lambda_z: float = 1e-3
    """Weight of the latent penalty ||z||^2, mean over the batch (paper: 0.001)."""
    alpha: float = 2.0
    """Focal exponent: (exp(|r|) - 1)^alpha |r| (paper: 2)."""
    lambda_off: float = 0.0
    """Ours, not the paper's: SIREN's off-surface term mean exp(-off_decay |f(x)|) on off-surface queries."""
    off_decay: float = 100.0
    """Decay of that off-surface term (SIREN: 100)."""
    lambda_sdf: float = 0.0
    """Ours, not the paper's: mean |f(x) - sdf_gt(x)| on queries whose ground truth is supplied."""
    lambda_skeleton: float = 3000.0
    """INR-DOM only: weight of Focal(f(c_i), -r_i) at centerline samples c_i with tube radius r_i."""


@_STRICT_KEYS
@dataclass
class DataConfig:
    """What one training sample holds; produced by the data pipeline, consumed by the losses."""

    window: int = 8
    """Observation window length T (frames per sample; the paper does not give T)."""
    min_window: int = 8
    """Shortest window in variable-length training (each batch draws one T' in [min_window, window])."""
    points_per_frame: int = 512
    """Points per partial observation fed to the encoder (resampled with replacement if fewer)."""
    surface_points: int = 2048
    """Complete-surface points (with normals) per sample for L_surface."""
    offsurface_points: int = 2048
    """Off-surface queries per sample for L_eik: half uniform in the domain, half near the surface."""
    near_std: float = 0.05
    """Std (model units) of the Gaussian offset of the near-surface half of the off-surface queries."""
    chord_share: float = 0.0
    """Ours: share of the off-surface queries placed on chords between random centerline points (the
    ring's hole, gaps between strands; ``losses.sample_chords``). Needs the exact SDF to be useful."""
    gap_share: float = 0.0
    """Ours: share of those chord queries drawn between centerline points close in space but far
    along the band (the gaps between nearly touching strands, where twists and contacts decide the
    genus; ``losses.sample_gap_chords``); the rest are uniform pairs."""
    augment_rotate: bool = False
    """Training only: turn each window by a random angle about the vertical axis (ours, not the paper's)."""
    augment_mirror: bool = False
    """Training only: mirror each window through a vertical plane with probability 1/2 (ours)."""
    observation: Literal["masking", "camera", "mixed"] = "masking"
    """Training observations: the paper's masking, the dataset's depth cameras, or a per-window mix."""
    camera_share: float = 0.5
    """Share of camera windows in "mixed" training."""
    canonical: bool = False
    """Ours: every window in the canonical frame the engine uses, centred on the coordinate-wise
    median of its newest observation (``observation_anchor``) and cropped to the domain around it.
    Off: the dataset's fixed frame (format v1 models)."""
    anchor_jitter: float = 0.0
    """Training only: uniform offset of the canonical centre in a ball of this radius (model units)."""
    augment_rotate_any: bool = False
    """Training only: turn each window by a uniformly random 3D rotation (rotation invariance learned)."""
    sparse_share: float = 0.0
    """Training only (ours): share of camera windows thinned to a sparse view, every cloud of the
    window cut to one point count drawn log-uniformly in ``sparse_points`` (``windows.thin_clouds``)."""
    sparse_points: PointRange = (50, 400)
    """Range of that point count (inclusive), e.g. ``50,400`` on the command line."""
    scale_reference: float = 0.0
    """Ours, with ``canonical``: the canonical frame's scale. Each window is divided by s, its newest
    observation's in-plane size over this reference (model units; ``core.frames.observation_scale``),
    targets included (exact), so the network sees every band near one size and a band larger or
    smaller than the trained ones looks like a trained one; the engine serves s g(x / s). 0: no scale
    frame (every model before it). 0.34 is the median size of the newest camera clouds of the broad
    training set's windows (0.3413: ``parco data band-size --data data/broad --split train --observed``)."""
    scale_bounds: ScaleRange = SCALE_BOUNDS
    """The range s is kept in (``core.frames.SCALE_BOUNDS``)."""
    scale_dead_zone: ScaleRange = NO_DEAD_ZONE
    """Sizes over the reference shown as sent (s = 1; ``core.frames.observation_scale``): a window whose
    newest observation measures inside this range is not scaled, one outside is brought to its nearer
    edge. (1, 1): none, every window is brought to the reference."""
    scale_power: float = 1.0
    """The partial frame's power p in (0, 1] (``core.frames.observation_scale``): s is the measured size
    over the reference raised to p, so a window is brought p of the way (in log) to the reference. 1:
    the full frame. 0.5 halves the log spread of the sizes a cloud's noise adds in exchange for keeping
    half of the bands' own (``python -m parco.bench.size_measures`` reports both for a dataset)."""


@_STRICT_KEYS
@dataclass
class TrainConfig:
    """Optimisation and bookkeeping."""

    batch: int = 8
    """Samples (windows) per step."""
    lr: float = 1e-4
    """Peak Adam learning rate."""
    schedule: Literal["cosine", "constant"] = "cosine"
    """Learning-rate schedule after warm-up: cosine decay to min_lr, or constant."""
    warmup_steps: int = 500
    """Linear warm-up steps from 0 to lr."""
    min_lr: float = 1e-6
    """Final learning rate of the cosine schedule."""
    steps: int = 100_000
    """Total optimisation steps."""
    weight_decay: float = 0.0
    """AdamW weight decay."""
    grad_clip: float = 1.0
    """Clip the global gradient norm to this (0 disables)."""
    seed: int = 0
    """Seed of torch, numpy and the data sampler."""
    val_interval: int = 2000
    """Steps between validations."""
    ckpt_interval: int = 5000
    """Steps between checkpoints."""
    log_interval: int = 100
    """Steps between training-log lines."""
    device: str = "cuda"
    """torch device string ("cpu", "cuda", "cuda:0")."""
    num_threads: int = 0
    """torch.set_num_threads on CPU (0 keeps torch's default)."""
    precision: Literal["fp32", "bf16"] = "fp32"
    """The training step's forward pass: fp32, or under bf16 autocast (matrix products in bfloat16 on
    CPUs with bf16 units and on GPUs; weights, optimiser and validation stay fp32, and the exported
    graphs are fp32 either way). ``python -m parco.bench.train_step`` measures both side by side. On a
    CPU without bf16 units torch emulates it (about 8x slower there); training warns."""


@_STRICT_KEYS
@dataclass
class ParcoConfig:
    """Everything needed to build, train and rebuild one model."""

    method: Method = "parco"
    """"parco", "parco_no_temporal" (ParCo-SDF^-T: only the newest frame's code is used) or "inr_dom"."""
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    """Frame encoder (shared by all methods unless INR-DOM uses its PointNet)."""
    aggregator: AggregatorConfig = field(default_factory=AggregatorConfig)
    """Temporal aggregation (ParCo-SDF methods)."""
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    """FiLM-SIREN decoder (ParCo-SDF methods)."""
    inr_dom: InrDomConfig = field(default_factory=InrDomConfig)
    """INR-DOM baseline network (method == "inr_dom")."""
    loss: LossConfig = field(default_factory=LossConfig)
    """Loss weights."""
    data: DataConfig = field(default_factory=DataConfig)
    """Sample layout."""
    train: TrainConfig = field(default_factory=TrainConfig)
    """Optimisation."""

    def to_dict(self) -> dict[str, Any]:
        """Nested plain dict (tuples become lists) that ``json.dumps`` accepts."""
        return _ADAPTER.dump_python(self, mode="json")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ParcoConfig:
        """Inverse of ``to_dict``: missing keys take the defaults (configs saved before a field
        existed), retired keys (``RETIRED``) are dropped; an unknown key raises KeyError and a
        mistyped value ValueError, each naming the dotted key."""
        d = {k: dict(v) if isinstance(v, dict) else v for k, v in d.items()}
        for section, name in RETIRED:
            if isinstance(d.get(section), dict):
                d[section].pop(name, None)
        return _parse(d)

    def validate(self) -> ParcoConfig:
        """Raise ValueError on mistyped or inconsistent settings; returns self."""
        _parse(dataclasses.asdict(self))  # types and choices, as for a loaded config
        d, a, e = self.data, self.aggregator, self.encoder
        errors = []
        if d.min_window < 1 or d.min_window > d.window:
            errors.append(f"data.min_window={d.min_window} must be in [1, data.window={d.window}]")
        if d.window > a.max_window:
            errors.append(f"data.window={d.window} exceeds aggregator.max_window={a.max_window}")
        for name in ("chord_share", "gap_share", "camera_share", "sparse_share"):
            if not 0.0 <= getattr(d, name) <= 1.0:
                errors.append(f"data.{name}={getattr(d, name)} must be in [0, 1]")
        if d.scale_reference < 0 or (d.scale_reference > 0 and not d.canonical):
            errors.append(f"data.scale_reference={d.scale_reference} must be 0, or > 0 with data.canonical")
        if not 0 < d.scale_bounds[0] <= 1 <= d.scale_bounds[1]:
            errors.append(f"data.scale_bounds={d.scale_bounds} must be a range 0 < low <= 1 <= high")
        if not 0 < d.scale_dead_zone[0] <= 1 <= d.scale_dead_zone[1]:
            errors.append(f"data.scale_dead_zone={d.scale_dead_zone} must be a range 0 < low <= 1 <= high")
        if not 0 < d.scale_power <= 1:
            errors.append(f"data.scale_power={d.scale_power} must be in (0, 1]")
        lo, hi = d.sparse_points
        if not 1 <= lo <= hi:
            errors.append(f"data.sparse_points={d.sparse_points} must be a range 1 <= low <= high")
        if e.k > d.points_per_frame:
            errors.append(f"encoder.k={e.k} exceeds data.points_per_frame={d.points_per_frame}")
        if self.encoder.code_dim % self.aggregator.n_heads:
            errors.append(f"encoder.code_dim={self.encoder.code_dim} not divisible by aggregator.n_heads")
        if not self.encoder.edge_widths:
            errors.append("encoder.edge_widths must name at least one EdgeConv layer")
        if errors:
            raise ValueError("invalid config: " + "; ".join(errors))
        return self

    def with_method(self, method: str) -> ParcoConfig:
        """A copy for another method, keeping every size."""
        if method not in METHODS:
            raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
        return ParcoConfig.from_dict({**self.to_dict(), "method": method})


_ADAPTER: TypeAdapter[ParcoConfig] = TypeAdapter(ParcoConfig)
"""Validates a nested dict into a ``ParcoConfig`` (and dumps one back): the one (de)serialiser."""

RETIRED: tuple[tuple[str, str], ...] = (("data", "domain_half_extent"),)
"""(section, field) pairs older checkpoints saved that are no longer config fields: the model
domain is the ``ModelFrame``'s, saved beside the config (it always equalled it, 1.6 model units)."""


# ----------------------------------------------------------------------------- presets


def paper() -> ParcoConfig:
    """Paper sizes where the paper gives them (m=32, 5x256 SIREN, omega_0=8, 2x256 modulators, loss
    weights), DGCNN classification sizes elsewhere; T=8, 512 points/frame, 2048+2048 queries, batch 8.
    Meant for a GPU (about 14 s/step on the 2-core CPU)."""
    return ParcoConfig().validate()


def cpu() -> ParcoConfig:
    """Trains a useful model in about 1-2 h on 2 CPU cores: ~0.5 s per step of 8 windows on a quiet
    machine (measured with ``python -m parco.model.network --preset cpu``), 4000 steps. The decoder stays at
    the paper's size and the paper's loss terms and weights are kept; the window (T=4), points per frame
    (256), queries (512 + 512 per sample) and the DGCNN (k=10, widths 32-32-64-128) shrink. Two
    additions of ours, both to make the short CPU budget count: the decoder starts from the sphere fit
    (an init only: after 400 steps on random tori it left 98% of far-outside points positive against
    82% for the bare SIREN init, whose stray zero level sets the paper's loss removes only slowly), and
    exact-SDF supervision at the off-surface queries (lambda_sdf = 50; the simulator knows the exact
    SDF, which the paper's Isaac Sim data did not offer)."""
    cfg = ParcoConfig(
        encoder=EncoderConfig(k=10, edge_widths=(32, 32, 64, 128), emb_dim=256, head_hidden=256),
        aggregator=AggregatorConfig(max_window=8),
        decoder=DecoderConfig(init="sphere"),
        loss=LossConfig(lambda_sdf=50.0),
        data=DataConfig(
            window=4, min_window=4, points_per_frame=256, surface_points=512, offsurface_points=512
        ),
        train=TrainConfig(
            batch=8,
            lr=1e-4,
            warmup_steps=200,
            steps=4000,
            val_interval=500,
            ckpt_interval=500,
            log_interval=50,
            device="cpu",
            num_threads=2,
        ),
    )
    return cfg.validate()


def broad() -> ParcoConfig:
    """The ``cpu`` preset for the broad (format v2) data the served default is trained on: windows in
    the canonical frame (centred on the newest observation's median, any 3D rotation, the centre
    jittered by 1 cm), half camera and half masking observations, a quarter of the off-surface queries
    on centerline chords (where the genus is decided), and a longer schedule."""
    cfg = cpu()
    cfg.data = dataclasses.replace(
        cfg.data,
        observation="mixed",
        camera_share=0.5,
        canonical=True,
        anchor_jitter=0.067,
        augment_rotate_any=True,
        chord_share=0.25,
    )
    cfg.train = dataclasses.replace(cfg.train, steps=12000, warmup_steps=300, ckpt_interval=250)
    return cfg.validate()


ARCHITECTURE = ("method", "encoder", "aggregator", "decoder", "inr_dom")
"""Config sections that fix the network's shapes: a run started from another checkpoint's weights
(``--init``), or checkpoints averaged into one, must agree on these; data, loss and optimisation may
differ."""


SHAPE_FREE = (("encoder", "distinct"),)
"""(section, field) pairs of ``ARCHITECTURE`` that change what the network computes but none of its
weights' shapes: a fine-tune (``--init``) may change them, to teach the same weights the new
computation. Checkpoints averaged into one must still agree on them."""


def architecture_differences(a: ParcoConfig, b: ParcoConfig, fine_tune: bool = False) -> list[str]:
    """The ``ARCHITECTURE`` sections in which two configs differ (empty: the same network); with
    ``fine_tune``, leaving out the ``SHAPE_FREE`` fields."""
    da, db = a.to_dict(), b.to_dict()
    if fine_tune:
        for section, name in SHAPE_FREE:
            da[section].pop(name, None)
            db[section].pop(name, None)
    return [k for k in ARCHITECTURE if da[k] != db[k]]


PRESETS: dict[str, typing.Callable[[], ParcoConfig]] = {"paper": paper, "cpu": cpu, "broad": broad}


def get_preset(name: str, method: str = "parco") -> ParcoConfig:
    """A named preset (``paper`` or ``cpu``) for ``method``."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}")
    cfg = PRESETS[name]()
    return cfg if method == "parco" else cfg.with_method(method).validate()


# ----------------------------------------------------------------------------- overrides


def apply_overrides(cfg: ParcoConfig, overrides: typing.Iterable[str]) -> ParcoConfig:
    """A copy of ``cfg`` with ``"section.field=value"`` overrides applied (``"method=inr_dom"`` at top level).

    Values are parsed by the field's type (pydantic's lax mode): ints, floats, booleans
    (true/false/1/0/yes/no/on/off), tuples as comma-separated ints (``encoder.edge_widths=32,32,64``),
    and strings checked against the field's allowed choices. Unknown sections or fields, and
    unparsable values, raise ValueError naming them.
    """
    tree = cfg.to_dict()
    keys: dict[tuple[str, ...], str] = {}
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not of the form key=value")
        key, raw = (s.strip() for s in item.split("=", 1))
        *sections, name = parts = tuple(key.split("."))
        node = tree
        for depth, part in enumerate(sections):
            node = node.setdefault(part, {})  # an unknown section is reported by the validation
            if not isinstance(node, dict):
                raise ValueError(f"config key {key!r}: {'.'.join(parts[: depth + 1])} is not a section")
        if isinstance(node.get(name), dict):
            raise ValueError(f"config key {key!r} is a section; set one of its fields instead")
        node[name] = raw
        keys[parts] = key
    return _parse(tree, keys).validate()


def _parse(d: dict[str, Any], keys: dict[tuple[str, ...], str] | None = None) -> ParcoConfig:
    """``_ADAPTER.validate_python`` with its errors in our words. ``keys``: the override behind each
    dotted path, so an error names what the user typed."""
    try:
        return _ADAPTER.validate_python(d)
    except ValidationError as e:
        unknown, messages = False, []
        for err in e.errors():
            loc = tuple(str(p) for p in err["loc"])
            key = next(
                (k for parts, k in (keys or {}).items() if loc[: len(parts)] == parts[: len(loc)]),
                ".".join(loc),
            )
            if err["type"] in ("unexpected_keyword_argument", "extra_forbidden"):
                unknown = True
                valid = _field_names(loc[:-1])
                hint = difflib.get_close_matches(loc[-1], valid, n=1)
                sugg = f" (did you mean {hint[0]!r}?)" if hint else ""
                where = ".".join(loc[:-1]) or "top level"
                messages.append(
                    f"unknown config key {key!r}: no field {loc[-1]!r} at {where}{sugg}; valid: {valid}"
                )
            else:
                literal = err["type"] == "literal_error"
                why = f"expected one of {err['ctx']['expected']}" if literal else err["msg"]
                messages.append(f"bad value {err['input']!r} for config key {key!r}: {why}")
        raise (KeyError if unknown and keys is None else ValueError)("; ".join(messages)) from None


def _field_names(section: tuple[str, ...]) -> list[str]:
    """Field names of the config dataclass at a dotted path (the top level for ``()``)."""
    cls: Any = ParcoConfig
    for part in section:
        cls = typing.get_type_hints(cls)[part]
    return [f.name for f in dataclasses.fields(cls)]


__all__ = [
    "METHODS",
    "PRESETS",
    "RETIRED",
    "AggregatorConfig",
    "DataConfig",
    "DecoderConfig",
    "EncoderConfig",
    "InrDomConfig",
    "LossConfig",
    "ParcoConfig",
    "TrainConfig",
    "apply_overrides",
    "broad",
    "cpu",
    "get_preset",
    "paper",
]
