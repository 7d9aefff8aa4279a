"""``make loadtest``: many sessions streaming at a fixed rate into one service, on loopback.

Each of ``--sessions`` threads creates a session and pushes a simulated depth-camera cloud every
``1 / --fps`` seconds for ``--duration`` seconds (at most ``--max-requests`` requests in all), asking
for a GLB mesh every ``--mesh-every`` frames. Requests go out raw (no retries), so every status the
service answers is counted. The report: p50 / p95 / p99 latency of pushes and meshes, how many
requests fell behind schedule, errors by status, and the server's resident memory (RSS) at the start
and the end (when this command started the server, or was given its ``--pid``).

With ``--attackers N`` the same load runs twice in one process: once alone, then again while N hostile
clients hammer the server with the issue-11 payloads (1-byte-per-second uploads, a lying
Content-Length, JSON nested 100,000 deep, a 904 KB .npz of 150 members inflating to 900 MB, a
Content-Length with chunked encoding); the report gives the honest clients' p95 in both phases and
their ratio, measured side by side.

    python -m parco.bench.loadtest --sessions 16 --fps 10 --duration 60 --out bench/loadtest.json

Without ``--url`` it starts ``parco serve`` on a free loopback port with the bundled model and stops
it afterwards. It only ever talks to 127.0.0.1 / localhost.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import httpx
import numpy as np
from prometheus_client.parser import text_string_to_metric_families

from parco.clients.client import npy_bytes


@dataclass
class LoadConfig:
    """One load test."""

    sessions: int = 16
    """Concurrent sessions (one thread each)."""
    fps: float = 10.0
    """Frames per second each session pushes."""
    duration_s: float = 60.0
    """How long the sessions stream, seconds."""
    mesh_every: int = 10
    """A GLB mesh request after every this many frames (0: never)."""
    resolution: int = 64
    """Meshing resolution of those requests."""
    max_requests: int = 20_000
    """Hard cap on requests in all (the test stops early when reached)."""
    timeout_s: float = 30.0
    """Per-request timeout, seconds."""


@dataclass
class Tally:
    """What the threads record, under one lock."""

    latency: dict[str, list[float]] = field(default_factory=lambda: {"push": [], "mesh": []})
    status: Counter = field(default_factory=Counter)
    late: int = 0
    requests: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, kind: str, seconds: float, status: int | str) -> None:
        with self.lock:
            self.requests += 1
            self.status[f"{kind} {status}"] += 1
            if status == 200:
                self.latency[kind].append(seconds)


def band_clouds(frames: int = 24, seed: int = 7) -> list[np.ndarray]:
    """Depth-camera clouds of a short simulated sequence (world meters), from the data engine."""
    from parco.model.data.dataset import BandDataset, GenerateConfig, generate

    with tempfile.TemporaryDirectory() as tmp:
        generate(
            tmp,
            GenerateConfig(sequences=2, frames=frames, seed=seed, surface_points=256, workers=1),
            progress=False,
        )
        seq = BandDataset(tmp).split("val")[0]
        return [seq.camera_points(f).astype(np.float32) for f in range(len(seq))]


def rss_mb(pid: int | None) -> float | None:
    """Resident memory of a process, MB (Linux /proc), or None."""
    if pid is None:
        return None
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _session(url: str, cfg: LoadConfig, bodies: list[bytes], tally: Tally, stop_at: float, k: int) -> None:
    with httpx.Client(base_url=url, timeout=cfg.timeout_s) as http:
        try:
            r = http.post("/v1/sessions", json={})
        except httpx.HTTPError as e:
            tally.add("create", 0.0, type(e).__name__)
            return
        tally.add("create", r.elapsed.total_seconds(), r.status_code)
        if r.status_code != 201:
            return
        sid = r.json()["id"]
        period = 1.0 / cfg.fps
        next_at = time.monotonic() + period * (k / max(1, cfg.sessions))  # spread the sessions' phases
        f = 0
        while time.monotonic() < stop_at and tally.requests < cfg.max_requests:
            now = time.monotonic()
            if now < next_at:
                time.sleep(next_at - now)
            elif now - next_at > period:
                with tally.lock:
                    tally.late += 1
            next_at += period
            body = bodies[f % len(bodies)]
            t0 = time.perf_counter()
            try:
                r = http.post(
                    f"/v1/sessions/{sid}/frames",
                    params={"frame_idx": f},
                    content=body,
                    headers={"Content-Type": "application/x-npy"},
                )
                tally.add("push", time.perf_counter() - t0, r.status_code)
            except httpx.HTTPError as e:
                tally.add("push", time.perf_counter() - t0, type(e).__name__)
            f += 1
            if cfg.mesh_every and f % cfg.mesh_every == 0:
                t0 = time.perf_counter()
                try:
                    r = http.get(
                        f"/v1/sessions/{sid}/mesh", params={"format": "glb", "resolution": cfg.resolution}
                    )
                    tally.add("mesh", time.perf_counter() - t0, r.status_code)
                except httpx.HTTPError as e:
                    tally.add("mesh", time.perf_counter() - t0, type(e).__name__)
        http.delete(f"/v1/sessions/{sid}")


def _npz_bomb(members: int = 150, rows: int = 250_000) -> bytes:
    """A small .npz whose members each inflate to ``rows`` x 3 float64 zeros (150 x 6 MB from 904 KB)."""
    import zipfile

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        member = npy_bytes(np.zeros((rows, 3)))
        for i in range(members):
            z.writestr(f"arr_{i}.npy", member)
    return buf.getvalue()


def _raw(url: str, head: bytes, body_parts: list[bytes], pause_s: float, stop: threading.Event) -> None:
    """One raw HTTP/1.1 request: ``head``, then each body part after ``pause_s``; the answer is read
    and dropped (the attack is the sending)."""
    u = urlparse(url)
    try:
        with socket.create_connection((u.hostname, u.port), timeout=10) as s:
            s.sendall(head)
            for part in body_parts:
                if stop.is_set():
                    return
                time.sleep(pause_s)
                s.sendall(part)
            s.settimeout(10)
            s.recv(65536)
    except OSError:
        pass  # the server closing a hostile connection is the expected outcome


def _attacker(
    url: str, kind: int, stop: threading.Event, count: Counter, lock: threading.Lock, rate: float = 1.0
) -> None:
    """Send hostile requests of one kind (``kind`` modulo 5), ``rate`` a second at most, until ``stop``
    (a persistent attacker, not a flood: flooding is for a rate limiter in front of the service)."""
    host = urlparse(url).netloc
    deep = b'{"points": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"
    bomb = _npz_bomb() if kind % 5 == 3 else b""
    with httpx.Client(base_url=url, timeout=30) as http:
        sid = http.post("/v1/sessions", json={}).json().get("id", "none")
        while not stop.is_set():
            t0 = time.monotonic()
            k = kind % 5
            path = f"/v1/sessions/{sid}/frames"
            if k == 0:  # a slow upload: 1 byte a second of a 20,000-byte body
                head = (
                    f"POST {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/x-npy\r\n"
                    "Content-Length: 20000\r\n\r\n"
                ).encode()
                _raw(url, head, [b"\x93"] * 30, 1.0, stop)
            elif k == 1:  # a lying Content-Length: 200 MB declared, 20 KB sent
                head = (
                    f"POST {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/x-npy\r\n"
                    "Content-Length: 209715200\r\n\r\n"
                ).encode()
                _raw(url, head, [b"\0" * 20_000], 0.0, stop)
            elif k == 2:
                try:
                    http.post(path, content=deep, headers={"Content-Type": "application/json"})
                except httpx.HTTPError:
                    pass
            elif k == 3:
                try:
                    http.post("/v1/reconstruct", content=bomb, headers={"Content-Type": "application/x-npz"})
                except httpx.HTTPError:
                    pass
            else:  # Content-Length together with chunked
                head = (
                    f"POST {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/x-npy\r\n"
                    "Content-Length: 5\r\nTransfer-Encoding: chunked\r\n\r\n0\r\n\r\n"
                ).encode()
                _raw(url, head, [], 0.0, stop)
            with lock:
                count[k] += 1
            stop.wait(max(0.0, 1.0 / rate - (time.monotonic() - t0)))


def run_attacked(
    url: str, cfg: LoadConfig, attackers: int, pid: int | None = None, rate: float = 1.0
) -> dict[str, Any]:
    """The load alone, then the same load with ``attackers`` hostile clients: both reports and the
    ratio of the honest pushes' (and meshes') p95, measured one after the other in one process."""
    idle = run_load(url, cfg, pid)
    stop, lock, count = threading.Event(), threading.Lock(), Counter()
    threads = [
        threading.Thread(target=_attacker, args=(url, k, stop, count, lock, rate), daemon=True)
        for k in range(attackers)
    ]
    for t in threads:
        t.start()
    time.sleep(2.0)  # let the attack start before measuring
    try:
        attacked = run_load(url, cfg, pid)
    finally:
        stop.set()
        for t in threads:
            t.join(15)
    names = ["slow upload", "lying length", "deep json", "npz bomb", "length+chunked"]

    def ratio(kind: str) -> float | None:
        a, b = idle[kind]["p95_ms"], attacked[kind]["p95_ms"]
        return None if a is None or b is None else b / a

    return {
        "idle": idle,
        "attacked": attacked,
        "attackers": attackers,
        "attack_rate_per_s": rate,
        "hostile_requests": {names[k]: v for k, v in sorted(count.items())},
        "p95_ratio": {"push": ratio("push"), "mesh": ratio("mesh")},
    }


def _percentiles(xs: list[float]) -> dict[str, float | int | None]:
    if not xs:
        return {"n": 0, "p50_ms": None, "p95_ms": None, "p99_ms": None, "max_ms": None}
    a = np.asarray(xs) * 1e3
    p50, p95, p99 = np.percentile(a, [50, 95, 99])
    return {"n": len(xs), "p50_ms": p50, "p95_ms": p95, "p99_ms": p99, "max_ms": float(a.max())}


def closed_by_client(url: str) -> dict[str, int]:
    """The server's count of requests answered 499 (the client closed the connection first: work dropped
    before it started, or a body cut short), per route, from ``/metrics``."""
    return count_499(httpx.get(f"{url}/metrics", timeout=10).text)


def count_499(exposition: str) -> dict[str, int]:
    """``parco_requests_total`` samples with status 499, per route, from a Prometheus exposition text
    (parsed by prometheus-client: route templates carry braces, ``/v1/sessions/{session_id}/mesh``)."""
    counts: Counter[str] = Counter()
    for family in text_string_to_metric_families(exposition):
        for s in family.samples:
            if s.name == "parco_requests_total" and s.labels.get("status") == "499":
                counts[s.labels.get("route", "?")] += int(s.value)
    return dict(counts)


def run_load(url: str, cfg: LoadConfig, pid: int | None = None) -> dict[str, Any]:
    """Run the load against ``url`` (loopback only) and return the report."""
    host = urlparse(url).hostname
    if host not in ("127.0.0.1", "localhost", "::1"):
        raise ValueError(f"the load test only runs against loopback, not {host!r}")
    bodies = [npy_bytes(c) for c in band_clouds()]
    tally = Tally()
    rss0 = rss_mb(pid)
    closed0 = closed_by_client(url)
    t0 = time.monotonic()
    stop_at = t0 + cfg.duration_s
    threads = [
        threading.Thread(target=_session, args=(url, cfg, bodies, tally, stop_at, k), daemon=True)
        for k in range(cfg.sessions)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(cfg.duration_s + 10 * cfg.timeout_s)
    wall = time.monotonic() - t0
    errors = {k: v for k, v in tally.status.items() if not k.endswith((" 200", " 201"))}
    closed = {k: n - closed0.get(k, 0) for k, n in closed_by_client(url).items() if n > closed0.get(k, 0)}
    return {
        "config": asdict(cfg),
        "url": url,
        "wall_s": wall,
        "requests": tally.requests,
        "push": _percentiles(tally.latency["push"]),
        "mesh": _percentiles(tally.latency["mesh"]),
        "pushes_per_s": len(tally.latency["push"]) / wall,
        "late_frames": tally.late,
        "status": dict(sorted(tally.status.items())),
        "errors": dict(sorted(errors.items())),
        "rss_mb": {"start": rss0, "end": rss_mb(pid)},
        "closed_by_client": closed,
        "cpus": os.cpu_count(),
    }


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(extra_env: dict[str, str] | None = None) -> tuple[subprocess.Popen, str]:
    """``parco serve`` on a free loopback port; returns (process, base URL) once it is ready."""
    port = _free_port()
    env = {**os.environ, "PARCO_HOST": "127.0.0.1", "PARCO_PORT": str(port), "PARCO_LOG_LEVEL": "warning"}
    env["PARCO_GRPC_PORT"] = str(_free_port())  # beside a `make serve` already on 50051
    proc = subprocess.Popen(
        [sys.executable, "-m", "parco.cli", "serve"],
        env={**env, **(extra_env or {})},
        stdout=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"parco serve exited with status {proc.returncode}")
        try:
            if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                return proc, url
        except httpx.TransportError:
            pass
        time.sleep(0.3)
    proc.terminate()
    raise RuntimeError("parco serve did not become ready in 120 s")


def format_report(r: dict[str, Any]) -> str:
    c = r["config"]

    def row(name: str, p: dict) -> str:
        if not p["n"]:
            return f"  {name:5s} none succeeded"
        return (
            f"  {name:5s} n={p['n']:6d}  p50 {p['p50_ms']:7.1f} ms  p95 {p['p95_ms']:7.1f} ms  "
            f"p99 {p['p99_ms']:7.1f} ms  max {p['max_ms']:7.1f} ms"
        )

    rss = r["rss_mb"]
    lines = [
        f"{c['sessions']} sessions x {c['fps']:g} fps for {c['duration_s']:g} s "
        f"(mesh every {c['mesh_every']} frames at {c['resolution']}^3), "
        f"{r['requests']} requests in {r['wall_s']:.1f} s on {r['cpus']} CPUs",
        row("push", r["push"]),
        row("mesh", r["mesh"]),
        f"  pushes/s {r['pushes_per_s']:.1f}, frames behind schedule {r['late_frames']}",
        f"  errors: {r['errors'] or 'none'}",
        f"  closed by the client before an answer (499), by route: {r.get('closed_by_client') or 'none'}",
    ]
    if rss["start"] is not None:
        lines.append(f"  server RSS {rss['start']:.0f} MB -> {rss['end']:.0f} MB")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m parco.bench.loadtest", description=__doc__.split("\n\n")[0])
    ap.add_argument("--url", default=None, help="a running service on loopback (default: start one)")
    ap.add_argument("--pid", type=int, default=None, help="with --url: the server's pid, for its RSS")
    ap.add_argument("--sessions", type=int, default=16)
    ap.add_argument("--fps", type=float, default=10.0)
    ap.add_argument("--duration", type=float, default=60.0, help="seconds")
    ap.add_argument("--mesh-every", type=int, default=10)
    ap.add_argument("--resolution", type=int, default=64)
    ap.add_argument("--max-requests", type=int, default=20_000)
    ap.add_argument(
        "--attackers", type=int, default=0, help="also rerun the load beside this many hostile clients"
    )
    ap.add_argument("--attack-rate", type=float, default=1.0, help="hostile requests/s of each attacker")
    ap.add_argument("--out", default=None, help="also write the JSON report here")
    args = ap.parse_args(argv)
    cfg = LoadConfig(
        sessions=args.sessions,
        fps=args.fps,
        duration_s=args.duration,
        mesh_every=args.mesh_every,
        resolution=args.resolution,
        max_requests=args.max_requests,
    )
    proc = None
    url, pid = args.url, args.pid
    if url is None:
        proc, url = start_server()
        pid = proc.pid
    try:
        report = (
            run_attacked(url, cfg, args.attackers, pid, args.attack_rate)
            if args.attackers
            else run_load(url, cfg, pid)
        )
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(timeout=30)
    if args.attackers:
        print("alone:\n" + format_report(report["idle"]))
        print(f"beside {args.attackers} hostile clients ({report['hostile_requests']}):")
        print(format_report(report["attacked"]))
        r = report["p95_ratio"]
        push, mesh = (float("nan") if v is None else v for v in (r["push"], r["mesh"]))
        print(f"p95 attacked / alone: push {push:.2f}x, mesh {mesh:.2f}x")
    else:
        print(format_report(report))
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
