"""Contracts of the fixed depth camera and the gripper bodies that occlude it."""

from __future__ import annotations

import numpy as np
import pytest
from parco.core.tube import Tube
from parco.model.data.band import DEFAULT_BAND
from parco.model.data.camera import DepthCamera
from parco.model.data.gripper import DEFAULT_GRIPPER, gripper_sdf, grippers_sdf, local_gripper_sdf

CAM = DepthCamera()
CLEAN = CAM.noiseless()
EYE = np.asarray(CAM.eye)
PARKED_POS = np.array([[0.0, 0.25, 0.45], [0.0, -0.25, 0.45]])
PARKED_ROT = np.stack([np.eye(3), np.eye(3)])
NO_POS, NO_ROT = np.zeros((0, 3)), np.zeros((0, 3, 3))


@pytest.fixture(scope="module")
def ring() -> Tube:
    return Tube.from_nodes(DEFAULT_BAND.rest_nodes(), np.full(DEFAULT_BAND.n_nodes, 0.025))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def segment_samples(points: np.ndarray, stop_short: float, n: int = 400) -> np.ndarray:
    """(P, n, 3) samples of the segments eye -> point, ending ``stop_short`` meters before the point."""
    vec = points - EYE
    length = np.linalg.norm(vec, axis=1, keepdims=True)
    s = np.linspace(0.0, 1.0, n)[None, :] * (length - stop_short)  # (P, n)
    return EYE + s[..., None] * (vec / length)[:, None, :]


def pixel_ids(cam: DepthCamera, points: np.ndarray) -> np.ndarray:
    u, v, _ = cam.project(points.astype(np.float64))
    # Noise-free points lie on their pixel's central ray.
    assert np.allclose(u, np.round(u), atol=1e-3) and np.allclose(v, np.round(v), atol=1e-3)
    return np.round(v).astype(int) * cam.width + np.round(u).astype(int)


def grasp_pose(tube: Tube, i: int) -> tuple[np.ndarray, np.ndarray]:
    """A top-down grasp of the tube at dense point i: local x along the tube, z up."""
    c = tube.points
    tangent = c[(i + 1) % len(c)] - c[i - 1]
    tangent /= np.linalg.norm(tangent)
    z = np.array([0.0, 0.0, 1.0]) - tangent[2] * tangent
    z /= np.linalg.norm(z)
    return c[i], np.stack([tangent, np.cross(z, tangent), z], axis=1)


# --- gripper bodies ---------------------------------------------------------------------------


def test_gripper_fingers_just_touch_the_tube_and_body_is_solid():
    spec = DEFAULT_GRIPPER
    # The tube's cross-section circle around local x (radius = half the jaw gap) touches the pads.
    phi = np.linspace(0, 2 * np.pi, 721)
    r = spec.jaw_gap / 2
    circle = np.stack([np.zeros_like(phi), r * np.cos(phi), r * np.sin(phi)], axis=1)
    d = local_gripper_sdf(circle, spec)
    assert d.min() > -1e-12 and d.min() < 1e-9
    assert local_gripper_sdf(np.zeros((1, 3)), spec)[0] == pytest.approx(spec.jaw_gap / 2)
    finger = np.array([[0.0, spec.jaw_gap / 2 + spec.finger_thickness / 2, 0.01]])
    assert local_gripper_sdf(finger, spec)[0] == pytest.approx(-spec.finger_thickness / 2)
    z_mid = np.mean(spec.wrist_z)
    assert local_gripper_sdf(np.array([[0.0, 0.0, z_mid]]), spec)[0] == pytest.approx(-spec.wrist_radius)
    far = np.array([[0.0, 0.0, spec.wrist_z[1] + 0.3]])
    assert local_gripper_sdf(far, spec)[0] == pytest.approx(0.3)
    center, radius = spec.bounding_sphere()
    rng = np.random.default_rng(0)
    box = rng.uniform(-0.3, 0.4, size=(20000, 3))
    inside = box[local_gripper_sdf(box, spec) < 0]
    assert len(inside) > 50
    assert np.all(np.linalg.norm(inside - center, axis=1) <= radius)


def test_gripper_sdf_world_pose_and_union():
    rng = np.random.default_rng(1)
    local = rng.uniform(-0.1, 0.3, size=(500, 3))
    pos, rot = rng.normal(size=3) * 0.1, random_rotation(rng)
    world = pos + local @ rot.T
    assert np.allclose(gripper_sdf(world, pos, rot), local_gripper_sdf(local))
    pos2, rot2 = pos + 0.05, random_rotation(rng)
    union = grippers_sdf(world, np.stack([pos, pos2]), np.stack([rot, rot2]))
    assert np.allclose(union, np.minimum(gripper_sdf(world, pos, rot), gripper_sdf(world, pos2, rot2)))
    assert np.all(np.isinf(grippers_sdf(world, NO_POS, NO_ROT)))


def test_gripper_sdf_never_overestimates_and_is_a_distance():
    rng = np.random.default_rng(2)
    p = rng.uniform([-0.1, -0.1, -0.06], [0.1, 0.1, 0.4], size=(400, 3))
    d = local_gripper_sdf(p)
    out = d > 1e-4
    assert out.sum() > 100 and (~out).sum() > 10
    # Sphere-tracing safety: the open ball of radius d around an outside point holds no solid.
    dirs = rng.normal(size=(out.sum(), 64, 3))
    dirs /= np.linalg.norm(dirs, axis=2, keepdims=True)
    radii = d[out, None, None] * rng.random((out.sum(), 64, 1)) ** (1 / 3) * 0.999
    ball = p[out, None, :] + radii * dirs
    assert local_gripper_sdf(ball.reshape(-1, 3)).min() > 0
    # Tightness: exact distances have unit gradient outside.
    eps = 1e-6
    grad = np.stack(
        [
            (local_gripper_sdf(p[out] + e) - local_gripper_sdf(p[out] - e)) / (2 * eps)
            for e in np.eye(3) * eps
        ],
        axis=1,
    )
    assert np.quantile(np.abs(np.linalg.norm(grad, axis=1) - 1), 0.95) < 1e-4


# --- camera -----------------------------------------------------------------------------------


def test_pose_projection_and_storage():
    g = np.array([[x, y, z] for x in (-0.22, 0.22) for y in (-0.22, 0.22) for z in (0.0, 0.34)])
    u, v, z = CAM.project(g)  # the whole workspace is in view and in range
    assert np.all((u >= 0) & (u <= CAM.width - 1) & (v >= 0) & (v <= CAM.height - 1))
    assert np.all((z > CAM.min_depth) & (z < CAM.max_depth))
    rot = CAM.rotation
    assert np.allclose(rot.T @ rot, np.eye(3)) and np.linalg.det(rot) == pytest.approx(1.0)
    # The image's up is world up, the optical axis goes through the target.
    assert rot[:, 1] @ np.array(CAM.up) < 0
    u_t, v_t, _ = CAM.project(np.array(CAM.target))
    assert (u_t, v_t) == pytest.approx((CAM.cx, CAM.cy))
    rays = CAM.ray_directions()
    assert rays.shape == (CAM.height, CAM.width, 3)
    assert np.allclose(np.linalg.norm(rays, axis=2), 1.0)
    pts = EYE + rays[[10, 200], [30, 300]] * np.array([[0.7], [1.3]])
    u, v, _ = CAM.project(pts)
    assert np.allclose(u, [30, 300]) and np.allclose(v, [10, 200])
    back = DepthCamera.from_dict(CAM.to_dict())
    assert back == CAM
    with pytest.raises(ValueError, match="unknown"):
        DepthCamera.from_dict({**CAM.to_dict(), "fov": 60})


def test_points_lie_on_the_band_and_face_the_camera(ring):
    pts = CLEAN.observe(ring, PARKED_POS, PARKED_ROT, np.random.default_rng(0))
    assert pts.dtype == np.float32 and pts.shape[1] == 3 and len(pts) > 1000
    p = pts.astype(np.float64)
    d = ring.sdf(p)
    assert np.abs(d).max() < CLEAN.hit_tol + 1e-5
    view = (p - EYE) / np.linalg.norm(p - EYE, axis=1, keepdims=True)
    facing = np.sum(ring.sdf_and_normal(p)[1] * view, axis=1)
    assert facing.max() < 0.02
    # The near side is seen, the far side (same band, hidden by its own tube) is not.
    assert np.median(facing) < -0.3
    ids = pixel_ids(CLEAN, pts)
    assert len(np.unique(ids)) == len(ids)


def test_no_point_is_hidden_behind_the_band(ring):
    pts = CLEAN.observe(ring, NO_POS, NO_ROT, np.random.default_rng(1), max_points=300).astype(np.float64)
    assert len(pts) == 300
    seg = segment_samples(pts, stop_short=1e-3)
    assert ring.sdf(seg.reshape(-1, 3), band=0.0).min() > 0


def test_table_ends_the_rays():
    sunk = Tube.from_nodes(DEFAULT_BAND.rest_nodes(center=(0.0, 0.0, 0.0)), np.full(48, 0.025))
    pts = CLEAN.observe(sunk, NO_POS, NO_ROT, np.random.default_rng(0))
    assert len(pts) > 300 and pts[:, 2].min() > -1e-4


def test_gripper_in_front_removes_exactly_the_points_behind_it(ring):
    near = np.array([0.45, -0.55, 0.0]) / np.hypot(0.45, 0.55) * 0.075 + [0.0, 0.0, 0.025]
    pos = near + 0.35 * (EYE - near)
    # An arm reaching across the view: approach axis horizontal and perpendicular to the line of sight.
    z = np.array([0.55, 0.45, 0.0]) / np.hypot(0.55, 0.45)
    y = np.array([0.0, 0.0, 1.0])
    rot = np.stack([np.cross(y, z), y, z], axis=1)
    g_pos, g_rot = pos[None], rot[None]
    free = CLEAN.observe(ring, NO_POS, NO_ROT, np.random.default_rng(0)).astype(np.float64)
    hidden = CLEAN.observe(ring, g_pos, g_rot, np.random.default_rng(0)).astype(np.float64)
    free_ids, hidden_ids = pixel_ids(CLEAN, free), pixel_ids(CLEAN, hidden)
    assert set(hidden_ids) <= set(free_ids)
    # Independent ground truth: which free points' lines of sight pass through the gripper.
    behind = grippers_sdf(segment_samples(free, 1e-3).reshape(-1, 3), g_pos, g_rot).reshape(len(free), -1)
    occluded = set(free_ids[behind.min(axis=1) < 0])
    assert len(occluded) > 100
    assert not occluded & set(hidden_ids)
    lost = set(free_ids) - set(hidden_ids)
    assert len(lost - occluded) <= max(5, 0.05 * len(occluded))  # silhouette rays only
    seen = grippers_sdf(segment_samples(hidden, 1e-3).reshape(-1, 3), g_pos, g_rot)
    assert seen.min() > 0


def test_grasping_grippers_occlude_and_are_never_seen_through(ring):
    poses = [grasp_pose(ring, i) for i in (0, len(ring.points) // 2)]
    g_pos, g_rot = np.stack([p for p, _ in poses]), np.stack([r for _, r in poses])
    free = CLEAN.observe(ring, NO_POS, NO_ROT, np.random.default_rng(0))
    held = CLEAN.observe(ring, g_pos, g_rot, np.random.default_rng(0)).astype(np.float64)
    assert len(held) < len(free) - 50
    assert grippers_sdf(held, g_pos, g_rot).min() > -CLEAN.hit_tol
    seg = segment_samples(held, 1e-3)
    assert grippers_sdf(seg.reshape(-1, 3), g_pos, g_rot).min() > 0
    assert ring.sdf(seg.reshape(-1, 3), band=0.0).min() > 0


def test_parked_grippers_change_nothing(ring):
    a = CAM.observe(ring, PARKED_POS, PARKED_ROT, np.random.default_rng(5))
    b = CAM.observe(ring, NO_POS, NO_ROT, np.random.default_rng(5))
    assert len(a) > 1000 and np.array_equal(a, b)


def test_deterministic_and_subsampled(ring):
    a = CAM.observe(ring, PARKED_POS, PARKED_ROT, np.random.default_rng(3), max_points=500)
    b = CAM.observe(ring, PARKED_POS, PARKED_ROT, np.random.default_rng(3), max_points=500)
    c = CAM.observe(ring, PARKED_POS, PARKED_ROT, np.random.default_rng(4), max_points=500)
    assert a.shape == (500, 3) and np.array_equal(a, b) and not np.array_equal(a, c)
    clean_all = CLEAN.observe(ring, NO_POS, NO_ROT, np.random.default_rng(0))
    clean_sub = CLEAN.observe(ring, NO_POS, NO_ROT, np.random.default_rng(0), max_points=500)
    assert len(np.unique(clean_sub, axis=0)) == 500
    assert set(map(tuple, clean_sub)) <= set(map(tuple, clean_all))


def test_depth_noise_matches_sigma_and_dropout(ring):
    clean = CLEAN.observe(ring, NO_POS, NO_ROT, np.random.default_rng(0)).astype(np.float64)
    noisy = CAM.observe(ring, NO_POS, NO_ROT, np.random.default_rng(7)).astype(np.float64)
    assert noisy.shape == clean.shape
    # Noise moves each point along its own pixel ray.
    ray = (clean - EYE) / np.linalg.norm(clean - EYE, axis=1, keepdims=True)
    off = noisy - clean
    assert np.abs(np.cross(off, ray)).max() < 1e-5
    z_clean, z_noisy = CAM.to_camera(clean)[:, 2], CAM.to_camera(noisy)[:, 2]
    e = (z_noisy - z_clean) / CAM.depth_sigma(z_clean)
    assert abs(e.mean()) < 4 / np.sqrt(len(e))
    assert e.std() == pytest.approx(1.0, abs=0.08)
    assert CAM.depth_sigma(0.4) == pytest.approx(0.0012) and CAM.depth_sigma(1.0) > CAM.depth_sigma(0.7)
    lossy = DepthCamera(dropout=0.3).observe(ring, NO_POS, NO_ROT, np.random.default_rng(0))
    assert len(lossy) / len(clean) == pytest.approx(0.7, abs=0.05)
