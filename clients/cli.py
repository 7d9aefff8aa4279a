"""``parco-client``: replay a recorded sequence into a session and save its meshes; show the model.

Recordings (an ``.npz`` of clouds) are described in ``parco.core.recording``; ``parco data recording``
makes one from a dataset folder. ``stream --grpc`` replays it over gRPC instead of HTTP: one
bidirectional ``StreamFrames`` call carries every frame and mesh request (``--grpc-target``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from parco.clients.client import ParcoClient
from parco.clients.exceptions import ParcoError
from parco.core.recording import read_poses, read_recording


def parse_pose(text: str) -> np.ndarray:
    """``--sensor-pose``: 16 comma-separated numbers, a row-major 4x4."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"--sensor-pose must be 16 comma-separated numbers, got {text!r}") from None
    if len(values) != 16:
        raise ValueError(f"--sensor-pose must be 16 comma-separated numbers, got {len(values)}")
    return np.reshape(values, (4, 4))


def stream(args: argparse.Namespace) -> dict:
    from tqdm import tqdm

    idx, clouds, center, n = read_recording(args.file, args.start, args.stop)
    if n == 0:
        raise ValueError(f"{args.file}: no frames to replay")
    poses = read_poses(args.file, args.start, args.stop)
    if args.sensor_pose is not None:
        poses = parse_pose(args.sensor_pose)
    default_pose = poses if poses is not None and poses.ndim == 2 else None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    records = []
    with connect(args) as client:
        client.wait_ready(timeout=args.timeout)
        with (
            client.create_session(window=args.window, center=center, sensor_pose=default_pose) as session,
            session.stream() if args.grpc else contextlib.nullcontext(session) as channel,
            tqdm(total=n, unit="frame", desc="stream", disable=args.quiet) as bar,
        ):
            for k, (f, cloud) in enumerate(zip(idx, clouds, strict=True)):
                t0 = time.perf_counter()
                pose = poses[k] if poses is not None and poses.ndim == 3 else None
                ack = channel.push(cloud, frame_idx=f, sensor_pose=pose)
                rec = {
                    "frame_idx": f,
                    "points": len(cloud),
                    "push_s": time.perf_counter() - t0,
                    "frames_held": ack.frames_held,
                }
                if k % args.every == args.every - 1 or k == n - 1:
                    t0 = time.perf_counter()
                    data, info = channel.mesh_with_info(
                        args.format, args.resolution, views=args.views, blend=args.blend
                    )
                    rec["mesh_s"] = time.perf_counter() - t0
                    name = out / f"mesh_{f:06d}.{args.format}"
                    name.write_bytes(data)
                    rec.update(
                        file=name.name,
                        bytes=len(data),
                        genus=info.genus,
                        components=info.components,
                        watertight=info.watertight,
                        empty=info.empty,
                        faces=info.n_faces,
                        residual_median_mm=info.residual_median_mm,
                        residual_p90_mm=info.residual_p90_mm,
                        fits=info.fits,
                        center=info.center,
                        views=info.views,
                        blend=info.blend,
                    )
                    bar.set_postfix(
                        push_ms=f"{rec['push_s'] * 1e3:.0f}",
                        mesh_ms=f"{rec['mesh_s'] * 1e3:.0f}",
                        genus=info.genus,
                        residual_mm=info.residual_median_mm,
                    )
                records.append(rec)
                bar.update(1)
    push = np.array([r["push_s"] for r in records])
    mesh = np.array([r["mesh_s"] for r in records if "mesh_s" in r])
    summary = {
        "frames": len(records),
        "meshes": len(mesh),
        "unfit_meshes": sum(1 for r in records if r.get("fits") is False),
        "out": str(out),
        "push_ms": {"median": float(np.median(push) * 1e3), "p90": float(np.percentile(push, 90) * 1e3)},
        "mesh_ms": {"median": float(np.median(mesh) * 1e3), "p90": float(np.percentile(mesh, 90) * 1e3)},
        "resolution": args.resolution,
        "format": args.format,
        "transport": "grpc" if args.grpc else "http",
        "records": records,
    }
    (out / "stream.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def connect(args: argparse.Namespace) -> Any:
    """The client the flags ask for: gRPC (``--grpc``, at ``--grpc-target``) or HTTP (``--url``)."""
    if getattr(args, "grpc", False):
        from parco.clients.grpc_client import ParcoGrpcClient

        return ParcoGrpcClient(args.grpc_target, timeout=args.timeout, api_key=args.api_key)
    return ParcoClient(args.url, timeout=args.timeout, api_key=args.api_key)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="parco-client", description="Client of the ParCo-SDF inference service.")
    p.add_argument("--url", default=None, help="service URL (default: $PARCO_URL or http://127.0.0.1:8000)")
    p.add_argument(
        "--grpc-target",
        default=None,
        help="gRPC host:port for --grpc (default: $PARCO_GRPC_TARGET or 127.0.0.1:50051)",
    )
    p.add_argument("--api-key", default=None, help="API key (default: $PARCO_API_KEY)")
    p.add_argument("--timeout", type=float, default=120.0, help="seconds per request")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser(
        "stream",
        help="replay a recorded sequence into a session and save meshes",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    s.add_argument(
        "file", help="recording: an .npz of frame arrays (`parco data recording` makes one from a dataset)"
    )
    s.add_argument("--out", required=True, help="folder for the meshes and stream.json (timings, topology)")
    s.add_argument("--format", choices=["glb", "ply", "obj"], default="glb", help="mesh format (default glb)")
    s.add_argument("--resolution", type=int, default=128, help="mesh resolution (default 128)")
    s.add_argument(
        "--every", type=int, default=1, help="save a mesh every n-th frame (and the last; default 1)"
    )
    s.add_argument(
        "--views",
        type=int,
        default=None,
        help="test-time views per mesh, 1 up to the server's (fewer: faster; default: the server's)",
    )
    s.add_argument(
        "--blend", type=int, default=None, help="most views averaged per mesh (default: the server's)"
    )
    s.add_argument("--window", type=int, default=None, help="session window (default: the model's T)")
    s.add_argument(
        "--sensor-pose",
        default=None,
        help="world-from-sensor transform of every cloud: 16 comma-separated numbers, row-major 4x4 "
        "(default: the recording's sensor_pose array, else world coordinates)",
    )
    s.add_argument("--start", type=int, default=0, help="first frame to replay")
    s.add_argument("--stop", type=int, default=None, help="stop before this frame")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument(
        "--grpc", action="store_true", help="stream over gRPC (one StreamFrames call) instead of HTTP"
    )
    m = sub.add_parser("model", help="print the loaded model and the service's limits")
    m.set_defaults(command="model")
    return p


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "stream":
            if args.every < 1:
                raise ValueError("--every must be >= 1")
            summary = stream(args)
            print(json.dumps({k: v for k, v in summary.items() if k != "records"}, indent=2))
        else:
            with ParcoClient(args.url, timeout=args.timeout, api_key=args.api_key) as client:
                print(json.dumps(client.model(), indent=2))
    except (ParcoError, ValueError, FileNotFoundError) as e:
        sys.exit(f"parco-client: {e}")


if __name__ == "__main__":
    main(sys.argv[1:])


__all__ = ["build_parser", "connect", "main", "parse_pose", "stream"]
