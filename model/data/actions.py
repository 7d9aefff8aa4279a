"""Random manipulation actions of two virtual grippers, as smooth per-frame gripper targets.

Each action is a generator: it reads the band's current state from the simulator between frames
(where to grasp, which way is outward) and yields one ``GripperTargets`` per 30 Hz frame. Every
motion is a minimum-jerk glide between poses, so positions, velocities and accelerations are
continuous across frames and across chained actions. ``episode`` chains actions forever, choosing
the next kind so that the frame shares approach ``ActionConfig.shares``.

Gripper pose convention (shared with the camera's gripper bodies): position = the grasped centerline
node; rotation columns = local x (along the band), y (finger closing direction), z (approach axis,
from the grasp point towards the wrist).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

if TYPE_CHECKING:
    from parco.model.data.simulator import BandSim


class ActionKind(IntEnum):
    """Per-frame action label."""

    SETTLE = 0
    ELONGATE = 1
    BEND = 2
    TWIST = 3


@dataclass
class GripperTargets:
    """Where the grippers should be at the end of one frame, and what they hold during it."""

    pos: np.ndarray
    """(G, 3) gripper positions, world meters."""
    rot: np.ndarray
    """(G, 3, 3) gripper rotations (columns: local x, y, z in world)."""
    grasp: np.ndarray
    """(G,) int grasped node per gripper, -1 = not attached."""
    kind: ActionKind
    """Label of the action producing this frame."""


@dataclass(frozen=True)
class ActionConfig:
    """Timing and random ranges of the actions (seconds, meters, degrees)."""

    shares: tuple[float, float, float] = (0.30, 0.25, 0.30)
    """Target frame shares of ELONGATE, BEND, TWIST (the next is the one furthest below its share);
    the rest are the SETTLEs between them."""
    max_speed: float = 1.0
    """Peak gripper speed (m/s); longer glides are slowed down to it."""
    max_turn_rate: float = 240.0
    """Peak gripper rotation rate (deg/s)."""
    park_height: float = 0.45
    """Parked grippers wait this high above the table (outside the model domain)."""
    park_spread: float = 0.15
    """Parked grippers sit at x = -/+ this."""
    pregrasp: float = 0.06
    """The last straight stretch of an approach (and the first of a retreat), along the approach axis."""
    approach_s: tuple[float, float] = (0.8, 1.1)
    """Duration of park -> pre-grasp."""
    descend_s: float = 0.4
    """Duration of pre-grasp -> grasp (and of the retreat after a release)."""
    park_s: float = 0.8
    """Duration of the retreat's second leg back to the park pose."""
    settle_s: tuple[float, float] = (0.6, 1.4)
    """Duration of a SETTLE between manipulations."""
    elongate_stretch: tuple[float, float] = (1.05, 1.4)
    """Mean stretch the ring is pulled to (the held segments do not stretch: the largest local
    stretch comes out ~10% higher)."""
    elongate_pull_s: tuple[float, float] = (1.2, 2.0)
    """Duration of the pull."""
    elongate_lift: tuple[float, float] = (0.0, 0.04)
    """Height the grippers rise while pulling."""
    hold_s: tuple[float, float] = (0.5, 1.3)
    """Duration of a hold at the peak of an action."""
    return_s: tuple[float, float] = (1.0, 1.6)
    """Duration of the return to the table before a release."""
    recenter: tuple[float, float] = (0.3, 0.8)
    """Fraction of the band's offset from the domain centre removed by an action's return."""
    fold_prob: float = 0.65
    """BEND folds (lift and carry across) with this probability, otherwise drags along the table."""
    fold_lift: tuple[float, float] = (0.05, 0.10)
    """A fold first lifts the grasped part this high."""
    lift_s: tuple[float, float] = (0.7, 1.0)
    """Duration of that lift."""
    fold_height: tuple[float, float] = (0.04, 0.09)
    """Height above the table's touching level of the grasped part, carried across."""
    fold_reach: tuple[float, float] = (0.3, 0.8)
    """How far across the ring the grasped part is carried (fraction of the way to the far side)."""
    fold_tilt_deg: tuple[float, float] = (0.0, 90.0)
    """The grasped segment turns over the fold by this much (page-turn rotation)."""
    bend_s: tuple[float, float] = (1.2, 2.0)
    """Duration of a fold's carry or a drag."""
    drag_dist: tuple[float, float] = (0.04, 0.12)
    """Length of a drag along the table."""
    twist_height: tuple[float, float] = (0.11, 0.15)
    """Height the ring is lifted to before twisting (the lower lobe hangs ~8 cm below)."""
    twist_sep: tuple[float, float] = (0.11, 0.14)
    """Gripper separation while twisting: close enough that the twisted lobes bow apart."""
    twist_angle_deg: tuple[float, float] = (150.0, 200.0)
    """Roll of one gripper about its approach axis (random sign)."""
    twist_s: tuple[float, float] = (1.3, 2.0)
    """Duration of the roll (and of the untwist)."""
    press_prob: float = 0.5
    """After twisting, the grippers press the crossing lobes into contact with this probability."""
    contact_share: float = 0.1
    """Episodes press every twist while fewer frames than this share have had self-contact."""
    press_sep: tuple[float, float] = (0.18, 0.20)
    """Gripper separation of a press: drawn this far apart, the twisted strands squeeze together."""
    press_s: tuple[float, float] = (0.6, 1.0)
    """Duration of pressing (and of letting go of the press)."""
    press_hold_s: tuple[float, float] = (1.2, 2.2)
    """Duration of holding a press."""


def min_jerk(s: float) -> float:
    """Minimum-jerk progress 0 -> 1 with zero velocity and acceleration at both ends."""
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def rotvec_matrix(w: np.ndarray) -> np.ndarray:
    """(3, 3) rotation by the rotation vector ``w`` (axis * angle, radians)."""
    return Rotation.from_rotvec(w).as_matrix()


def matrix_rotvec(r: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, angle in [0, pi] radians) of the rotation matrix ``r``."""
    return Rotation.from_matrix(r).as_rotvec()


def up(z: float) -> np.ndarray:
    """The world vector (0, 0, z)."""
    return np.array([0.0, 0.0, z])


def grasp_frame(approach: np.ndarray, tangent: np.ndarray) -> np.ndarray:
    """(3, 3) right-handed gripper rotation: z = approach, y = closing (across the band), x = y x z."""
    z = approach / np.linalg.norm(approach)
    y = np.cross(z, tangent)
    if np.linalg.norm(y) < 1e-6:  # band along the approach axis: close across any perpendicular
        y = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    y /= np.linalg.norm(y)
    return np.stack([np.cross(y, z), y, z], axis=1)


def park_poses(n_grippers: int = 2, cfg: ActionConfig = ActionConfig()) -> tuple[np.ndarray, np.ndarray]:
    """(G, 3) positions and (G, 3, 3) rotations of the parked grippers, wrist up, out of the domain."""
    xs = np.linspace(-cfg.park_spread, cfg.park_spread, n_grippers) if n_grippers > 1 else np.zeros(1)
    pos = np.stack([xs, np.zeros_like(xs), np.full_like(xs, cfg.park_height)], axis=1)
    return pos, np.repeat(np.eye(3)[None], n_grippers, axis=0)


Target = np.ndarray | Callable[[], np.ndarray]


class Motion:
    """Builds one action's frames: glides of the grippers between poses, grasps and releases."""

    def __init__(self, bs: BandSim, kind: ActionKind, cfg: ActionConfig, rng: np.random.Generator):
        self.bs, self.kind, self.cfg, self.rng = bs, kind, cfg, rng
        self.grasp = bs.grasp.copy()

    def frames(self, seconds: float) -> int:
        return max(1, round(seconds * self.bs.cfg.fps))

    def uniform(self, lohi: tuple[float, float]) -> float:
        return float(self.rng.uniform(*lohi))

    def glide(
        self, seconds: float, pos: dict[int, Target] | None = None, turn: dict[int, np.ndarray] | None = None
    ) -> Iterator[GripperTargets]:
        """Minimum-jerk move of the named grippers to ``pos`` (callables are re-evaluated every frame,
        to track a moving node) while rotating them by the world rotation vectors ``turn``."""
        pos, turn = pos or {}, turn or {}
        p0, r0 = self.bs.gripper_pos.copy(), self.bs.gripper_rot.copy()
        # Stretched if needed so the peak speeds (1.875 x the mean, for minimum jerk) stay capped.
        dist = max([np.linalg.norm((t() if callable(t) else t) - p0[g]) for g, t in pos.items()], default=0.0)
        angle = max([np.degrees(np.linalg.norm(w)) for w in turn.values()], default=0.0)
        seconds = max(seconds, 1.875 * dist / self.cfg.max_speed, 1.875 * angle / self.cfg.max_turn_rate)
        n = self.frames(seconds)
        for f in range(1, n + 1):
            s = min_jerk(f / n)
            p, r = p0.copy(), r0.copy()
            for g, target in pos.items():
                goal = target() if callable(target) else target
                p[g] = p0[g] + s * (np.asarray(goal) - p0[g])
            for g, w in turn.items():
                r[g] = rotvec_matrix(s * np.asarray(w)) @ r0[g]
            yield GripperTargets(p, r, self.grasp.copy(), self.kind)

    def hold(self, seconds: float) -> Iterator[GripperTargets]:
        yield from self.glide(seconds)

    def outward(self, k: int) -> np.ndarray:
        """Horizontal unit vector from the band's centroid to node ``k``."""
        d = self.bs.x[k] - self.bs.x.mean(axis=0)
        d[2] = 0.0
        n = np.linalg.norm(d)
        return d / n if n > 1e-6 else np.array([1.0, 0.0, 0.0])

    def approach(self, grips: dict[int, tuple[int, str]]) -> Iterator[GripperTargets]:
        """Bring grippers from wherever they are to grasp node k, 'top' (wrist up) or 'side'
        (wrist radially outward), through a pre-grasp pose, then attach."""
        bs, cfg = self.bs, self.cfg
        pre, down, turn = {}, {}, {}
        for g, (k, style) in grips.items():
            z = np.array([0.0, 0.0, 1.0]) if style == "top" else self.outward(k)
            rot = grasp_frame(z, bs.tangent(k))
            turn[g] = matrix_rotvec(rot @ bs.gripper_rot[g].T)
            pre[g] = lambda k=k, z=z: bs.x[k] + cfg.pregrasp * z
            down[g] = lambda k=k: bs.x[k]
        yield from self.glide(self.uniform(cfg.approach_s), pos=pre, turn=turn)
        yield from self.glide(cfg.descend_s, pos=down)
        for g, (k, _) in grips.items():
            self.grasp[g] = k

    def release(self, grippers: list[int]) -> Iterator[GripperTargets]:
        """Let go, back off along the approach axis, return to the park pose."""
        bs, cfg = self.bs, self.cfg
        for g in grippers:
            self.grasp[g] = -1
        yield from self.glide(
            cfg.descend_s,
            pos={g: bs.gripper_pos[g] + cfg.pregrasp * bs.gripper_rot[g][:, 2] for g in grippers},
        )
        park_pos, park_rot = park_poses(bs.n_grippers, cfg)
        yield from self.glide(
            cfg.park_s,
            pos={g: park_pos[g] for g in grippers},
            turn={g: matrix_rotvec(park_rot[g] @ bs.gripper_rot[g].T) for g in grippers},
        )

    def reach(self, center: np.ndarray, direction: np.ndarray, want: float, pad: float) -> float:
        """Largest half-separation <= ``want`` keeping center +- t*direction inside the domain (xy)."""
        lo, hi = self.bs.box_lo[:2] + pad, self.bs.box_hi[:2] - pad
        t = want
        for a in range(2):
            if abs(direction[a]) > 1e-9:
                t = min(t, (hi[a] - center[a]) / abs(direction[a]), (center[a] - lo[a]) / abs(direction[a]))
        return max(t, 0.0)

    def recentered(self, center: np.ndarray) -> np.ndarray:
        """``center`` moved part of the way back towards the domain centre (xy), to undo drift."""
        out = np.array(center, dtype=np.float64)
        out[:2] *= 1.0 - self.uniform(self.cfg.recenter)
        return out


def opposite_nodes(bs: BandSim, direction: np.ndarray) -> tuple[int, int]:
    """The nodes furthest along +direction and -direction."""
    proj = (bs.x - bs.x.mean(axis=0)) @ direction
    return int(np.argmax(proj)), int(np.argmin(proj))


def assign_grippers(bs: BandSim, a: int, b: int, cfg: ActionConfig) -> tuple[int, int]:
    """Nodes (for gripper 0, gripper 1): each takes the node nearer its park side, so arms never cross."""
    park, _ = park_poses(bs.n_grippers, cfg)
    cost = np.linalg.norm(bs.x[a, :2] - park[0, :2]) + np.linalg.norm(bs.x[b, :2] - park[1, :2])
    swap = np.linalg.norm(bs.x[b, :2] - park[0, :2]) + np.linalg.norm(bs.x[a, :2] - park[1, :2])
    return (a, b) if cost <= swap else (b, a)


def settle(
    bs: BandSim, rng: np.random.Generator, cfg: ActionConfig = ActionConfig(), seconds: float | None = None
) -> Iterator[GripperTargets]:
    """SETTLE: everything let go and parked; the band relaxes under gravity on the table."""
    m = Motion(bs, ActionKind.SETTLE, cfg, rng)
    attached = [g for g in range(bs.n_grippers) if bs.grasp[g] >= 0]
    if attached:
        yield from m.release(attached)
    yield from m.hold(m.uniform(cfg.settle_s) if seconds is None else seconds)


def elongate(
    bs: BandSim,
    rng: np.random.Generator,
    cfg: ActionConfig = ActionConfig(),
    stretch: float | None = None,
    heading: float | None = None,
) -> Iterator[GripperTargets]:
    """ELONGATE: side grasps on opposite nodes, pull apart horizontally, hold, put back, release."""
    m = Motion(bs, ActionKind.ELONGATE, cfg, rng)
    heading = rng.uniform(0.0, 2.0 * np.pi) if heading is None else heading
    d = np.array([np.cos(heading), np.sin(heading), 0.0])
    k0, k1 = assign_grippers(bs, *opposite_nodes(bs, d), cfg)
    yield from m.approach({0: (k0, "side"), 1: (k1, "side")})
    a, b = bs.x[k0].copy(), bs.x[k1].copy()
    d = b - a
    d[2] = 0.0
    rest_sep = float(np.linalg.norm(d))
    d /= rest_sep
    center = m.recentered(0.5 * (a + b))
    s = m.uniform(cfg.elongate_stretch) if stretch is None else stretch
    # A taut ring is two strands between the grasps: its length is about twice their separation.
    half = m.reach(center, d, 0.5 * max(rest_sep, s * bs.band.rest_length / 2.0 - 0.03), pad=1.1 * bs.r0)
    lift = np.array([0.0, 0.0, m.uniform(cfg.elongate_lift)])
    pulled = {0: center - half * d + lift, 1: center + half * d + lift}
    yield from m.glide(m.uniform(cfg.elongate_pull_s), pos=pulled)
    yield from m.hold(m.uniform(cfg.hold_s))
    back = m.recentered(center)
    yield from m.glide(
        m.uniform(cfg.return_s),
        pos={0: back - 0.5 * rest_sep * d + [0, 0, 0.003], 1: back + 0.5 * rest_sep * d + [0, 0, 0.003]},
    )
    yield from m.release([0, 1])


def bend(
    bs: BandSim,
    rng: np.random.Generator,
    cfg: ActionConfig = ActionConfig(),
    fold: bool | None = None,
    gripper: int | None = None,
) -> Iterator[GripperTargets]:
    """BEND with one gripper from above: lift a part and carry it across the ring (fold), or drag it
    along the table."""
    m = Motion(bs, ActionKind.BEND, cfg, rng)
    g = int(rng.integers(bs.n_grippers)) if gripper is None else gripper
    fold = bool(rng.uniform() < cfg.fold_prob) if fold is None else fold
    k = int(rng.integers(bs.n))
    yield from m.approach({g: (k, "top")})
    start = bs.x[k].copy()
    centroid = bs.x.mean(axis=0)
    if fold:
        u = centroid - start
        u[2] = 0.0
        u /= np.linalg.norm(u)
        far = start + 2.0 * np.dot(centroid - start, u) * u  # the opposite side of the ring
        lifted = start + up(m.uniform(cfg.fold_lift)) + 0.02 * u
        yield from m.glide(m.uniform(cfg.lift_s), pos={g: lifted})
        height = m.uniform(cfg.fold_height)
        across = start + m.uniform(cfg.fold_reach) * (far - start)
        across[2] = bs.r0 + height
        tilt = np.radians(m.uniform(cfg.fold_tilt_deg)) * np.cross([0.0, 0.0, 1.0], u)
        yield from m.glide(m.uniform(cfg.bend_s), pos={g: across}, turn={g: tilt})
        yield from m.hold(m.uniform(cfg.hold_s))
        # Carried back and put down where it was picked up: letting go in the air would drop it
        # faster than a frame's worth of motion allows, and putting it down on the ring's own
        # body would press the held segment into it.
        yield from m.glide(m.uniform(cfg.bend_s), pos={g: lifted}, turn={g: -tilt})
        yield from m.glide(m.uniform(cfg.lift_s), pos={g: start + up(0.003)})
    else:
        # Drag towards the domain centre when off-centre, otherwise any way.
        u = -centroid.copy()
        u[2] = 0.0
        off = np.linalg.norm(u)
        u = u / off if off > 0.04 else np.array([*rng.normal(size=2), 0.0])
        u /= np.linalg.norm(u)
        turn = rng.uniform(-0.6, 0.6)
        c, s = np.cos(turn), np.sin(turn)
        u = np.array([c * u[0] - s * u[1], s * u[0] + c * u[1], 0.0])
        dist = m.uniform(cfg.drag_dist)
        end = start + dist * u + up(0.004)
        yield from m.glide(m.uniform(cfg.bend_s), pos={g: end})
        yield from m.hold(m.uniform(cfg.hold_s))
    yield from m.release([g])


def twist(
    bs: BandSim,
    rng: np.random.Generator,
    cfg: ActionConfig = ActionConfig(),
    angle_deg: float | None = None,
    press: bool | None = None,
) -> Iterator[GripperTargets]:
    """TWIST: side grasps on opposite nodes, lift, roll one gripper ~180 deg about its approach axis
    (a figure-8 whose lobes cross over each other), maybe press the crossing into contact, hold,
    untwist, put down, release.

    The press draws the grippers apart: the half-twisted strands then wrap tightly around each other
    and squeeze together at the crossing. Without it the grippers stay close enough that the lobes
    bow apart and the crossing has a gap. (Pushing the grippers together instead crumples the lobes
    into sharp bends before their crossing touches.) ``press`` None draws it with ``press_prob``.
    The ring is always untwisted before it is let go: the rod has no torsional stiffness, so a
    released figure-8 would not spring back the way a real O-ring does.
    """
    m = Motion(bs, ActionKind.TWIST, cfg, rng)
    heading = rng.uniform(0.0, 2.0 * np.pi)
    d = np.array([np.cos(heading), np.sin(heading), 0.0])
    k0, k1 = assign_grippers(bs, *opposite_nodes(bs, d), cfg)
    yield from m.approach({0: (k0, "side"), 1: (k1, "side")})
    a, b = bs.x[k0].copy(), bs.x[k1].copy()
    d = b - a
    d[2] = 0.0
    rest_sep = float(np.linalg.norm(d))
    d /= rest_sep
    center = m.recentered(0.5 * (a + b))
    center[2] = m.uniform(cfg.twist_height)
    half = 0.5 * m.uniform(cfg.twist_sep)
    yield from m.glide(m.uniform(cfg.lift_s), pos={0: center - half * d, 1: center + half * d})
    if angle_deg is None:
        angle_deg = m.uniform(cfg.twist_angle_deg) * (1.0 if rng.uniform() < 0.5 else -1.0)
    press = bool(rng.uniform() < cfg.press_prob) if press is None else press
    roller = int(rng.integers(2))
    roll = np.radians(angle_deg) * bs.gripper_rot[roller][:, 2]
    twist_s = m.uniform(cfg.twist_s)
    yield from m.glide(twist_s, turn={roller: roll})
    if press:
        ph = 0.5 * m.uniform(cfg.press_sep)
        yield from m.glide(m.uniform(cfg.press_s), pos={0: center - ph * d, 1: center + ph * d})
        yield from m.hold(m.uniform(cfg.press_hold_s))
        yield from m.glide(m.uniform(cfg.press_s), pos={0: center - half * d, 1: center + half * d})
    else:
        yield from m.hold(m.uniform(cfg.hold_s))
    back = m.recentered(center)
    back[2] = bs.r0 + 0.003
    down = {0: back - 0.5 * rest_sep * d, 1: back + 0.5 * rest_sep * d}
    if rng.uniform() < 0.5:  # untwist in the air, then put down
        yield from m.glide(twist_s, turn={roller: -roll})
        yield from m.glide(m.uniform(cfg.return_s), pos=down)
    else:  # untwist while putting down
        yield from m.glide(max(twist_s, cfg.return_s[1]), pos=down, turn={roller: -roll})
    yield from m.release([0, 1])


MANIPULATIONS = {ActionKind.ELONGATE: elongate, ActionKind.BEND: bend, ActionKind.TWIST: twist}


def episode(
    bs: BandSim, rng: np.random.Generator, cfg: ActionConfig = ActionConfig()
) -> Iterator[GripperTargets]:
    """Endless chain: a settle, then manipulations chosen by deficit to the target shares, each
    followed by a settle. A twist always presses while the share of contact frames is below
    ``contact_share`` (so even the two or three twists of one sequence give contact), otherwise
    with ``press_prob``."""
    counts = np.zeros(len(ActionKind))
    contact_frames = 0
    kinds = list(MANIPULATIONS)
    target = dict(zip(kinds, cfg.shares, strict=True))

    def run(frames: Iterator[GripperTargets]) -> Iterator[GripperTargets]:
        nonlocal contact_frames
        for t in frames:
            counts[t.kind] += 1
            yield t  # the simulator steps this frame before we resume
            contact_frames += bs.contacts() > 0

    yield from run(settle(bs, rng, cfg, seconds=0.5))
    while True:
        # The kind furthest below its share, ties broken at random: shares stay close to target
        # even over the ~12 manipulations of one 2000-frame sequence.
        share = counts / counts.sum()
        deficit = np.array([target[k] - share[k] for k in kinds]) + rng.uniform(0.0, 0.05, len(kinds))
        kind = kinds[int(np.argmax(deficit))]
        kwargs = {}
        if kind == ActionKind.TWIST:
            below = contact_frames < cfg.contact_share * counts.sum()
            kwargs["press"] = below or bool(rng.uniform() < cfg.press_prob)
        yield from run(MANIPULATIONS[kind](bs, rng, cfg, **kwargs))
        yield from run(settle(bs, rng, cfg))
