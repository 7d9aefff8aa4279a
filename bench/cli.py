"""``parco evaluate``: TSR, Chamfer and F-score of torch checkpoints (``parco.model.evaluate``) or
through the served path (``parco.bench.served_eval``: the service's engine in-process, or a live
service over HTTP). Torch-free to import."""

from __future__ import annotations

import argparse
import json


def _window(text: str) -> tuple[int, int]:
    seq, _, frame = text.partition(":")
    try:
        return int(seq), int(frame)
    except ValueError:
        raise SystemExit(f"--windows takes SEQUENCE:FRAME pairs (e.g. 9:3), got {text!r}") from None


def _evaluate(args: argparse.Namespace) -> None:
    if args.bundle or args.url:
        from parco.bench.served_eval import EngineBackend, HttpBackend, ServedEvalConfig, evaluate_served

        backend = (
            EngineBackend(
                args.bundle,
                args.refine_steps,
                args.refine_guard,
                args.refine_fallback,
                args.refine_open_ratio,
                args.views,
                args.blend,
                args.refine_reference_points,
                args.refine_window_below,
                args.choose_on_fit,
                args.rescale_outside,
                args.refine_scale,
                args.companion,
                args.companion_views,
                args.blend_resolution,
            )
            if args.bundle
            else HttpBackend(args.url, views=args.views, blend=args.blend)
        )
        kinds = tuple(args.observations or ("camera", "masking"))
        cfg = ServedEvalConfig(
            resolution=args.resolution,
            stride=args.stride or 4,
            observations=kinds,
            split=args.split,
            max_windows=args.max_windows,
            windows=tuple(_window(w) for w in args.windows or ()),
            plots=args.plots,
        )
        summary = evaluate_served(backend, args.data, args.out, cfg, progress=not args.quiet)
        print(json.dumps(summary, indent=2))
        return
    from parco.model.evaluate import EvalConfig, evaluate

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


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``parco evaluate`` on a ``parco`` subparsers object."""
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
    e.add_argument(
        "--windows",
        nargs="+",
        default=None,
        metavar="SEQ:FRAME",
        help="served path: score only these windows (sequence index : newest frame), e.g. 9:3 14:11",
    )
    e.add_argument("--plots", type=int, default=0, help="served path: pictures of this many windows per kind")
    e.add_argument(
        "--refine-steps",
        type=int,
        default=None,
        help="--bundle: test-time refinement steps (default: the engine's)",
    )
    e.add_argument(
        "--refine-guard",
        type=int,
        default=None,
        metavar="R",
        help="--bundle: resolution of the refinement's topology guard, 0 for none (default: the engine's)",
    )
    e.add_argument(
        "--refine-fallback",
        type=int,
        nargs="*",
        default=None,
        metavar="STEPS",
        help="--bundle: shorter refinements the guard tries before reverting, e.g. 20 10; none: revert "
        "at once (default: the engine's)",
    )
    e.add_argument(
        "--refine-open-ratio",
        type=float,
        default=None,
        metavar="RATIO",
        help="--bundle: the guard keeps a refinement that opens a genus-0 surface's hole when its median "
        "residual is at most RATIO of the feed-forward one; 0: never (default: the engine's)",
    )
    e.add_argument(
        "--refine-reference-points",
        type=int,
        default=None,
        metavar="N",
        help="--bundle: points over the domain whose feed-forward values each refinement step keeps "
        "(default: the engine's)",
    )
    e.add_argument(
        "--refine-window-below",
        type=int,
        default=None,
        metavar="N",
        help="--bundle: when the newest frame has fewer than N points in the domain, the refinement also "
        "fits the window's older frames' points; 0: never (default: the engine's)",
    )
    e.add_argument(
        "--refine-scale",
        type=float,
        default=None,
        metavar="LR",
        help="--bundle: the refinement also moves the surface's scale about the window's anchor, at this "
        "Adam step size on log s; 0: the biases alone (default: the engine's)",
    )
    e.add_argument(
        "--companion",
        default=None,
        metavar="BUNDLE",
        help="--bundle: average the served surface with this second bundle's where their topologies agree "
        "(EngineConfig.companion; default: none)",
    )
    e.add_argument(
        "--blend-resolution",
        type=int,
        default=0,
        metavar="R",
        help="--bundle: a blend must keep the chosen view's topology at this grid (EngineConfig."
        "blend_resolution; 0: the guard's)",
    )
    e.add_argument(
        "--companion-views",
        type=int,
        default=0,
        metavar="K",
        help="--companion: share the test-time views instead, the companion serving the last K of them and "
        "the choice and blend running over all (EngineConfig.companion_views; 0: average the whole fields)",
    )
    e.add_argument(
        "--rescale-outside",
        type=float,
        nargs=2,
        default=None,
        metavar=("LOW", "HIGH"),
        help="--bundle: serve a window again scaled into the trained bands' sizes when its surface's size "
        "over the bundle's band_size_m is below LOW or above HIGH; 0 0: never (default: the engine's)",
    )
    e.add_argument(
        "--choose-on-fit",
        action="store_true",
        help="--bundle: where a sparse newest frame's refinement fitted the window's points, rank the "
        "views by their residual at those points (default: at the newest frame's)",
    )
    e.add_argument(
        "--views",
        type=int,
        default=None,
        metavar="N",
        help="test-time views per window (the engine serves the one that fits the newest frame best; "
        "--bundle: the engine's setting, --url: asked of each request, at most the service's; default: "
        "theirs)",
    )
    e.add_argument(
        "--blend",
        type=int,
        default=None,
        metavar="N",
        help="test-time views averaged into the served surface (--bundle: the engine's setting, --url: "
        "asked of each request; default: theirs)",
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
