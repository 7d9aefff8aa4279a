"""A PNG for people: a few frames of a sequence with the complete cloud and both observation kinds."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from parco.model.data.actions import ActionKind
from parco.model.data.dataset import BandDataset
from parco.model.data.observe import mask_augment


def _scatter(ax, pts: np.ndarray, color, title: str, half: float, s: float = 0.6) -> None:
    if len(pts):
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=s, c=color, depthshade=False, linewidths=0)
    ax.set_xlim(-half, half)
    ax.set_ylim(-half, half)
    ax.set_zlim(-half, half)
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=28, azim=-60)
    ax.set_title(title, fontsize=8)
    ax.tick_params(labelsize=5)


def write_preview(
    data: str | Path,
    out: str | Path,
    sequence: int = -1,
    frames: list[int] | None = None,
    seed: int = 0,
    episodes: int = 0,
) -> None:
    """Rows: complete cloud (coloured by normal), masked observation, depth-camera observation.

    Columns are frames of one sequence, or with ``episodes`` > 0 the middle frame of that many
    episodes spread over the dataset (the breadth of a v2 dataset: sizes, poses, cameras)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ds = BandDataset(data)
    if episodes > 0:
        picks = np.linspace(0, len(ds.sequences) - 1, episodes).round().astype(int)
        columns = [(ds.sequences[i], len(ds.sequences[i]) // 2) for i in dict.fromkeys(picks.tolist())]
        _figure(ds, columns, out, seed, plt)
        return
    seq = ds.sequences[sequence]
    n = len(seq)
    if frames is None:
        # Frames that show the variety: the most stretched, a contact, a twist, and the first.
        st = seq.state
        stretch = (ds.band.tube_radius / st.radii) ** 2
        picks = [0, int(np.argmax(stretch.max(axis=1)))]
        for want in (
            np.flatnonzero(st.contacts > 0),
            np.flatnonzero(st.action == ActionKind.TWIST),
            np.flatnonzero(st.action == ActionKind.BEND),
        ):
            if len(want):
                picks.append(int(want[len(want) // 2]))
        frames = list(dict.fromkeys(picks))[:5]
    _figure(ds, [(seq, f % n) for f in frames], out, seed, plt)


def _figure(ds: BandDataset, columns: list, out: str | Path, seed: int, plt) -> None:
    n_col = len(columns)
    rows = 3 if all(seq.has_camera for seq, _ in columns) else 2
    fig = plt.figure(figsize=(3.0 * n_col, 3.0 * rows), dpi=110)
    half = ds.frame.half_extent
    rng = np.random.default_rng(seed)
    for j, (seq, f) in enumerate(columns):
        pts, nrm = seq.surface(f)
        label = ActionKind(int(seq.state.action[f])).name.lower()
        genus_hint = 1 + int(seq.state.contacts[f])
        sc = seq.scene
        scale = f", x{sc.band_scale:.2f}/{sc.tube_scale:.2f}" if sc.band_scale != 1.0 else ""
        ax = fig.add_subplot(rows, n_col, j + 1, projection="3d")
        _scatter(
            ax,
            pts,
            0.5 * (nrm + 1.0),
            f"{seq.directory.name} f{f} ({label}, contacts->genus {genus_hint}{scale})",
            half,
        )
        view = mask_augment(pts, nrm, rng)
        ax = fig.add_subplot(rows, n_col, n_col + j + 1, projection="3d")
        _scatter(
            ax, view.points, "tab:orange", f"masked: {len(view.points)} pts, K={len(view.radii)}", half, 1.2
        )
        if rows == 3:
            cam = ds.frame.to_model(seq.camera_points(f))
            ax = fig.add_subplot(rows, n_col, 2 * n_col + j + 1, projection="3d")
            _scatter(ax, cam, "tab:blue", f"depth camera: {len(cam)} pts", half, 1.2)
    fig.suptitle(f"{ds.root} (model units; domain +-{half})", fontsize=9)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
