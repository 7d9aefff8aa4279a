"""The rubber O-ring as a closed discrete elastic rod, stepped at 30 Hz under two virtual grippers.

Integration is projective dynamics (Bouaziz et al. 2014): each substep is one implicit-Euler solve
by local/global iterations. The local step projects every edge onto its rest length and every
discrete curvature onto the rest ring's curvature; the global step is a constant 48 x 48 linear
system (factored once per set of grasped nodes), so the stiff rubber is unconditionally stable at a
few substeps per frame. Contacts (table, model-domain walls, tube-tube) are position projections
interleaved with those iterations. Radii follow the incompressible thinning law of ``band.py``.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from parco.model.data.actions import (
    ActionConfig,
    GripperTargets,
    episode,
    matrix_rotvec,
    park_poses,
    rotvec_matrix,
)
from parco.model.data.band import DEFAULT_BAND, BandSpec, thinned_radius
from parco.core.frames import DEFAULT_FRAME

__all__ = [
    "BandSim",
    "SequenceState",
    "SimConfig",
    "count_contacts",
    "node_stretch",
    "projected_crossings",
    "run_actions",
    "simulate_sequence",
]


@dataclass(frozen=True)
class SimConfig:
    """Physical parameters of the band, the table and the integrator (SI units)."""

    fps: float = 30.0
    """Recorded frames per second."""
    substeps: int = 4
    """Implicit-Euler substeps per frame."""
    iterations: int = 6
    """Projective-dynamics local/global iterations per substep."""
    collision_passes: int = 8
    """At most this many Jacobi contact passes after the last iteration of a substep (until resolved)."""
    density: float = 1200.0
    """Rubber density (kg/m^3); with the rest tube this makes a ~1.1 kg ring."""
    stretch_stiffness: float = 600.0
    """Axial stiffness EA (N). Soft enough that grippers can stretch it to ~1.6 locally."""
    bend_stiffness: float = 0.06
    """Bending stiffness EI (N m^2); bending length (EI / weight per length)^(1/3) ~ 14 cm."""
    curvature_softening: float = 0.25
    """Smoothing of the rest-curvature projection near a straight segment, fraction of rest curvature."""
    gravity: float = 9.81
    """Gravitational acceleration (m/s^2), along -z."""
    air_damping: float = 1.5
    """Velocity damping (1/s) everywhere."""
    table_friction: float = 1.2
    """Coulomb friction coefficient of rubber on the table (position-level, gravity normal force)."""
    squish: float = 0.1
    """Tubes pressed together may overlap down to (r_a + r_b) * (1 - squish) centre distance."""
    contact_softness: float = 0.3
    """Fraction of an overlap below r_a + r_b undone per contact pass: touching rubber resists
    squishing elastically, so only a press pushes it towards the hard (1 - squish) bound."""
    neighbour_arc: float = 2.5
    """Node pairs closer than this many rest tube radii along the ring never collide (same tube)."""
    grasp_halfwidth: int = 2
    """A gripper holds its grasped node and this many neighbours on each side rigidly."""
    domain_margin: float = 0.02
    """Every band point stays this far (m) inside the model domain of ``DEFAULT_FRAME``."""


@dataclass
class SequenceState:
    """One simulated sequence, per frame."""

    nodes: np.ndarray
    """(F, N, 3) float32 centerline nodes, world meters."""
    radii: np.ndarray
    """(F, N) float32 tube radius per node, meters (thinning law applied)."""
    gripper_pos: np.ndarray
    """(F, G, 3) float32 gripper positions: the grasped centerline node while attached."""
    gripper_rot: np.ndarray
    """(F, G, 3, 3) float32 gripper rotations, columns = local x, y (closing), z (approach) in world."""
    gripper_active: np.ndarray
    """(F, G) bool, attached to the band this frame."""
    action: np.ndarray
    """(F,) int8 ``ActionKind`` being executed."""
    contacts: np.ndarray
    """(F,) int8 number of distinct self-contact regions (genus 2 when > 0)."""


def non_neighbour_pairs(n: int, min_index_gap: int) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i < j) whose cyclic index distance is at least ``min_index_gap``."""
    i, j = np.triu_indices(n, k=1)
    gap = np.minimum(j - i, n - (j - i))
    keep = gap >= min_index_gap
    return i[keep], j[keep]


def min_index_gap(band: BandSpec, sim: SimConfig) -> int:
    """Smallest cyclic index distance whose rest arc exceeds ``neighbour_arc`` tube radii."""
    arc = band.rest_length / band.n_nodes
    return int(np.floor(sim.neighbour_arc * band.tube_radius / arc)) + 1


def node_stretch(nodes: np.ndarray, rest_edge: float) -> np.ndarray:
    """(..., N) mean length of a node's two edges over the rest edge length (closed ring)."""
    edge = np.linalg.norm(np.roll(nodes, -1, axis=-2) - nodes, axis=-1)  # (..., N) edge i -> i+1
    return 0.5 * (edge + np.roll(edge, 1, axis=-1)) / rest_edge


def count_contacts(nodes: np.ndarray, radii: np.ndarray, pi: np.ndarray, pj: np.ndarray) -> int:
    """Distinct self-contact regions: connected groups of non-neighbour pairs (pi, pj) whose centre
    distance is below r_a + r_b. Two pairs are in one group when both their ends are within two nodes
    along the ring (so a patch with a one-pair gap stays one region)."""
    d = np.linalg.norm(nodes[pi] - nodes[pj], axis=-1)
    hit = np.flatnonzero(d < radii[pi] + radii[pj])
    if len(hit) == 0:
        return 0
    a, b, n = pi[hit], pj[hit], len(nodes)

    def near(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        g = np.abs(u[:, None] - v[None, :])
        return np.minimum(g, n - g) <= 2

    adj = (near(a, a) & near(b, b)) | (near(a, b) & near(b, a))  # (P, P) pairs are unordered
    return int(connected_components(csr_matrix(adj), directed=False)[0])


def projected_crossings(nodes: np.ndarray) -> int:
    """Self-crossings of the closed centerline projected onto its best-fit (least-squares) plane."""
    p = nodes - nodes.mean(axis=0)
    basis = np.linalg.svd(p, full_matrices=False)[2][:2]  # (2, 3) the two largest principal axes
    q = p @ basis.T  # (N, 2)
    a, b = q, np.roll(q, -1, axis=0)  # segment k: a[k] -> b[k]
    n = len(q)
    i, j = np.triu_indices(n, k=2)
    keep = (j - i) < n - 1  # segments sharing a vertex never count
    i, j = i[keep], j[keep]

    def orient(p0, p1, p2):  # sign of the turn p0 -> p1 -> p2
        u, v = p1 - p0, p2 - p0
        return np.sign(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])

    o1, o2 = orient(a[i], b[i], a[j]), orient(a[i], b[i], b[j])
    o3, o4 = orient(a[j], b[j], a[i]), orient(a[j], b[j], b[i])
    return int(np.count_nonzero((o1 * o2 < 0) & (o3 * o4 < 0)))


class BandSim:
    """State and stepping of one band with G grippers. Actions read ``x`` and the gripper poses."""

    def __init__(
        self,
        band: BandSpec = DEFAULT_BAND,
        sim: SimConfig = SimConfig(),
        center: tuple[float, float] = (0.0, 0.0),
        phase: float = 0.0,
        grippers: tuple[np.ndarray, np.ndarray] | None = None,
    ):
        """The rest ring flat on the table around ``center`` (xy), node 0 at angle ``phase``; the
        grippers start at the poses ``grippers`` ((G, 3) positions, (G, 3, 3) rotations), parked
        by default."""
        self.band, self.cfg = band, sim
        n = band.n_nodes
        self.n = n
        self.r0 = band.tube_radius
        self.rest_edge = band.rest_edge
        self.h = 1.0 / (sim.fps * sim.substeps)
        self.mass = sim.density * np.pi * self.r0**2 * band.rest_length / n  # per node (kg)

        rest = band.rest_nodes(center=(0.0, 0.0, self.r0))
        c, s = np.cos(phase), np.sin(phase)
        rest = rest @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        rest[:, :2] += np.asarray(center)
        self.x = rest  # (N, 3) positions, meters
        self.v = np.zeros_like(rest)  # (N, 3) velocities

        idx = np.arange(n)
        self.nxt, self.prv = (idx + 1) % n, (idx - 1) % n
        lap = np.roll(rest, 1, axis=0) + np.roll(rest, -1, axis=0) - 2.0 * rest
        self.rest_curv = float(np.linalg.norm(lap, axis=1).mean())  # |Laplacian| of the rest ring (m)
        self.w_stretch = sim.stretch_stiffness / self.rest_edge
        self.w_bend = sim.bend_stiffness / self.rest_edge**3
        self.w_inertia = self.mass / self.h**2
        edge_op = np.roll(np.eye(n), 1, axis=1) - np.eye(n)  # (N, N) rows: x_{i+1} - x_i
        lap_op = np.roll(np.eye(n), 1, axis=1) + np.roll(np.eye(n), -1, axis=1) - 2.0 * np.eye(n)
        self.system = (
            self.w_inertia * np.eye(n)
            + self.w_stretch * edge_op.T @ edge_op
            + self.w_bend * lap_op.T @ lap_op
        )  # (N, N) global-step matrix
        self._solvers: dict[tuple[int, ...], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}

        self.pair_i, self.pair_j = non_neighbour_pairs(n, min_index_gap(band, sim))
        lo = np.asarray(DEFAULT_FRAME.center) - DEFAULT_FRAME.scale * DEFAULT_FRAME.half_extent
        hi = np.asarray(DEFAULT_FRAME.center) + DEFAULT_FRAME.scale * DEFAULT_FRAME.half_extent
        self.box_lo, self.box_hi = lo + sim.domain_margin, hi - sim.domain_margin  # (3,) each

        pos, rot = park_poses() if grippers is None else (np.array(grippers[0]), np.array(grippers[1]))
        n_grippers = len(pos)
        self.n_grippers = n_grippers
        self.gripper_pos = pos  # (G, 3)
        self.gripper_rot = rot  # (G, 3, 3)
        self.grasp = np.full(n_grippers, -1)  # grasped node per gripper, -1 = free
        self._held: list[np.ndarray | None] = [None] * n_grippers  # node indices held by each gripper
        self._local: list[np.ndarray | None] = [None] * n_grippers  # (k, 3) their gripper-frame offsets

    # ----------------------------------------------------------------- band quantities
    def stretch(self, x: np.ndarray | None = None) -> np.ndarray:
        """(N,) per-node stretch (mean adjacent edge length / rest edge); ``node_stretch`` for one ring."""
        x = self.x if x is None else x
        e = x[self.nxt] - x
        le = np.sqrt(np.einsum("nk,nk->n", e, e))
        return 0.5 * (le + le[self.prv]) / self.rest_edge

    def radii(self, x: np.ndarray | None = None) -> np.ndarray:
        """(N,) tube radii by the thinning law."""
        return thinned_radius(self.stretch(x), self.r0)

    def contacts(self) -> int:
        return count_contacts(self.x, self.radii(), self.pair_i, self.pair_j)

    def tangent(self, k: int) -> np.ndarray:
        """Unit centerline tangent at node ``k``."""
        t = self.x[self.nxt[k]] - self.x[self.prv[k]]
        return t / np.linalg.norm(t)

    def held_nodes(self, k: int) -> np.ndarray:
        hw = self.cfg.grasp_halfwidth
        return (k + np.arange(-hw, hw + 1)) % self.n

    # ----------------------------------------------------------------- grasping
    def _attach(self, g: int, k: int) -> None:
        held = self.held_nodes(k)
        self._held[g] = held
        self.gripper_pos[g] = self.x[k]  # the grasp point is the node itself (the pose convention)
        # Offsets relative to the gripper's actual pose, so a grasp never moves the band.
        self._local[g] = (self.x[held] - self.gripper_pos[g]) @ self.gripper_rot[g]
        self.grasp[g] = k

    def _release(self, g: int) -> None:
        self._held[g], self._local[g] = None, None
        self.grasp[g] = -1

    def _clamp_gripper(self, g: int, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """Shift an attached gripper so its rigid segment stays above the table and inside the domain."""
        seg = pos + self._local[g] @ rot.T  # (k, 3)
        r = 1.05 * self.r0
        lo = np.array([self.box_lo[0] + r, self.box_lo[1] + r, r + 1e-4])
        hi = self.box_hi - r
        shift = np.maximum(0.0, lo - seg.min(axis=0)) - np.maximum(0.0, seg.max(axis=0) - hi)
        return pos + shift

    def _solver(self, fixed: np.ndarray):
        key = tuple(fixed.tolist())
        if key not in self._solvers:
            free = np.setdiff1d(np.arange(self.n), fixed)
            a_ff = self.system[np.ix_(free, free)]
            a_fk = self.system[np.ix_(free, fixed)]
            self._solvers[key] = (free, fixed, np.linalg.inv(a_ff), a_fk)
        return self._solvers[key]

    # ----------------------------------------------------------------- contacts
    def _bounds(self, r: np.ndarray, movable: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) lower and upper limits of each node: table and domain walls, minus its radius."""
        lo = self.box_lo[None, :] + r[:, None]
        lo[:, 2] = np.maximum(r, lo[:, 2])  # the table (z = 0) lies inside the domain
        hi = self.box_hi[None, :] - r[:, None]
        lo[~movable], hi[~movable] = -np.inf, np.inf
        return lo, hi

    def _project(self, x: np.ndarray, r: np.ndarray, bounds: tuple, cand: tuple, soft: bool) -> float:
        """One Jacobi pass of tube-tube contact, then table and domain walls, in place; returns the
        largest tube-tube violation of the hard bound found before the pass."""
        ci, cj, wi, wj = cand
        worst = 0.0
        if len(ci):
            d = x[cj] - x[ci]  # (P, 3)
            dist = np.sqrt(np.einsum("pk,pk->p", d, d))
            touch = r[ci] + r[cj]
            hard = touch * (1.0 - self.cfg.squish)
            depth = np.maximum(hard - dist, 0.0)
            worst = float(depth.max())
            if soft:
                depth = np.maximum(depth, self.cfg.contact_softness * (touch - dist))
            act = depth > 0.0
            if np.any(act):
                d, dist, depth = d[act], dist[act], depth[act]
                a, b, wa, wb = ci[act], cj[act], wi[act], wj[act]
                corr = d * (depth / np.maximum(dist, 1e-9))[:, None]  # (P, 3) push b away from a
                n = self.n
                count = np.bincount(a, minlength=n) + np.bincount(b, minlength=n)
                delta = np.zeros((n, 3))
                for k in range(3):
                    delta[:, k] = np.bincount(b, wb * corr[:, k], minlength=n) - np.bincount(
                        a, wa * corr[:, k], minlength=n
                    )
                x += delta / np.maximum(count, 1)[:, None]
        np.clip(x, bounds[0], bounds[1], out=x)
        return worst

    def _candidates(self, x: np.ndarray, r: np.ndarray, inv_mass: np.ndarray) -> tuple:
        """Non-neighbour pairs near enough to touch within a substep (broad phase)."""
        d = x[self.pair_j] - x[self.pair_i]
        dist2 = np.einsum("pk,pk->p", d, d)
        reach = r[self.pair_i] + r[self.pair_j] + 0.01
        near = dist2 < reach * reach
        ci, cj = self.pair_i[near], self.pair_j[near]
        wi, wj = inv_mass[ci], inv_mass[cj]
        tot = wi + wj
        ok = tot > 0
        ci, cj, wi, wj, tot = ci[ok], cj[ok], wi[ok], wj[ok], tot[ok]
        return ci, cj, wi / tot, wj / tot

    # ----------------------------------------------------------------- stepping
    def step(self, targets: GripperTargets) -> None:
        """Advance one frame while the grippers move (smoothly) to ``targets``."""
        cfg = self.cfg
        for g in range(self.n_grippers):
            want = int(targets.grasp[g])
            if want != self.grasp[g]:
                if self.grasp[g] >= 0:
                    self._release(g)
                if want >= 0:
                    self._attach(g, want)
        p0, r0 = self.gripper_pos.copy(), self.gripper_rot.copy()
        p1 = np.asarray(targets.pos, dtype=np.float64).copy()
        w = np.zeros((self.n_grippers, 3))
        for g in range(self.n_grippers):
            w[g] = matrix_rotvec(np.asarray(targets.rot[g]) @ r0[g].T)
            if self.grasp[g] >= 0:
                p1[g] = self._clamp_gripper(g, p1[g], rotvec_matrix(w[g]) @ r0[g])

        held = [g for g in range(self.n_grippers) if self.grasp[g] >= 0]
        fixed = np.sort(np.concatenate([self._held[g] for g in held])) if held else np.zeros(0, dtype=int)
        free, fixed, inv_ff, a_fk = self._solver(fixed)
        movable = np.ones(self.n, dtype=bool)
        movable[fixed] = False
        inv_mass = movable.astype(np.float64)
        gvec = np.array([0.0, 0.0, -cfg.gravity])
        h = self.h
        nxt, prv = self.nxt, self.prv
        slip = cfg.table_friction * cfg.gravity * h * h  # friction force cap as a displacement

        for sub in range(cfg.substeps):
            t = (sub + 1) / cfg.substeps
            x_prev = self.x
            x = x_prev + h * self.v + h * h * gvec
            for g in held:
                rg = rotvec_matrix(t * w[g]) @ r0[g]
                x[self._held[g]] = p0[g] + t * (p1[g] - p0[g]) + self._local[g] @ rg.T
            y = x.copy()
            r = self.radii(x_prev)
            cand = self._candidates(x_prev, r, inv_mass)
            bounds = self._bounds(r, movable)
            x_fixed = x[fixed]
            for _ in range(cfg.iterations):
                e = x[nxt] - x  # (N, 3) edges i -> i+1
                le = np.sqrt(np.einsum("nk,nk->n", e, e))
                p_s = e * (self.rest_edge / le)[:, None]
                lap = x[prv] + x[nxt] - 2.0 * x
                lm2 = np.einsum("nk,nk->n", lap, lap)
                target = self.rest_curv * 0.5 * (le + le[prv]) / self.rest_edge
                p_b = lap * (target / np.sqrt(lm2 + (cfg.curvature_softening * target) ** 2))[:, None]
                rhs = (
                    self.w_inertia * y
                    + self.w_stretch * (p_s[prv] - p_s)
                    + self.w_bend * (p_b[prv] + p_b[nxt] - 2.0 * p_b)
                )
                x[free] = inv_ff @ (rhs[free] - a_fk @ x_fixed)
                self._project(x, r, bounds, cand, soft=True)
            # Coulomb friction with the table, normal force = weight (elastic forces taken explicitly):
            # a node's slide this substep shrinks by mu g h^2, and one that would slide less sticks.
            on_table = movable & (x[:, 2] <= r + 1e-4)
            if np.any(on_table):
                dxy = x[on_table, :2] - x_prev[on_table, :2]
                mag = np.sqrt(np.einsum("nk,nk->n", dxy, dxy))
                keep = np.maximum(0.0, 1.0 - slip / np.maximum(mag, 1e-12))
                x[on_table, :2] = x_prev[on_table, :2] + dxy * keep[:, None]
            # Settle the hard bounds with radii of the final shape; the last pass finds nothing to do.
            for _ in range(cfg.collision_passes):
                r = self.radii(x)
                if self._project(x, r, self._bounds(r, movable), cand, soft=False) < 1e-6:
                    break
            self.v = (x - x_prev) / h * np.exp(-cfg.air_damping * h)
            self.v[~movable] = 0.0
            self.x = x

        self.gripper_pos = p1
        self.gripper_rot = np.stack([rotvec_matrix(w[g]) @ r0[g] for g in range(self.n_grippers)])


def run_actions(bs: BandSim, actions: Iterator[GripperTargets], n_frames: int) -> SequenceState:
    """Step ``bs`` through up to ``n_frames`` frames of ``actions`` and record them."""
    n, g = bs.n, bs.n_grippers
    out = SequenceState(
        nodes=np.zeros((n_frames, n, 3), np.float32),
        radii=np.zeros((n_frames, n), np.float32),
        gripper_pos=np.zeros((n_frames, g, 3), np.float32),
        gripper_rot=np.zeros((n_frames, g, 3, 3), np.float32),
        gripper_active=np.zeros((n_frames, g), bool),
        action=np.zeros(n_frames, np.int8),
        contacts=np.zeros(n_frames, np.int8),
    )
    f = 0
    for targets in actions:
        if f == n_frames:
            break
        bs.step(targets)
        nodes = bs.x.astype(np.float32)
        out.nodes[f] = nodes
        # Radii from the stored float32 nodes so the thinning law holds exactly on what is saved.
        out.radii[f] = bs.radii(nodes.astype(np.float64)).astype(np.float32)
        out.gripper_pos[f] = bs.gripper_pos
        out.gripper_rot[f] = bs.gripper_rot
        out.gripper_active[f] = bs.grasp >= 0
        out.action[f] = int(targets.kind)
        out.contacts[f] = count_contacts(
            nodes.astype(np.float64), out.radii[f].astype(np.float64), bs.pair_i, bs.pair_j
        )
        f += 1
    if f < n_frames:
        out = SequenceState(**{k: v[:f] for k, v in vars(out).items()})
    return out


def simulate_sequence(
    n_frames: int,
    seed: int,
    band: BandSpec = DEFAULT_BAND,
    sim: SimConfig = SimConfig(),
    actions: ActionConfig = ActionConfig(),
) -> SequenceState:
    """A continuous episode of random manipulation actions, starting from the settled rest ring."""
    rng = np.random.default_rng(seed)
    center = rng.uniform(-0.03, 0.03, size=2)
    phase = float(rng.uniform(0.0, 2.0 * np.pi))
    bs = BandSim(
        band, sim, center=(float(center[0]), float(center[1])), phase=phase, grippers=park_poses(2, actions)
    )
    return run_actions(bs, episode(bs, rng, actions), n_frames)
