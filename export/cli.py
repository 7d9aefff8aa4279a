"""``parco export``: the command line of the ONNX export. Torch-free to import (the export itself
is imported when the command runs), so ``parco`` works on the runtime install."""

from __future__ import annotations

import argparse
import json
import time

from parco.core.manifest import DEFAULT_OPSET


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``parco export`` on a ``parco`` subparsers object."""
    p = subparsers.add_parser(
        "export",
        help="write a checkpoint's ONNX bundle (five graphs and manifest.json)",
        description="Export a training checkpoint to the ONNX bundle the service loads.",
    )
    p.add_argument("--checkpoint", required=True, help="checkpoint file written by training (.pt)")
    p.add_argument("--out", required=True, help="output folder (e.g. service/bundled)")
    p.add_argument(
        "--opset", type=int, default=DEFAULT_OPSET, help=f"ONNX opset, >= 17 (default {DEFAULT_OPSET})"
    )
    p.add_argument(
        "--no-check", action="store_true", help="skip onnx.checker and the onnxruntime-vs-torch parity check"
    )
    p.add_argument(
        "--evaluation",
        help="a `parco evaluate` summary.json that scored this checkpoint; recorded in the manifest",
    )
    p.add_argument(
        "--served-evaluation",
        nargs="+",
        default=[],
        metavar="SUMMARY",
        help="`parco evaluate --bundle/--url` summaries of a bundle of this checkpoint; recorded too",
    )
    p.add_argument(
        "--band-size-from",
        metavar="DATA",
        help="a dataset of the training distribution: its bands' mean size is recorded as band_size_m, "
        "what the service's test-time rescaling compares served surfaces with (default: not recorded)",
    )
    p.set_defaults(func=main)
    return p


def main(args: argparse.Namespace) -> None:
    from parco.export.onnx_export import ExportError, export_checkpoint

    t0 = time.perf_counter()
    try:
        m = export_checkpoint(
            args.checkpoint,
            args.out,
            opset=args.opset,
            check=not args.no_check,
            evaluation=args.evaluation,
            served=args.served_evaluation,
            band_size_from=args.band_size_from,
        )
    except ExportError as e:
        raise SystemExit(f"parco export: error: {e}") from e
    size = sum(e.bytes for e in m.files.values())
    print(
        f"wrote {args.out}: {len(m.files)} graphs, {size / 1e6:.1f} MB, method={m.method}, T={m.window}, "
        f"N={m.points_per_frame}, opset {m.opset}, in {time.perf_counter() - t0:.1f} s"
    )
    if m.export_check:
        print(
            "onnxruntime vs torch (max abs): "
            + json.dumps({k: v for k, v in m.export_check.items() if k != "n_queries"})
        )
