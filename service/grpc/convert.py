"""Messages of ``parco.v1`` to and from what the engine and the sessions take and give.

Point clouds arrive as packed little-endian float32 bytes with a shape (``PointCloud``): the shape and
the byte count are checked against each other and against the point limit before an array is made (a
zero-copy view of the message's bytes); NaN, range and the domain are the engine's checks, as over HTTP.
Enums and zero values mean "the default" where the proto says so (a resolution of 0, an unspecified
format or method). Every error is a ``Problem``, so both front-ends word it alike.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from pydantic import ValidationError

from parco.service.engine import Grid, Reconstruction, Residual, SdfValues
from parco.service.errors import too_large, unprocessable
from parco.service.schemas import FrameAck, SessionCreate, SessionInfo, SessionList
from parco.v1 import MESH_FORMATS, MESH_METHODS, REFINEMENTS
from parco.v1 import reconstruction_pb2 as pb

FORMATS = {pb.MESH_FORMAT_UNSPECIFIED: "glb", **{v: k for k, v in MESH_FORMATS.items()}}
"""``MeshFormat`` -> format name (unspecified: GLB)."""
METHODS = {pb.MESH_METHOD_UNSPECIFIED: "sparse", **{v: k for k, v in MESH_METHODS.items()}}
"""``MeshMethod`` -> method name (unspecified: sparse)."""


def points(cloud: pb.PointCloud, max_points: int, what: str = "points") -> np.ndarray:
    """(N, 3) float32 of a ``PointCloud``, its shape and size checked before any array is made."""
    shape = list(cloud.shape)
    if len(shape) != 2 or shape[1] != 3:
        raise unprocessable("invalid-shape", f"{what}: shape must be [N, 3], got {shape}")
    n = shape[0]
    if n > max_points:
        raise too_large("too-many-points", f"{what}: {n} points; at most {max_points} per cloud")
    if len(cloud.data) != 12 * n:
        raise unprocessable(
            "invalid-shape",
            f"{what}: shape [{n}, 3] needs {12 * n} bytes of little-endian float32, got {len(cloud.data)}",
        )
    return np.frombuffer(cloud.data, dtype="<f4").reshape(n, 3)


def pose(msg: pb.Pose, has: bool) -> list[list[float]] | None:
    """The 4x4 rows of a ``Pose`` that was set (``has``), or None; the engine checks it is rigid."""
    if not has:
        return None
    m = list(msg.matrix)
    if len(m) != 16:
        raise unprocessable(
            "invalid-sensor-pose",
            f"sensor_pose: matrix must have 16 numbers (a row-major 4x4), got {len(m)}",
        )
    return [m[i : i + 4] for i in range(0, 16, 4)]


def pose_msg(rows: np.ndarray | None) -> pb.Pose | None:
    return None if rows is None else pb.Pose(matrix=np.asarray(rows, np.float64).ravel().tolist())


def center(values: Sequence[float]) -> list[float] | None:
    """A fixed domain centre (3 numbers), or None when none was given."""
    if not values:
        return None
    if len(values) != 3:
        raise unprocessable(
            "invalid-center", f"center must have 3 numbers (x, y, z meters), got {len(values)}"
        )
    return [float(v) for v in values]


def session_create(req: pb.CreateSessionRequest) -> SessionCreate:
    """The HTTP creation body of a ``CreateSessionRequest`` (0 means the default; pydantic checks the
    numbers as it does for JSON)."""
    try:
        return SessionCreate(
            window=req.window or None,
            center=center(req.center),
            sensor_pose=pose(req.sensor_pose, req.HasField("sensor_pose")),
            idle_ttl_s=req.idle_ttl_s or None,
        )
    except ValidationError as e:
        parts = [f"{'.'.join(str(x) for x in err['loc'])}: {err['msg']}" for err in e.errors()]
        raise unprocessable("validation-error", "; ".join(parts)) from None


def resolution(value: int) -> int | None:
    """A resolution field: 0 is "the server's default"."""
    return int(value) or None


def mesh_format(value: int) -> str:
    if value not in FORMATS:
        raise unprocessable(
            "invalid-mesh-request", f"unknown mesh format {value}; expected one of GLB, PLY, OBJ"
        )
    return FORMATS[value]


def mesh_method(value: int) -> str:
    if value not in METHODS:
        raise unprocessable("invalid-mesh-request", f"unknown mesh method {value}; expected SPARSE or DENSE")
    return METHODS[value]


def session_info(info: SessionInfo) -> pb.SessionInfo:
    msg = pb.SessionInfo(
        id=info.id,
        window=info.window,
        frames_held=info.frames_held,
        frames_seen=info.frames_seen,
        frame_indices=info.frame_indices,
        center=info.center,
        center_mode=info.center_mode,
        reanchors=info.reanchors,
        idle_ttl_s=info.idle_ttl_s,
        created_at=info.created_at,
        last_used_at=info.last_used_at,
        expires_at=info.expires_at,
        model_id=info.model_id,
    )
    if info.last_frame_idx is not None:
        msg.last_frame_idx = info.last_frame_idx
    if info.sensor_pose is not None:
        msg.sensor_pose.CopyFrom(pose_msg(np.asarray(info.sensor_pose)))
    return msg


def session_list(doc: SessionList) -> pb.ListSessionsResponse:
    return pb.ListSessionsResponse(
        sessions=[
            pb.SessionSummary(
                id=s.id,
                owner=s.owner or "",
                frames_seen=s.frames_seen,
                created_at=s.created_at,
                last_used_at=s.last_used_at,
                expires_at=s.expires_at,
            )
            for s in doc.sessions
        ],
        max_sessions=doc.max_sessions,
    )


def frame_ack(ack: FrameAck, replayed: bool) -> pb.FrameAck:
    return pb.FrameAck(**ack.model_dump(), replayed=replayed)


def residual(r: Residual | None) -> pb.ObservationResidual | None:
    if r is None:
        return None
    msg = pb.ObservationResidual(
        median_mm=r.median_mm,
        p90_mm=r.p90_mm,
        fits=bool(r.fits),
        refinement=REFINEMENTS[r.refinement],
        view=int(r.view),
        blend=int(r.blend),
        views=int(r.views),
        refine_frames=int(r.refine_frames),
        scale=float(r.scale),
        companion=r.companion,
    )
    if r.feedforward_median_mm is not None:
        msg.feedforward_median_mm = r.feedforward_median_mm
    if r.surface_variation is not None:
        msg.surface_variation = r.surface_variation
    return msg


def timings(t: Mapping[str, float], hidden: Sequence[str] = ("parse", "total")) -> list[pb.Timing]:
    """Milliseconds per stage, as ``Server-Timing`` carries them (the transport stages left out)."""
    return [pb.Timing(stage=k, ms=v * 1e3) for k, v in t.items() if k not in hidden]


def mesh(
    rec: Reconstruction, data: bytes, fmt: str, t: Mapping[str, float], frame_idx: int | None
) -> pb.Mesh:
    """A surface and its facts: the HTTP mesh body and its ``Parco-*`` headers."""
    topo = rec.topology
    msg = pb.Mesh(
        data=data,
        format=MESH_FORMATS[fmt],
        empty=rec.is_empty,
        genus=topo.genus,
        components=topo.components,
        watertight=topo.watertight,
        vertices=topo.n_vertices,
        faces=topo.n_faces,
        resolution=rec.stats.resolution,
        method=MESH_METHODS[rec.stats.method],
        center=[] if rec.center is None else list(rec.center),
        timings=timings(t),
    )
    if frame_idx is not None:
        msg.frame_idx = frame_idx
    r = residual(rec.residual)
    if r is not None:
        msg.residual.CopyFrom(r)
    return msg


def sdf_grid(session_id: str, grid: Grid, frame_idx: int, res: Residual, resolution_: int) -> pb.SdfGrid:
    return pb.SdfGrid(
        session_id=session_id,
        frame_idx=frame_idx,
        resolution=resolution_,
        sdf=np.ascontiguousarray(grid.sdf, dtype="<f4").tobytes(),
        origin=[float(v) for v in grid.origin],
        voxel_size=float(grid.voxel_size),
        center=list(grid.center),
        residual=residual(res),
    )


def sdf_values(session_id: str, values: SdfValues, frame_idx: int, res: Residual) -> pb.SdfValues:
    return pb.SdfValues(
        session_id=session_id,
        frame_idx=frame_idx,
        sdf=np.ascontiguousarray(values.sdf, dtype="<f4").tobytes(),
        outside_domain=values.outside,
        center=list(values.center),
        residual=residual(res),
    )


__all__ = [
    "FORMATS",
    "METHODS",
    "center",
    "frame_ack",
    "mesh",
    "mesh_format",
    "mesh_method",
    "points",
    "pose",
    "pose_msg",
    "residual",
    "resolution",
    "sdf_grid",
    "sdf_values",
    "session_create",
    "session_info",
    "session_list",
    "timings",
]
