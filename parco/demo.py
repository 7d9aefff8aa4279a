"""``parco demo`` (``make demo``): the quickest way to see the service work. It starts the service on the
bundled model, creates a session, streams a simulated held-out sequence of depth-camera clouds into it
at a few frames a second through ``parco.clients.ParcoClient``, and prints the live viewer's URL
(``/viewer?session=ID``), where the surface follows the band as the frames arrive.

The sequence comes from the project's own data generator (``parco.model.data.dataset.generate``, no
torch): one held-out episode of the ``broad`` scenes (a band anywhere in a robot cell, seen by a drawn
camera) from a seed the training and test sets never use, kept in ``--data`` so that the next demo
starts at once. It runs until Ctrl-C; ``--frames N`` stops after N frames, ``--loop`` replays the
sequence (with ever larger frame indices) instead of stopping at its end.
"""

from __future__ import annotations

import argparse
import itertools
import threading
import time
from pathlib import Path
from typing import Any

DEMO_SEED = 900
"""Seed of the demo's episode: the training set uses 100, the test suites 200 and 300 (Makefile)."""
DEMO_SCENE = "broad"


def demo_sequence(folder: Path, frames: int, seed: int = DEMO_SEED) -> list[Any]:
    """The depth camera's clouds (world meters) of a held-out episode of ``frames`` frames, generated
    into ``folder`` once (the generator resumes, so a second call with the same settings reads it)."""
    from parco.model.data.dataset import BandDataset, GenerateConfig, generate

    cfg = GenerateConfig(
        sequences=2,  # the generator holds out the last of at least two; only that one is observed
        val_sequences=1,
        frames=frames,
        seed=seed,
        surface_points=256,
        camera="held_out",
        workers=1,
        chunk=frames,
        scene=DEMO_SCENE,
    )
    folder = folder / f"{DEMO_SCENE}-seed{seed}-{frames}"
    generate(folder, cfg, progress=False)
    seq = BandDataset(folder).split("val")[0]
    return [seq.camera_points(f) for f in range(len(seq))]


def run(args: argparse.Namespace) -> None:
    from parco.clients import ParcoClient
    from parco.service.app import create_app
    from parco.service.server import BackgroundServer, uvicorn_options
    from parco.service.settings import Settings

    length = args.length if args.frames is None else min(args.length, args.frames)
    print(
        f"generating a held-out sequence of {length} frames (seed {args.seed}) in {args.data} ...", flush=True
    )
    clouds = demo_sequence(Path(args.data), length, args.seed)
    # gRPC on a free port: the demo runs beside a `make serve` on 8000 / 50051 if the ports differ
    settings = Settings(
        host=args.host, port=args.port, model_dir=args.model_dir, max_idle_ttl_s=3600, grpc_port=0
    )
    options = {**uvicorn_options(settings), "log_level": "warning"}
    app = create_app(settings)
    with BackgroundServer(app, **options) as server, ParcoClient(server.url) as client:
        client.wait_ready(timeout=120)
        session = client.create_session(idle_ttl_s=3600)
        print(f"viewer: {server.url}/viewer?session={session.id}", flush=True)
        print(f"API docs: {server.url}/docs  (Ctrl-C stops the demo)", flush=True)
        grpc_front = app.state.grpc
        if grpc_front is not None:
            print(f"gRPC: {settings.host}:{grpc_front.port} (the same session over parco.v1)", flush=True)
        order = itertools.cycle(range(len(clouds))) if args.loop else iter(range(len(clouds)))
        period = 1.0 / args.fps
        pushed = 0
        try:
            next_at = time.monotonic()
            for i in order:
                if args.frames is not None and pushed >= args.frames:
                    break
                ack = session.push(clouds[i], frame_idx=pushed)
                pushed += 1
                print(f"frame {ack.frame_idx}: {ack.points_inside} points in the domain", flush=True)
                next_at += period
                time.sleep(max(0.0, next_at - time.monotonic()))
            if args.frames is None:
                print("the sequence is done; the viewer keeps the last surface (Ctrl-C stops)", flush=True)
                threading.Event().wait()
        except KeyboardInterrupt:
            print("stopping", flush=True)


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``parco demo`` on a ``parco`` subparsers object."""
    from parco.service.engine.bundle import DEFAULT_MODEL_DIR

    p = subparsers.add_parser(
        "demo",
        help="serve the bundled model, stream a simulated sequence into a session, print the viewer URL",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("--host", default="127.0.0.1", help="interface to serve on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="TCP port (default 8000; 0: a free one)")
    p.add_argument("--fps", type=_positive, default=2.0, help="frames pushed per second (default 2)")
    p.add_argument("--frames", type=int, default=None, help="stop after this many frames (default: never)")
    p.add_argument("--loop", action="store_true", help="replay the sequence instead of stopping at its end")
    p.add_argument("--length", type=int, default=48, help="frames of the simulated sequence (default 48)")
    p.add_argument("--seed", type=int, default=DEMO_SEED, help=f"the episode's seed (default {DEMO_SEED})")
    p.add_argument("--data", default="runs/demo", help="where the sequence is generated (default runs/demo)")
    p.add_argument(
        "--model-dir", default=DEFAULT_MODEL_DIR, type=Path, help="model bundle (default: bundled)"
    )
    p.set_defaults(func=run)
    return p


__all__ = ["DEMO_SEED", "add_parser", "demo_sequence", "run"]
