"""The robot's two-finger parallel grippers as solid bodies: their signed distance, for occlusion.

A gripper is a union of exact primitives in its local frame (origin at the grasped centerline point,
+z the approach axis towards the wrist, y the closing direction, the band's tube along x): two
rounded-box fingers that just touch the tube, a palm block above them and a wrist cylinder standing
in for the arm. The union of exact distances is exact outside the body and a lower bound in
magnitude inside it (sign exact), so it can be sphere traced safely.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GripperSpec:
    """Dimensions of one gripper (meters, local frame: z approach axis, y closing direction)."""

    jaw_gap: float = 0.05
    """Distance between the fingers' inner faces: the tube's diameter, so the pads just touch it."""
    finger_thickness: float = 0.015
    """Finger size along the closing direction y."""
    finger_width: float = 0.02
    """Finger size along the tube (local x)."""
    finger_length: float = 0.06
    """Finger size along the approach axis z."""
    finger_reach: float = 0.02
    """How far the fingertips reach past the grasp point, away from the wrist (-z)."""
    finger_rounding: float = 0.003
    """Edge rounding of the fingers (inside their outer extents)."""
    palm_width: float = 0.05
    """Palm size along local x."""
    palm_depth: float = 0.10
    """Palm size along the closing direction y (spans both fingers)."""
    palm_height: float = 0.025
    """Palm size along z; it sits on top of the fingers."""
    wrist_radius: float = 0.035
    """Radius of the wrist/arm cylinder continuing along +z above the palm."""
    wrist_length: float = 0.25
    """Length of the wrist/arm cylinder (long enough to occlude like a real arm)."""

    @property
    def finger_z(self) -> tuple[float, float]:
        """Local z range of the fingers."""
        return -self.finger_reach, self.finger_length - self.finger_reach

    @property
    def palm_z(self) -> tuple[float, float]:
        """Local z range of the palm."""
        z0 = self.finger_z[1]
        return z0, z0 + self.palm_height

    @property
    def wrist_z(self) -> tuple[float, float]:
        """Local z range of the wrist cylinder."""
        z0 = self.palm_z[1]
        return z0, z0 + self.wrist_length

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        """A sphere (local center (3,), radius) containing the whole body."""
        z_lo, z_hi = self.finger_z[0], self.wrist_z[1]
        half_x = max(self.finger_width, self.palm_width) / 2
        half_x = max(half_x, self.wrist_radius)
        half_y = max(self.jaw_gap / 2 + self.finger_thickness, self.palm_depth / 2, self.wrist_radius)
        center = np.array([0.0, 0.0, 0.5 * (z_lo + z_hi)])
        return center, float(np.sqrt(half_x**2 + half_y**2 + (0.5 * (z_hi - z_lo)) ** 2))


DEFAULT_GRIPPER = GripperSpec()


def box_sdf(p: np.ndarray, center: np.ndarray, half: np.ndarray, rounding: float = 0.0) -> np.ndarray:
    """Exact signed distance (...,) to an axis-aligned box (rounded inside its extents ``half``)."""
    q = np.abs(p - center) - (np.asarray(half) - rounding)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(q.max(axis=-1), 0.0)
    return outside + inside - rounding


def z_cylinder_sdf(p: np.ndarray, z0: float, z1: float, radius: float) -> np.ndarray:
    """Exact signed distance (...,) to the capped cylinder around the z axis between z0 and z1."""
    dr = np.hypot(p[..., 0], p[..., 1]) - radius
    dz = np.abs(p[..., 2] - 0.5 * (z0 + z1)) - 0.5 * (z1 - z0)
    outside = np.hypot(np.maximum(dr, 0.0), np.maximum(dz, 0.0))
    return outside + np.minimum(np.maximum(dr, dz), 0.0)


def local_gripper_sdf(p: np.ndarray, spec: GripperSpec = DEFAULT_GRIPPER) -> np.ndarray:
    """Signed distance (Q,) of local-frame points (Q, 3) to the gripper body."""
    fz0, fz1 = spec.finger_z
    finger_y = spec.jaw_gap / 2 + spec.finger_thickness / 2
    finger_half = np.array([spec.finger_width / 2, spec.finger_thickness / 2, spec.finger_length / 2])
    # Both fingers are mirror images across y = 0: fold |y| and evaluate one.
    folded = np.stack([p[:, 0], np.abs(p[:, 1]), p[:, 2]], axis=1)
    d = box_sdf(folded, np.array([0.0, finger_y, 0.5 * (fz0 + fz1)]), finger_half, spec.finger_rounding)
    pz0, pz1 = spec.palm_z
    palm_half = np.array([spec.palm_width / 2, spec.palm_depth / 2, spec.palm_height / 2])
    d = np.minimum(d, box_sdf(p, np.array([0.0, 0.0, 0.5 * (pz0 + pz1)]), palm_half))
    return np.minimum(d, z_cylinder_sdf(p, *spec.wrist_z, spec.wrist_radius))


def gripper_sdf(
    points: np.ndarray, pos: np.ndarray, rot: np.ndarray, spec: GripperSpec = DEFAULT_GRIPPER
) -> np.ndarray:
    """Signed distance (Q,) of world points (Q, 3) to one gripper at ``pos`` (3,) with axes ``rot`` (3, 3).

    ``rot``'s columns are the local x, y, z axes in world coordinates, so local = rot^T (p - pos).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    local = (p - np.asarray(pos, dtype=np.float64)) @ np.asarray(rot, dtype=np.float64)  # (Q, 3)
    return local_gripper_sdf(local, spec)


def grippers_sdf(
    points: np.ndarray, positions: np.ndarray, rotations: np.ndarray, spec: GripperSpec = DEFAULT_GRIPPER
) -> np.ndarray:
    """Signed distance (Q,) to the union of G grippers, positions (G, 3), rotations (G, 3, 3).

    With no grippers every point is infinitely far.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    d = np.full(len(p), np.inf)
    for pos, rot in zip(positions, rotations, strict=True):
        d = np.minimum(d, gripper_sdf(p, pos, rot, spec))
    return d
