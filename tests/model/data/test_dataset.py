import dataclasses
import json

import numpy as np
import pytest
from parco.model.data.dataset import BandDataset, GenerateConfig, generate
from parco.model.data.windows import WindowConfig, WindowDataset


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "tiny"
    generate(
        out,
        GenerateConfig(sequences=2, frames=24, seed=7, surface_points=1024, workers=1, chunk=12),
        progress=False,
    )
    return out


def test_generate_writes_the_documented_format(tiny):
    meta = json.loads((tiny / "dataset.json").read_text())
    assert meta["format"] == "parco-band" and meta["version"] == 2
    assert meta["scene"]["name"] == "fixed"
    assert [s["split"] for s in meta["sequences"]] == ["train", "val"]
    assert [s["camera"] for s in meta["sequences"]] == [False, True]
    ds = BandDataset(tiny)
    seq = ds.sequences[1]
    st = seq.state
    assert st.nodes.shape == (24, 48, 3) and st.radii.shape == (24, 48)
    assert st.gripper_pos.shape == (24, 2, 3) and st.gripper_rot.shape == (24, 2, 2 + 1, 3)
    pts, nrm = seq.surface(5)
    assert pts.shape == nrm.shape == (1024, 3)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)
    # The stored cloud is on the exact surface, to float16 precision (~1e-3 model units).
    assert np.abs(seq.tube(5).sdf(pts)).max() < 3e-3
    cam = seq.camera_points(5)
    assert cam.ndim == 2 and cam.shape[1] == 3 and len(cam) > 100
    assert not ds.sequences[0].has_camera


def test_generation_is_reproducible(tiny, tmp_path):
    again = tmp_path / "again"
    generate(
        again,
        GenerateConfig(sequences=2, frames=24, seed=7, surface_points=1024, workers=2, chunk=5),
        progress=False,
    )
    a, b = BandDataset(tiny), BandDataset(again)
    for sa, sb in zip(a.sequences, b.sequences, strict=True):
        np.testing.assert_array_equal(sa.state.nodes, sb.state.nodes)
        np.testing.assert_array_equal(
            np.load(sa.directory / "surface.npy"), np.load(sb.directory / "surface.npy")
        )
    np.testing.assert_array_equal(a.sequences[1].camera_points(20), b.sequences[1].camera_points(20))


def test_missing_dataset_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="parco data generate"):
        BandDataset(tmp_path)


@pytest.mark.parametrize("observation", ["masking", "camera"])
def test_windows_are_deterministic_and_shaped(tiny, observation):
    cfg = WindowConfig(window=4, points_per_frame=128, surface_points=256, observation=observation)
    ds = WindowDataset(BandDataset(tiny), "val", cfg, seed=3)
    assert len(ds) == 24 - 3
    a, b = ds[5], ds[5]
    assert a["observations"].shape == (4, 128, 3)
    assert a["surface_points"].shape == a["surface_normals"].shape == (256, 3)
    assert a["centerline"].shape == (192, 3) and a["centerline_radii"].shape == (192,)
    assert int(a["frame"]) == 5 + 3
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    ds.epoch = 1
    if observation == "masking":
        assert not np.array_equal(ds[5]["observations"], a["observations"])
    # The target is the window's last frame, in model units inside the domain.
    assert np.all(np.abs(a["surface_points"]) < 1.6)


def test_camera_windows_need_camera_data(tiny):
    with pytest.raises(ValueError, match="camera"):
        WindowDataset(BandDataset(tiny), "train", WindowConfig(observation="camera"))


def test_symmetry_augmentation_moves_the_whole_window_consistently(tiny):
    from parco.core.tube import Tube

    base = WindowConfig(window=3, points_per_frame=128, surface_points=256)
    plain = WindowDataset(BandDataset(tiny), "train", base, seed=3)
    aug = WindowDataset(
        BandDataset(tiny), "train", dataclasses.replace(base, rotate=True, mirror=True), seed=3
    )
    a, b = plain[4], aug[4]
    # The augmentation is drawn last: the un-augmented sample is unchanged by the option existing.
    m, *_ = np.linalg.lstsq(a["surface_points"], b["surface_points"], rcond=None)
    m = m.T
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-4)  # orthogonal,
    np.testing.assert_allclose(m[2], [0, 0, 1], atol=1e-4)  # keeps the up axis,
    assert not np.allclose(m, np.eye(3), atol=1e-2)  # and actually moves the band.
    for key in ("observations", "surface_normals", "centerline"):
        np.testing.assert_allclose(b[key], a[key] @ m.T, atol=1e-4, err_msg=key)
    # Targets stay exact: the moved cloud lies on the moved band, normals are its SDF gradient.
    tube = Tube(b["centerline"].astype(np.float64), b["centerline_radii"].astype(np.float64))
    d, n = tube.sdf_and_normal(b["surface_points"].astype(np.float64))
    assert np.abs(d).max() < 3e-3
    assert np.mean(np.sum(n * b["surface_normals"], axis=1)) > 0.99
    # Deterministic per (seed, epoch, index), fresh across epochs.
    np.testing.assert_array_equal(aug[4]["surface_points"], b["surface_points"])
    aug.epoch = 1
    assert not np.allclose(aug[4]["centerline"], b["centerline"])


def test_training_augments_and_validation_does_not():
    from parco.model.config import apply_overrides, get_preset
    from parco.model.train import window_config

    cfg = apply_overrides(get_preset("cpu"), ["data.augment_rotate=true", "data.augment_mirror=true"])
    assert window_config(cfg, augment=True).rotate and window_config(cfg, augment=True).mirror
    assert not window_config(cfg).rotate and not window_config(cfg).mirror
    assert not window_config(get_preset("cpu"), augment=True).rotate


@pytest.fixture(scope="module")
def broad(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "broad"
    cfg = GenerateConfig(
        sequences=4, frames=6, seed=11, surface_points=1024, workers=1, chunk=6, scene="broad",
        camera="all", val_sequences=2, store_points=1500,
    )
    generate(out, cfg, progress=False)
    return out, cfg


def test_broad_episodes_vary_size_pose_and_camera(broad):
    from parco.model.data.camera import DepthCamera
    from parco.model.data.scenes import BROAD

    out, _ = broad
    ds = BandDataset(out)
    assert [s.split for s in ds.sequences] == ["train", "train", "val", "val"]
    scenes = [s.scene for s in ds.sequences]
    eyes = {tuple(np.round(s.camera["eye"], 3)) for s in scenes}
    assert len(eyes) == 4  # a camera per episode
    for seq, sc in zip(ds.sequences, scenes, strict=True):
        assert BROAD.band_scale[0] <= sc.band_scale <= BROAD.band_scale[1]
        assert BROAD.tube_scale[0] <= sc.tube_scale <= BROAD.tube_scale[1]
        r = np.asarray(sc.rotation)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
        tilt = np.degrees(np.arccos(np.clip(r[2, 2], -1, 1)))
        assert tilt <= BROAD.tilt_deg[1] + 1e-6
        # Radii are the scaled rest tube under the thinning law (compressed parts a little thicker).
        ratio = seq.state.radii / (0.025 * sc.band_scale * sc.tube_scale)
        assert 0.7 < ratio.min() and ratio.max() < 1.1
        # The stored complete cloud lies on the moved, scaled tube.
        pts, _ = seq.surface(3)
        assert np.abs(seq.tube(3).sdf(pts)).max() < 3e-3
        cam = DepthCamera.from_dict(sc.camera)
        cloud = seq.camera_points(3)
        assert 0 < len(cloud) <= 1500
        # Most of the cloud is on the band (strays are at most 5 %, depth noise at most 3 mm x growth).
        d = np.abs(seq.tube(3, model_units=False).sdf(cloud.astype(np.float64)))
        assert np.mean(d < 0.01) > 0.9
        assert cam.table_z is None


def test_generation_resumes_and_refuses_other_settings(broad, tmp_path):
    import dataclasses
    import shutil

    out, cfg = broad
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    # Lose one episode: a rerun recomputes only that one, identically.
    shutil.rmtree(copy / "seq_001")
    meta = generate(copy, cfg, progress=False)
    assert meta["resumed_sequences"] == 3
    a, b = BandDataset(out).sequences[1], BandDataset(copy).sequences[1]
    np.testing.assert_array_equal(a.state.nodes, b.state.nodes)
    np.testing.assert_array_equal(a.camera_points(2), b.camera_points(2))
    with pytest.raises(ValueError, match="other settings"):
        generate(copy, dataclasses.replace(cfg, seed=12), progress=False)


def test_canonical_windows_are_centred_rotated_and_exact(broad):
    from parco.core.frames import observation_anchor
    from parco.core.tube import Tube

    out, _ = broad
    ds = BandDataset(out)
    cfg = WindowConfig(window=3, points_per_frame=128, surface_points=256, observation="mixed",
                       canonical=True, rotate_any=True)
    wd = WindowDataset(ds, "train", cfg, seed=2)
    kinds = set()
    for i in range(len(wd)):
        item = wd[i]
        kinds.add(bool(item["camera"]))
        r, c = item["rotation"].astype(np.float64), item["centre"].astype(np.float64)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-5)
        assert np.all(np.abs(item["observations"]) <= 1.6 + 1e-5)  # cropped to the domain
        # Exact targets in the window's frame: the cloud is on the moved tube, normals its gradient.
        tube = Tube(item["centerline"].astype(np.float64), item["centerline_radii"].astype(np.float64))
        d, n = tube.sdf_and_normal(item["surface_points"].astype(np.float64))
        assert np.abs(d).max() < 3e-3
        assert np.mean(np.sum(n * item["surface_normals"], axis=1)) > 0.99
        # The centre is the anchor of the newest raw (turned) cloud: mapping back recovers the truth.
        seq = ds.sequences[int(item["sequence"])]
        back = (item["centerline"].astype(np.float64) + c) @ r
        np.testing.assert_allclose(back, seq.tube(int(item["frame"])).points, atol=1e-4)
    assert kinds == {True, False} or len(wd) < 4
    # Without jitter the newest observation's median sits at the origin (up to the crop and resample).
    plain = WindowDataset(ds, "val", WindowConfig(window=2, points_per_frame=4096, canonical=True,
                                                  observation="camera"), seed=0)
    item = plain[0]
    assert np.linalg.norm(observation_anchor(item["observations"][-1])) < 0.05


def test_sparse_views_thin_camera_windows_only_and_only_when_asked(broad):
    out, _ = broad
    ds = BandDataset(out)
    base = WindowConfig(window=3, points_per_frame=1024, surface_points=256, observation="mixed",
                        camera_share=0.5, canonical=True)
    plain = WindowDataset(ds, "train", base, seed=4)
    off = WindowDataset(ds, "train", dataclasses.replace(base, sparse_share=0.0, sparse_points=(60, 60)), seed=4)
    thin = WindowDataset(ds, "train", dataclasses.replace(base, sparse_share=1.0, sparse_points=(60, 60)), seed=4)
    kinds = set()
    for i in range(len(plain)):
        a, b, c = plain[i], off[i], thin[i]
        for key in a:  # a share of 0 draws nothing: the windows are those of a config without it
            np.testing.assert_array_equal(a[key], b[key])
        kinds.add(bool(a["camera"]))
        for key in ("sequence", "frame", "camera"):
            assert c[key] == a[key]
        if not a["camera"]:  # masking windows are never thinned
            np.testing.assert_array_equal(c["observations"], a["observations"])
            continue
        seq, t = ds.sequences[int(c["sequence"])], int(c["frame"])
        for k in range(3):
            seen = np.unique(c["observations"][k], axis=0)
            assert len(seen) <= 60 < len(np.unique(a["observations"][k], axis=0))
            # What is left is the frame's own camera points, in the window's frame.
            cloud = ds.frame.to_model(seq.camera_points(t - 2 + k))
            gap = np.linalg.norm((seen + c["centre"])[:, None] - cloud[None], axis=2).min(axis=1)
            assert gap.max() < 1e-5
    assert kinds == {True, False}


def test_sparse_views_are_a_training_only_setting_with_a_checked_range():
    from parco.model.config import apply_overrides, get_preset
    from parco.model.train import window_config

    cfg = apply_overrides(get_preset("broad"), ["data.sparse_share=0.3", "data.sparse_points=40,300"])
    train = window_config(cfg, observation="mixed", augment=True)
    assert (train.sparse_share, train.sparse_points) == (0.3, (40, 300))
    assert window_config(cfg, observation="camera").sparse_share == 0.0
    with pytest.raises(ValueError, match="sparse_points"):
        apply_overrides(get_preset("broad"), ["data.sparse_points=300,40"]).validate()
    with pytest.raises(ValueError, match="sparse_share"):
        apply_overrides(get_preset("broad"), ["data.sparse_share=1.5"]).validate()


def test_a_scale_frame_divides_the_window_and_its_targets_by_the_newest_cloud_s_scale(broad):
    from parco.core.frames import observation_scale
    from parco.core.tube import Tube
    from parco.model.scoring import item_truth

    out, _ = broad
    ds = BandDataset(out)
    base = WindowConfig(
        window=3,
        points_per_frame=512,
        surface_points=256,
        observation="mixed",
        canonical=True,
        rotate_any=True,
    )
    plain = WindowDataset(ds, "train", base, seed=5)
    scaled = WindowDataset(
        ds, "train", dataclasses.replace(base, scale_reference=0.3, scale_bounds=(0.7, 1.5)), seed=5
    )
    zone = (0.9, 1.1)
    zoned = WindowDataset(
        ds,
        "train",
        dataclasses.replace(base, scale_reference=0.3, scale_bounds=(0.7, 1.5), scale_dead_zone=zone),
        seed=5,
    )
    powered = WindowDataset(
        ds, "train", dataclasses.replace(base, scale_reference=0.3, scale_bounds=(0.7, 1.5), scale_power=0.5), seed=5
    )
    scales, zoned_scales = [], []
    for i in range(len(plain)):
        a, b = plain[i], scaled[i]
        assert a["scale"] == 1.0  # no scale frame: every window as it was
        s = float(b["scale"])
        scales.append(s)
        for key in ("centre", "rotation", "sequence", "frame", "camera"):  # the same window, draws and all
            np.testing.assert_array_equal(a[key], b[key])
        # s is the newest cropped cloud's size over the reference, as the engine measures it.
        newest = np.unique(a["observations"][-1], axis=0)
        assert s == pytest.approx(observation_scale(newest, 0.3, (0.7, 1.5)), rel=0.05)
        # With a dead zone, the same measure: 1 inside it, brought to its nearer edge outside.
        in_zone = observation_scale(newest, 0.3, (0.7, 1.5), zone)
        assert float(zoned[i]["scale"]) == pytest.approx(in_zone, rel=0.05)
        zoned_scales.append(float(zoned[i]["scale"]))
        # A partial frame: the same measure raised to its power before the bounds.
        half_way = observation_scale(newest, 0.3, (0.7, 1.5), power=0.5)
        assert float(powered[i]["scale"]) == pytest.approx(half_way, rel=0.05)
        if 0.7 < s < 1.5:
            assert half_way == pytest.approx(np.sqrt(observation_scale(newest, 0.3, (0.7, 1.5))))
        # Targets divided by the same s stay exact: the cloud lies on the scaled tube, radii scaled.
        np.testing.assert_allclose(b["surface_points"], a["surface_points"] / s, atol=1e-5)
        np.testing.assert_allclose(b["centerline_radii"], a["centerline_radii"] / s, rtol=1e-5)
        tube = Tube(b["centerline"].astype(np.float64), b["centerline_radii"].astype(np.float64))
        assert np.abs(tube.sdf(b["surface_points"].astype(np.float64))).max() < 3e-3
        # The observations too: what the network sees is the window divided by s (cropped to the domain).
        seen = np.unique(b["observations"][-1], axis=0)
        assert np.all(np.abs(b["observations"]) <= 1.6 + 1e-5)
        gap = np.linalg.norm(seen[:, None] * s - newest[None], axis=2).min(axis=1)
        assert gap.max() < 1e-4
        # Scoring maps the truth into the window's frame, millimetres per unit grown by s.
        seq = ds.sequences[int(b["sequence"])]
        truth, unscaled = item_truth(seq, b), item_truth(seq, a)
        np.testing.assert_allclose(truth.cloud, unscaled.cloud / s, atol=1e-6)
        assert truth.mm_per_unit == pytest.approx(unscaled.mm_per_unit * s)
    assert len(set(np.round(scales, 3))) > 1 and all(0.7 <= v <= 1.5 for v in scales)
    assert 1.0 in zoned_scales and any(v != 1.0 for v in zoned_scales)  # both sides of the zone drawn


def test_a_scale_frame_is_a_checked_setting_that_needs_the_canonical_frame():
    from parco.model.config import apply_overrides, get_preset
    from parco.model.train import window_config

    cfg = apply_overrides(
        get_preset("broad"),
        [
            "data.scale_reference=0.34",
            "data.scale_bounds=0.8,1.4",
            "data.scale_dead_zone=0.85,1.2",
            "data.scale_power=0.5",
        ],
    )
    layout = window_config(cfg, observation="camera")  # training and evaluation alike
    assert (layout.scale_reference, layout.scale_bounds) == (0.34, (0.8, 1.4))
    assert layout.scale_dead_zone == (0.85, 1.2) and layout.scale_power == 0.5
    assert window_config(get_preset("broad"), observation="camera").scale_dead_zone == (1.0, 1.0)
    assert window_config(get_preset("broad"), observation="camera").scale_reference == 0.0  # off by default
    with pytest.raises(ValueError, match="scale_reference"):
        apply_overrides(get_preset("cpu"), ["data.scale_reference=0.34"]).validate()  # not canonical
    with pytest.raises(ValueError, match="scale_bounds"):
        apply_overrides(get_preset("broad"), ["data.scale_bounds=1.2,1.5"]).validate()
    with pytest.raises(ValueError, match="scale_dead_zone"):
        apply_overrides(get_preset("broad"), ["data.scale_dead_zone=1.1,1.3"]).validate()
    for bad in ("0", "1.5", "-0.5"):
        with pytest.raises(ValueError, match="scale_power"):
            apply_overrides(get_preset("broad"), [f"data.scale_power={bad}"]).validate()
