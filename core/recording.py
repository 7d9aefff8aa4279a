"""Recordings: the point-cloud sequences ``parco-client stream`` replays, and how to read one in Python.

A recording is an ``.npz`` file of clouds in world meters, one array per frame, shape (N_i, 3), named
so that sorting the names gives the time order (``frame_000000``, ``frame_000001``, ...). Optional
arrays: ``center`` (3,) meters, the session's centre; ``frame_idx`` (F,) int, the frames' indices
(default 0, 1, ...); ``sensor_pose`` (4, 4) or (F, 4, 4), the world-from-sensor transform of every
cloud or of each (the clouds are then in the sensor's frame). ``write_recording`` writes one; ``parco
data recording`` writes one from a dataset folder's depth-camera frames.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

META = ("center", "frame_idx", "sensor_pose")
"""Arrays of a recording .npz that are not clouds."""


def _recording_file(path: str | Path) -> Path:
    """``path``, refused with directions when it is a folder (a dataset is not a recording)."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(
            f"{path} is a folder, not a recording; a dataset's camera frames become one with "
            f"`parco data recording --data {path} --out recording.npz`"
        )
    return path


def read_recording(
    path: str | Path, start: int = 0, stop: int | None = None
) -> tuple[list[int], Iterator[np.ndarray], list[float] | None, int]:
    """(frame indices, clouds, centre or None, frame count) of a recording's frames ``start``..``stop``."""
    path = _recording_file(path)
    with np.load(path, allow_pickle=False) as z:
        names = sorted(n for n in z.files if n not in META)
        clouds = [np.asarray(z[n]) for n in names][start:stop]
        center = z["center"].astype(float).tolist() if "center" in z.files else None
        idx = (
            z["frame_idx"].astype(int).tolist()[start:stop]
            if "frame_idx" in z.files
            else list(range(len(names)))[start:stop]
        )
    if len(idx) != len(clouds):
        raise ValueError(f"{path}: frame_idx has {len(idx)} entries for {len(clouds)} clouds")
    return idx, iter(clouds), center, len(clouds)


def read_poses(path: str | Path, start: int = 0, stop: int | None = None) -> np.ndarray | None:
    """A recording's ``sensor_pose``: None, one (4, 4) for every cloud, or (F', 4, 4) for frames
    ``start``..``stop``."""
    with np.load(_recording_file(path), allow_pickle=False) as z:
        if "sensor_pose" not in z.files:
            return None
        pose = np.asarray(z["sensor_pose"], np.float64)
        n = sum(1 for name in z.files if name not in META)
    if pose.shape == (4, 4):
        return pose
    if pose.shape != (n, 4, 4):
        raise ValueError(f"{path}: sensor_pose must have shape (4, 4) or ({n}, 4, 4), got {pose.shape}")
    return pose[start:stop]


def write_recording(
    path: str | Path,
    clouds: Sequence[np.ndarray],
    center: Sequence[float] | None = None,
    frame_idx: Sequence[int] | None = None,
    sensor_pose: np.ndarray | None = None,
) -> Path:
    """Write clouds (each (N_i, 3) meters) as a recording ``.npz`` that ``read_recording`` and
    ``parco-client stream`` read back in the same order."""
    arrays: dict[str, np.ndarray] = {f"frame_{i:06d}": np.asarray(c) for i, c in enumerate(clouds)}
    if center is not None:
        arrays["center"] = np.asarray(center, np.float64)
    if frame_idx is not None:
        arrays["frame_idx"] = np.asarray(frame_idx, np.int64)
    if sensor_pose is not None:
        arrays["sensor_pose"] = np.asarray(sensor_pose, np.float64)
    path = Path(path)
    np.savez(path, **arrays)
    return path


__all__ = ["META", "read_poses", "read_recording", "write_recording"]
