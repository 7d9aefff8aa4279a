"""``parco bench`` part (e): one stream of frames pushed over HTTP and over gRPC, side by side.

A fresh ``parco serve`` (one process, HTTP and gRPC on free loopback ports, the model under test) takes
the same sequence of depth-camera clouds three ways, each in lockstep (the next frame is sent when the
previous one is acknowledged), as a robot streaming one camera would:

- ``http``: ``POST /v1/sessions/{id}/frames`` with an .npy body (``ParcoClient``);
- ``grpc_unary``: one ``PushFrame`` call per frame (``ParcoGrpcClient``);
- ``grpc_stream``: every frame on one bidirectional ``StreamFrames`` call.

The transports take turns within each round (the order rotates), so a noisy machine slows them alike;
each reports per-frame latency (p50 / p95, milliseconds) and frames per second over its frames, and the
ratios are HTTP over each gRPC form. Every push encodes its frame, so the figures include the encoder:
the differences are the transports'.
"""

from __future__ import annotations

import contextlib
import time
from typing import Any

import numpy as np

TRANSPORTS = ("http", "grpc_unary", "grpc_stream")


def _push_all(kind: str, http: Any, grpc_client: Any, clouds: list[np.ndarray]) -> list[float]:
    """Seconds per push of ``clouds`` into a new session over ``kind`` (the session is deleted)."""
    client = http if kind == "http" else grpc_client
    with client.create_session() as session:
        channel = session.stream() if kind == "grpc_stream" else contextlib.nullcontext(session)
        with channel as c:
            out = []
            for f, cloud in enumerate(clouds):
                t0 = time.perf_counter()
                c.push(cloud, frame_idx=f)
                out.append(time.perf_counter() - t0)
    return out


def bench_transport(model_dir: str | None = None, frames: int = 48, rounds: int = 3) -> dict[str, Any]:
    """Per-frame push latency and frames/s over HTTP, gRPC unary and a gRPC stream (see the module)."""
    from parco.bench.loadtest import _free_port, band_clouds, start_server
    from parco.clients import ParcoClient, ParcoGrpcClient

    clouds = band_clouds(frames=max(2, frames // 2))
    clouds = (clouds * (frames // len(clouds) + 1))[:frames]
    grpc_port = _free_port()
    env = {"PARCO_GRPC": "true", "PARCO_GRPC_PORT": str(grpc_port)}
    if model_dir:
        env["PARCO_MODEL_DIR"] = str(model_dir)
    proc, url = start_server(env)
    seconds: dict[str, list[float]] = {k: [] for k in TRANSPORTS}
    try:
        with ParcoClient(url) as http, ParcoGrpcClient(f"127.0.0.1:{grpc_port}") as g:
            g.wait_ready(timeout=60)
            for kind in TRANSPORTS:  # warm-up: connections, the encoder's first calls
                _push_all(kind, http, g, clouds[:4])
            for r in range(rounds):
                for k in range(len(TRANSPORTS)):
                    kind = TRANSPORTS[(r + k) % len(TRANSPORTS)]
                    seconds[kind] += _push_all(kind, http, g, clouds)
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    out: dict[str, Any] = {
        "frames": frames,
        "rounds": rounds,
        "points": int(np.median([len(c) for c in clouds])),
    }
    for kind, xs in seconds.items():
        a = np.asarray(xs) * 1e3
        out[kind] = {
            "pushes": len(xs),
            "p50_ms": float(np.percentile(a, 50)),
            "p95_ms": float(np.percentile(a, 95)),
            "frames_per_s": float(len(xs) / np.sum(xs)),
        }
    for kind in ("grpc_unary", "grpc_stream"):
        out[f"http_over_{kind}_p50"] = out["http"]["p50_ms"] / out[kind]["p50_ms"]
    return out


def format_transport(t: dict[str, Any]) -> list[str]:
    """Part (e) of ``parco bench``'s table."""
    lines = [
        f"(e) transport: {t['frames']} frames x {t['rounds']} rounds per transport, lockstep, "
        f"~{t['points']} points per frame",
        "                        p50 ms    p95 ms   frames/s",
    ]
    for kind in TRANSPORTS:
        r = t[kind]
        lines.append(f"    {kind:16s}  {r['p50_ms']:8.2f}  {r['p95_ms']:8.2f}  {r['frames_per_s']:9.1f}")
    lines.append(
        f"    http / grpc p50: unary {t['http_over_grpc_unary_p50']:.2f}x, "
        f"stream {t['http_over_grpc_stream_p50']:.2f}x"
    )
    return lines


def main(argv: list[str] | None = None) -> None:
    """``python -m parco.bench.transport [--frames N] [--rounds R] [--out FILE]``: part (e) alone."""
    import argparse
    import json
    from pathlib import Path

    p = argparse.ArgumentParser(prog="python -m parco.bench.transport", description=__doc__.splitlines()[0])
    p.add_argument("--model", default=None, help="bundle folder (default: the bundled model)")
    p.add_argument("--frames", type=int, default=48, help="frames per transport per round")
    p.add_argument("--rounds", type=int, default=3, help="rounds (each transport once per round)")
    p.add_argument("--out", default="bench/transport.json", help="JSON results file")
    args = p.parse_args(argv)
    t = bench_transport(args.model, args.frames, args.rounds)
    Path(args.out).write_text(json.dumps(t, indent=2) + "\n")
    print("\n".join(format_transport(t)))
    print(f"wrote {args.out}")


__all__ = ["TRANSPORTS", "bench_transport", "format_transport", "main"]


if __name__ == "__main__":
    main()
