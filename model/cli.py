"""The ``parco`` command line. Subcommands import their heavy modules lazily, so ``parco serve``
runs on the torch-free runtime install."""

from __future__ import annotations

import argparse
import json
import sys


def _data_generate(args: argparse.Namespace) -> None:
    from model.data.dataset import GenerateConfig, generate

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
    from model.data.preview import write_preview

    write_preview(
        args.data,
        args.out,
        sequence=args.sequence,
        frames=args.frames,
        seed=args.seed,
        episodes=args.episodes,
    )
    print(f"wrote {args.out}")


def _data_stats(args: argparse.Namespace) -> None:
    from model.data.stats import dataset_stats

    stats = dataset_stats(args.data, resolution=args.resolution, every=args.every, workers=args.workers)
    text = json.dumps(stats, indent=2)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    print(text)


def _train(args: argparse.Namespace) -> None:
    from model.config import apply_overrides, get_preset
    from model.train import train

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
        cfg, args.data, out, resume=args.resume, max_minutes=args.max_minutes, progress=not args.quiet
    )
    print(json.dumps({"out": out, **metrics}, indent=2))


def _evaluate(args: argparse.Namespace) -> None:
    if args.bundle or args.url:
        from model.served_eval import EngineBackend, HttpBackend, ServedEvalConfig, evaluate_served

        backend = EngineBackend(args.bundle, args.refine_steps) if args.bundle else HttpBackend(args.url)
        kinds = tuple(args.observations or ("camera", "masking"))
        cfg = ServedEvalConfig(
            resolution=args.resolution,
            stride=args.stride or 4,
            observations=kinds,
            split=args.split,
            max_windows=args.max_windows,
            plots=args.plots,
        )
        summary = evaluate_served(backend, args.data, args.out, cfg, progress=not args.quiet)
        print(json.dumps(summary, indent=2))
        return
    from model.evaluate import EvalConfig, evaluate

    cfg = EvalConfig(
        resolution=args.resolution,
        stride=args.stride or 20,
        observations=tuple(args.observations or ("masking", "camera")),
    )
    summary = evaluate(
        args.checkpoint,
        args.data,
        args.out,
        cfg,
        device=args.device,
        charts=not args.no_charts,
        progress=not args.quiet,
    )
    print(json.dumps(summary, indent=2))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="parco", description="ParCo-SDF: data, training, export and serving.")
    sub = p.add_subparsers(dest="command", required=True)

    data = sub.add_parser("data", help="generate, inspect and preview the simulated rubber-band data")
    dsub = data.add_subparsers(dest="data_command", required=True)
    g = dsub.add_parser("generate", help="simulate sequences and write a dataset folder")
    g.add_argument("--out", default="data/default", help="output folder (default: data/default)")
    g.add_argument(
        "--sequences",
        type=int,
        default=5,
        help="number of sequences (at least 2); the last --val-sequences are held out",
    )
    g.add_argument(
        "--val-sequences", type=int, default=1, help="sequences held out for validation (default 1)"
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

    s = dsub.add_parser("stats", help="statistics of a dataset (deformation, genus, visibility)")
    s.add_argument("--data", default="data/default", help="dataset folder")
    s.add_argument("--resolution", type=int, default=128, help="meshing resolution of the genus check")
    s.add_argument("--every", type=int, default=20, help="mesh / observe every n-th frame")
    s.add_argument("--workers", type=int, default=2, help="worker processes")
    s.add_argument("--out", default=None, help="also write the JSON here")
    s.set_defaults(func=_data_stats)

    t = sub.add_parser("train", help="train ParCo-SDF, its no-temporal ablation or the INR-DOM baseline")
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
    t.add_argument("--max-minutes", type=float, default=None, help="stop (validate, checkpoint) after this")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=_train)

    e = sub.add_parser(
        "evaluate",
        help="TSR, Chamfer and F-score on held-out data: of torch checkpoints, or through the served path",
    )
    what = e.add_mutually_exclusive_group(required=True)
    what.add_argument("--checkpoint", nargs="+", help="one or more torch checkpoints (.pt)")
    what.add_argument("--bundle", help="an exported bundle folder, run in the service's engine in-process")
    what.add_argument("--url", help="a running service (e.g. http://127.0.0.1:8000), through the client")
    e.add_argument("--data", default="data/default", help="dataset folder")
    e.add_argument("--out", default="runs/eval", help="output folder")
    e.add_argument("--resolution", type=int, default=128, help="marching-cubes resolution")
    e.add_argument(
        "--stride", type=int, default=None, help="every n-th window (default 20 checkpoints, 4 served)"
    )
    e.add_argument("--split", default="val", help="served path: the dataset split scored (default val)")
    e.add_argument(
        "--max-windows", type=int, default=0, help="served path: at most this many windows per kind"
    )
    e.add_argument("--plots", type=int, default=0, help="served path: pictures of this many windows per kind")
    e.add_argument(
        "--refine-steps",
        type=int,
        default=None,
        help="--bundle: test-time refinement steps (default: the engine's)",
    )
    e.add_argument(
        "--observations",
        nargs="+",
        choices=["masking", "camera"],
        default=None,
        help="observation kinds (default: masking camera)",
    )
    e.add_argument("--device", default="cpu", help="torch device")
    e.add_argument("--no-charts", action="store_true", help="skip the chart and the coloured meshes")
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    e.set_defaults(func=_evaluate)

    # Registered by their own packages; each imports its heavy modules only when run.
    from bench.run import add_parser as add_bench
    from export.cli import add_parser as add_export

    add_export(sub)
    add_bench(sub)
    from service.cli import add_parser as add_serve

    add_serve(sub)
    return p


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (ValueError, FileNotFoundError) as e:  # bad input: a one-line message, not a traceback
        raise SystemExit(f"parco {args.command}: error: {e}") from e


if __name__ == "__main__":
    main(sys.argv[1:])
