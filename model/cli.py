"""``parco data``, ``parco train`` and ``parco average``: the command line of the data engine and of
training. Torch-free to import; each command imports what it runs when it runs."""

from __future__ import annotations

import argparse
import json
import os


def _at_least(low: int):
    """An argparse type: an integer >= ``low``, refused with a message naming the minimum."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be at least {low}, got {value}")
        return value

    return parse


def _data_generate(args: argparse.Namespace) -> None:
    from parco.model.data.dataset import GenerateConfig, generate

    cfg = GenerateConfig(
        sequences=args.sequences,
        frames=args.frames,
        seed=args.seed,
        surface_points=args.surface_points,
        camera=args.camera,
        workers=args.workers,
        scene=args.scene,
        val_sequences=args.val_sequences,
        store_points=args.store_points,
        chunk=args.chunk,
    )
    meta = generate(args.out, cfg, progress=not args.quiet)
    print(
        f"wrote {args.out}: {cfg.sequences} sequences x {cfg.frames} frames "
        f"in {meta['generation_seconds']:.1f} s"
    )


def _data_preview(args: argparse.Namespace) -> None:
    from parco.model.data.preview import write_preview

    write_preview(
        args.data,
        args.out,
        sequence=args.sequence,
        frames=args.frames,
        seed=args.seed,
        episodes=args.episodes,
    )
    print(f"wrote {args.out}")


def _data_recording(args: argparse.Namespace) -> None:
    from parco.core.recording import write_recording
    from parco.model.data.dataset import BandDataset

    seq = BandDataset(args.data).sequences[args.sequence]
    if not seq.has_camera:
        raise ValueError(
            f"{seq.directory} has no camera observations; generate with --camera all, or pick "
            "the held-out sequence (--sequence -1)"
        )
    idx = list(range(len(seq)))[args.start : args.stop]
    write_recording(args.out, [seq.camera_points(f) for f in idx], frame_idx=idx)
    print(f"wrote {args.out}: {len(idx)} depth-camera frames of {seq.directory}")


def _data_stats(args: argparse.Namespace) -> None:
    from parco.model.data.stats import dataset_stats

    stats = dataset_stats(args.data, resolution=args.resolution, every=args.every, workers=args.workers)
    text = json.dumps(stats, indent=2)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    print(text)


def _data_band_size(args: argparse.Namespace) -> None:
    from parco.model.data.stats import mean_band_size

    split = None if args.split == "all" else args.split
    out = {"data": args.data, "split": args.split, "band_size_m": round(mean_band_size(args.data, split), 5)}
    if args.observed:
        from parco.model.data.stats import observed_size_reference

        if split is None:
            raise SystemExit("--observed measures one split's windows: --split train or val")
        out["observed_size_model_units"] = round(observed_size_reference(args.data, split), 4)
    print(json.dumps(out))


def _train(args: argparse.Namespace) -> None:
    from parco.model.config import apply_overrides, get_preset
    from parco.model.train import train

    cfg = get_preset(args.preset, args.method)
    overrides = list(args.set or [])
    if args.device:
        overrides.append(f"train.device={args.device}")
    if args.steps:
        overrides.append(f"train.steps={args.steps}")
    if args.seed is not None:
        overrides.append(f"train.seed={args.seed}")
    cfg = apply_overrides(cfg, overrides)
    out = args.out or f"runs/{cfg.method}"
    metrics = train(
        cfg,
        args.data,
        out,
        resume=args.resume,
        max_minutes=args.max_minutes,
        progress=not args.quiet,
        init=args.init,
    )
    if os.environ.get("RANK", "0") == "0":  # under torchrun, rank 0 reports for the job
        print(json.dumps({"out": out, **metrics}, indent=2))


def _average(args: argparse.Namespace) -> None:
    from parco.model.checkpoint import average_checkpoints

    out = average_checkpoints(args.checkpoints, args.out)
    print(f"wrote {out}: the mean of {len(args.checkpoints)} checkpoints' weights")


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``parco data`` and ``parco train`` on a ``parco`` subparsers object."""
    data = sub.add_parser("data", help="generate, inspect and preview the simulated rubber-band data")
    dsub = data.add_subparsers(dest="data_command", required=True)
    g = dsub.add_parser("generate", help="simulate sequences and write a dataset folder")
    g.add_argument("--out", default="data/default", help="output folder (default: data/default)")
    g.add_argument(
        "--sequences",
        type=_at_least(2),
        default=5,
        help="number of sequences, at least 2 (default 5); the last --val-sequences are held out",
    )
    g.add_argument(
        "--val-sequences",
        type=_at_least(1),
        default=1,
        help="sequences held out for validation, at least 1 and fewer than --sequences (default 1)",
    )
    g.add_argument(
        "--scene",
        choices=["fixed", "broad", "shifted"],
        default="fixed",
        help="per-episode scene ranges: fixed (default band, fixed camera), broad (training "
        "distribution: sizes, poses, cameras, strays), shifted (outside it)",
    )
    g.add_argument(
        "--store-points", type=int, default=0, help="keep at most this many camera points per frame (0: all)"
    )
    g.add_argument("--chunk", type=int, default=50, help="frames per work item")
    g.add_argument("--frames", type=int, default=2000, help="frames per sequence")
    g.add_argument("--seed", type=int, default=0, help="master seed")
    g.add_argument("--surface-points", type=int, default=8192, help="complete-cloud samples per frame")
    g.add_argument(
        "--camera",
        choices=["held_out", "all", "none"],
        default="held_out",
        help="sequences that get depth-camera observations",
    )
    g.add_argument("--workers", type=int, default=2, help="worker processes")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    g.set_defaults(func=_data_generate)

    v = dsub.add_parser("preview", help="write a PNG of a few frames: complete cloud and observations")
    v.add_argument("--data", default="data/default", help="dataset folder")
    v.add_argument("--out", default="data/default/preview.png", help="PNG to write")
    v.add_argument("--sequence", type=int, default=-1, help="sequence index (default: the held-out one)")
    v.add_argument("--frames", type=int, nargs="+", default=None, help="frame indices (default: 4 spread)")
    v.add_argument("--seed", type=int, default=0, help="seed of the masking augmentation")
    v.add_argument(
        "--episodes", type=int, default=0, help="instead: the middle frame of this many episodes (v2 breadth)"
    )
    v.set_defaults(func=_data_preview)

    r = dsub.add_parser(
        "recording", help="write a sequence's depth-camera frames as a recording .npz (parco-client stream)"
    )
    r.add_argument("--data", default="data/default", help="dataset folder")
    r.add_argument("--sequence", type=int, default=-1, help="sequence index (default: the held-out one)")
    r.add_argument("--start", type=int, default=0, help="first frame")
    r.add_argument("--stop", type=int, default=None, help="stop before this frame")
    r.add_argument("--out", required=True, help="the .npz to write")
    r.set_defaults(func=_data_recording)

    s = dsub.add_parser("stats", help="statistics of a dataset (deformation, genus, visibility)")
    s.add_argument("--data", default="data/default", help="dataset folder")
    s.add_argument("--resolution", type=int, default=128, help="meshing resolution of the genus check")
    s.add_argument("--every", type=int, default=20, help="mesh / observe every n-th frame")
    s.add_argument("--workers", type=int, default=2, help="worker processes")
    s.add_argument("--out", default=None, help="also write the JSON here")
    s.set_defaults(func=_data_stats)
    b = dsub.add_parser(
        "band-size",
        help="the mean size (m) of a dataset's bands: a bundle's band_size_m (parco export --band-size-from)",
    )
    b.add_argument("--data", required=True, help="dataset folder")
    b.add_argument("--split", default="val", help="train, val or all (default: val)")
    b.add_argument(
        "--observed",
        action="store_true",
        help="also the median size (model units) of its windows' newest camera clouds: a scale_reference",
    )
    b.set_defaults(func=_data_band_size)

    t = sub.add_parser(
        "train",
        help="train ParCo-SDF, its no-temporal ablation or the INR-DOM baseline",
        description="Train ParCo-SDF, its no-temporal ablation or the INR-DOM baseline.",
        epilog="distributed (DDP: gloo on CPU, nccl on CUDA, one GPU per process): "
        "torchrun --standalone --nproc_per_node=N -m parco.cli train ARGS. The config's train.batch is "
        "the effective batch, split evenly over the N processes; rank 0 logs, validates and writes "
        "OUT, in the same format as one process.",
    )
    t.add_argument("--preset", choices=["cpu", "broad", "paper"], default="cpu", help="named config preset")
    t.add_argument("--method", choices=["parco", "parco_no_temporal", "inr_dom"], default="parco")
    t.add_argument("--data", default="data/default", help="dataset folder")
    t.add_argument("--out", default=None, help="run folder (default: runs/METHOD)")
    t.add_argument("--device", default=None, help="torch device, e.g. cpu or cuda (default: the preset's)")
    t.add_argument("--steps", type=int, default=None, help="total steps (default: the preset's)")
    t.add_argument("--seed", type=int, default=None, help="seed (default: the preset's)")
    t.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="config override, e.g. --set data.window=6 (repeatable; unknown keys are errors)",
    )
    t.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    t.add_argument(
        "--init",
        default=None,
        metavar="CKPT",
        help="fine-tune: start a fresh run from this checkpoint's weights (same network sizes; new "
        "optimiser, the config's schedule from step 0); with --resume, OUT/last.pt wins once it exists",
    )
    t.add_argument("--max-minutes", type=float, default=None, help="stop (validate, checkpoint) after this")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=_train)

    a = sub.add_parser(
        "average",
        help="average the weights of runs of one network (e.g. two fine-tunes from one start)",
        description="Write a release checkpoint whose weights are the mean of the given checkpoints' "
        "(the same network in the same model frame; the config and step are the last one's, the sources "
        "are recorded).",
    )
    a.add_argument("checkpoints", nargs="+", metavar="CKPT", help="two or more checkpoints")
    a.add_argument("--out", required=True, help="the averaged checkpoint to write")
    a.set_defaults(func=_average)
