import numpy as np
import pytest
from parco.core.frames import DEFAULT_FRAME
from parco.model.data import actions as A
from parco.model.data.actions import ActionConfig, ActionKind
from parco.model.data.band import DEFAULT_BAND, thinned_radius
from parco.model.data.simulator import (
    BandSim,
    SimConfig,
    count_contacts,
    node_stretch,
    projected_crossings,
    run_actions,
    simulate_sequence,
)

SIM = SimConfig()


@pytest.fixture(scope="module")
def seq():
    # Long enough for one of each manipulation (each ~8 s) plus the settles between them.
    return simulate_sequence(1000, seed=3)


@pytest.fixture(scope="module")
def pairs():
    bs = BandSim()
    return bs.pair_i, bs.pair_j


def forced(action, frames: int = 600, **kwargs):
    """A rest ring, a short settle, one forced action, a settle; recorded."""
    bs = BandSim()
    rng = np.random.default_rng(0)

    def chain():
        yield from A.settle(bs, rng, seconds=0.2)
        yield from action(bs, rng, **kwargs)
        yield from A.settle(bs, rng, seconds=1.0)

    return run_actions(bs, chain(), frames)


@pytest.fixture(scope="module")
def twisted():
    cfg = ActionConfig(twist_sep=(0.12, 0.12), twist_height=(0.13, 0.13))
    return forced(A.twist, cfg=cfg, angle_deg=180.0, press=False)


@pytest.fixture(scope="module")
def pressed():
    return forced(A.twist, angle_deg=-175.0, press=True)


def test_shapes_dtypes_and_finite(seq):
    f, n, g = len(seq.nodes), DEFAULT_BAND.n_nodes, 2
    assert f == 1000
    assert seq.nodes.shape == (f, n, 3) and seq.nodes.dtype == np.float32
    assert seq.radii.shape == (f, n) and seq.radii.dtype == np.float32
    assert seq.gripper_pos.shape == (f, g, 3) and seq.gripper_rot.shape == (f, g, 3, 3)
    assert seq.gripper_active.shape == (f, g) and seq.gripper_active.dtype == bool
    assert seq.action.dtype == np.int8 and seq.contacts.dtype == np.int8
    for a in (seq.nodes, seq.radii, seq.gripper_pos, seq.gripper_rot):
        assert np.all(np.isfinite(a))


def test_starts_from_the_settled_rest_ring(seq):
    first = seq.nodes[0].astype(np.float64)
    center = first.mean(axis=0)
    np.testing.assert_allclose(
        np.linalg.norm(first[:, :2] - center[:2], axis=1), DEFAULT_BAND.centerline_radius, atol=1e-4
    )
    np.testing.assert_allclose(first[:, 2], DEFAULT_BAND.tube_radius, atol=1e-4)


def test_deterministic_and_seed_dependent():
    a, b, c = simulate_sequence(60, seed=11), simulate_sequence(60, seed=11), simulate_sequence(60, seed=12)
    for k in vars(a):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    assert not np.allclose(a.gripper_pos, c.gripper_pos, atol=1e-3)
    assert not np.allclose(a.nodes, c.nodes, atol=1e-3)


def test_no_interpenetration_outside_deliberate_contact(seq, twisted, pressed, pairs):
    pi, pj = pairs
    for st in (seq, twisted, pressed):
        n, r = st.nodes.astype(np.float64), st.radii.astype(np.float64)
        d = np.linalg.norm(n[:, pi] - n[:, pj], axis=-1)  # (F, P)
        bound = (r[:, pi] + r[:, pj]) * (1.0 - SIM.squish)
        assert (d - bound).min() >= -1e-4


def test_table_and_domain_margin(seq, twisted, pressed):
    half = DEFAULT_FRAME.scale * DEFAULT_FRAME.half_extent
    lo = np.asarray(DEFAULT_FRAME.center) - half + SIM.domain_margin
    hi = np.asarray(DEFAULT_FRAME.center) + half - SIM.domain_margin
    for st in (seq, twisted, pressed):
        n, r = st.nodes.astype(np.float64), st.radii.astype(np.float64)[..., None]
        assert (n[..., 2] - r[..., 0]).min() >= -1e-4  # the tube never dips into the table
        assert np.all(n - r >= lo - 1e-5) and np.all(n + r <= hi + 1e-5)


def test_ring_length_bounded_and_band_is_stretched(seq):
    n = seq.nodes.astype(np.float64)
    length = np.linalg.norm(np.roll(n, -1, axis=1) - n, axis=-1).sum(-1) / DEFAULT_BAND.rest_length
    assert 0.95 <= length.min() and length.max() <= 1.7
    assert length[seq.action == ActionKind.ELONGATE].max() > 1.05  # the elongation really stretched it


def test_thinning_law_holds_exactly(seq):
    stretch = node_stretch(seq.nodes.astype(np.float64), DEFAULT_BAND.rest_edge)
    np.testing.assert_allclose(seq.radii, thinned_radius(stretch, DEFAULT_BAND.tube_radius), rtol=1e-6)


def test_motion_is_smooth(seq, twisted, pressed):
    for st in (seq, twisted, pressed):
        assert np.linalg.norm(np.diff(st.nodes, axis=0), axis=-1).max() < 0.02
        assert np.linalg.norm(np.diff(st.gripper_pos, axis=0), axis=-1).max() < 0.05
        rot = st.gripper_rot.astype(np.float64)
        cos = (np.einsum("fgij,fgij->fg", rot[1:], rot[:-1]) - 1.0) / 2.0  # cos of the per-frame turn
        assert np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max() < 9.0


def test_gripper_pose_convention(seq):
    rot = seq.gripper_rot.astype(np.float64)
    np.testing.assert_allclose(rot.swapaxes(-1, -2) @ rot, np.broadcast_to(np.eye(3), rot.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-5)
    for g in range(2):
        act = np.flatnonzero(seq.gripper_active[:, g])
        assert len(act) > 0
        # While attached, the gripper sits on a centerline node.
        d = np.linalg.norm(seq.nodes[act] - seq.gripper_pos[act, g][:, None], axis=-1).min(axis=1)
        assert d.max() < 1e-5
        # At each grasp the approach axis is world up (top grasp) or horizontal (side grasp), and the
        # closing direction is perpendicular to the band.
        starts = act[np.flatnonzero(np.diff(np.r_[-2, act]) > 1)]
        for f in starts:
            z, y = rot[f, g][:, 2], rot[f, g][:, 1]
            assert abs(z[2]) > 0.999 or abs(z[2]) < 1e-3
            k = int(np.argmin(np.linalg.norm(seq.nodes[f] - seq.gripper_pos[f, g], axis=-1)))
            t = seq.nodes[f, (k + 1) % 48] - seq.nodes[f, k - 1]
            assert abs(np.dot(y, t / np.linalg.norm(t))) < 0.1
    # Not attached and not mid-action: parked above the domain.
    idle = ~seq.gripper_active.any(axis=1) & (seq.action == ActionKind.SETTLE)
    assert idle.sum() > 10
    top = DEFAULT_FRAME.center[2] + DEFAULT_FRAME.scale * DEFAULT_FRAME.half_extent
    assert seq.gripper_pos[idle][..., 2].min() > top


def test_action_labels_cover_all_kinds(seq):
    assert set(np.unique(seq.action).tolist()) == {int(k) for k in ActionKind}


def test_stored_contacts_match_the_definition(seq, pressed, pairs):
    for st in (seq, pressed):
        for f in range(0, len(st.nodes), 7):
            assert st.contacts[f] == count_contacts(
                st.nodes[f].astype(np.float64), st.radii[f].astype(np.float64), *pairs
            )


def test_forced_twist_makes_a_figure_eight_without_contact(twisted):
    tw = np.flatnonzero(twisted.action == ActionKind.TWIST)
    crossings = np.array([projected_crossings(twisted.nodes[f].astype(np.float64)) for f in tw])
    assert (crossings % 2 == 1).sum() > 30  # the lobes cross over each other for over a second
    assert twisted.contacts.max() == 0  # the lobes bow apart: the crossing has a gap
    # Untwisted before it was let go: back to a plain ring.
    assert projected_crossings(twisted.nodes[-1].astype(np.float64)) == 0


def test_forced_twist_with_press_makes_contact(pressed):
    tw = pressed.action == ActionKind.TWIST
    assert (pressed.contacts[tw] > 0).sum() > 30
    assert pressed.contacts[-1] == 0


def test_forced_elongate_reaches_its_stretch():
    st = forced(A.elongate, stretch=1.35, heading=0.4)
    s = node_stretch(st.nodes.astype(np.float64), DEFAULT_BAND.rest_edge)
    assert 1.3 < s.max() < 1.7
    assert st.contacts.max() == 0
    assert np.all(st.gripper_active[st.action == ActionKind.ELONGATE].sum(axis=1) != 1)  # both grasp together


@pytest.mark.parametrize("fold", [True, False])
def test_forced_bend(fold):
    st = forced(A.bend, fold=fold, gripper=0)
    bent = st.action == ActionKind.BEND
    assert st.gripper_active[bent, 0].any() and not st.gripper_active[:, 1].any()
    if fold:
        assert st.nodes[bent][..., 2].max() > 0.07  # the grasped part went up and across
    else:
        moved = np.linalg.norm(st.nodes[-1].mean(axis=0) - st.nodes[0].mean(axis=0))
        assert moved > 0.02  # dragged along the table


def test_contact_and_crossing_helpers():
    ring = DEFAULT_BAND.rest_nodes()
    assert projected_crossings(ring) == 0
    t = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    eight = np.stack([np.sin(t), np.sin(t) * np.cos(t), 0.01 * np.cos(t)], axis=1) * 0.1
    assert projected_crossings(eight) == 1
    pi, pj = BandSim().pair_i, BandSim().pair_j
    r = np.full(48, DEFAULT_BAND.tube_radius)
    assert count_contacts(ring, r, pi, pj) == 0
    squashed = ring * [1.0, 0.25, 1.0]  # the two long sides 3.75 cm apart touch along one region
    assert count_contacts(squashed, r, pi, pj) == 1
    two = squashed.copy()
    two[[10, 11, 12, 13, 14], 1] += 0.02  # lift one side apart in the middle: two separate patches
    assert count_contacts(two, r, pi, pj) == 2


def test_rotation_vector_helpers_round_trip():
    """rotvec_matrix / matrix_rotvec (scipy's Rotation): orthonormal, right-handed, inverse of each other for
    angles up to a half turn, and the identity for a zero (or vanishing) vector."""
    rng = np.random.default_rng(0)
    for scale in (1e-9, 1e-3, 1.0, 3.0):
        w = rng.normal(size=3)
        w *= scale / np.linalg.norm(w)
        r = A.rotvec_matrix(w)
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(r), 1.0)
        assert np.allclose(A.matrix_rotvec(r), w, rtol=1e-9, atol=1e-15)
    assert np.array_equal(A.rotvec_matrix(np.zeros(3)), np.eye(3))
    half = A.matrix_rotvec(A.rotvec_matrix(np.array([0.0, 0.0, np.pi])))
    assert np.isclose(np.linalg.norm(half), np.pi) and np.allclose(np.abs(half), [0.0, 0.0, np.pi])
    quarter = A.rotvec_matrix(np.array([0.0, 0.0, np.pi / 2]))
    assert np.allclose(quarter @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
