"""Pictures of what pre-training reconstructs (matplotlib, PNG).

- :func:`plot_camera_reconstruction`: one row per camera — original / masked / reconstruction /
  reconstruction with the visible patches pasted in (official ``vis_image`` layout, readable sizes).
- :func:`plot_lidar_bev`: bird's-eye view of the input points, the masked voxels with their ground-truth
  and predicted points, the predicted occupancy, and a zoom near the ego vehicle.
- :func:`plot_loss_curve`: total loss and every term against the step, with the learning rate.

Inputs are plain tensors/arrays so the functions do not depend on a model. matplotlib is imported
inside the functions (never when ``unim2ae`` is imported), through the object API and the Agg canvas,
so no GUI backend or global pyplot state is touched.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

_FONT = 11


def _np(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().float().cpu().numpy()
    return np.asarray(x)


def _figure(width_in: float, height_in: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", dpi=fig.dpi)
    return path


def denormalize(img, mean: Sequence[float], std: Sequence[float]) -> np.ndarray:
    """``(3, H, W)`` ImageNet-normalised (mean/std in 0–255 or 0–1 units) → ``(H, W, 3)`` in [0, 1]."""
    x = _np(img).transpose(1, 2, 0) * np.asarray(std, dtype=np.float32) + np.asarray(mean, dtype=np.float32)
    if max(mean) > 1.5:  # mean/std given in 0..255 units
        x = x / 255.0
    return np.clip(x, 0.0, 1.0)


def camera_panels(image, removed, recon, mean: Sequence[float], std: Sequence[float]) -> tuple[np.ndarray, ...]:
    """The four pictures of one camera row, each ``(H, W, 3)`` in [0, 1]: original, masked (removed
    patches grey), reconstruction, reconstruction with the visible patches pasted back.

    Args: image, recon ``(3, H, W)`` normalised; removed ``(H, W)`` bool, True on removed pixels.
    """
    orig = denormalize(image, mean, std)
    rec = denormalize(recon, mean, std)
    m = _np(removed).astype(bool)[..., None]
    return orig, np.where(m, 0.5, orig), rec, np.where(m, rec, orig)


def plot_camera_reconstruction(
    images,
    removed,
    recon,
    mean: Sequence[float],
    std: Sequence[float],
    path: str | Path,
    names: Sequence[str] | None = None,
    title: str | None = None,
) -> Path:
    """Write the per-camera reconstruction grid.

    Args:
        images: ``(Ncam, 3, H, W)`` network inputs (ImageNet-normalised).
        removed: ``(Ncam, H, W)`` bool, True on pixels of removed patches.
        recon: ``(Ncam, 3, H, W)`` reconstruction in the same normalised space (norm-pix undone).
        mean, std: the normalisation of ``images``.
        path: output PNG.
        names: camera names for the row labels.
    """
    images, removed, recon = _np(images), _np(removed).astype(bool), _np(recon)
    if images.shape != recon.shape or removed.shape != (images.shape[0], *images.shape[2:]):
        raise ValueError(f"plot_camera_reconstruction: shapes images {images.shape}, removed {removed.shape}, "
                         f"recon {recon.shape} do not fit")
    ncam, _, h, w = images.shape
    cell_w = 3.6
    cell_h = max(cell_w * h / w, 1.0)
    fig = _figure(4 * cell_w + 0.6, ncam * cell_h + 0.8)
    axes = fig.subplots(ncam, 4, squeeze=False)
    cols = ("original", "masked", "reconstruction", "reconstruction + visible")
    for i in range(ncam):
        for j, pic in enumerate(camera_panels(images[i], removed[i], recon[i], mean, std)):
            ax = axes[i, j]
            ax.imshow(pic, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(cols[j], fontsize=_FONT + 1)
        axes[i, 0].set_ylabel(names[i].removeprefix("CAM_") if names else f"cam {i}", fontsize=_FONT)
    if title:
        fig.suptitle(title, fontsize=_FONT + 2)
    fig.tight_layout()
    return _save(fig, path)


def plot_lidar_bev(
    points_xyz,
    masked_gt_xyz,
    pred_xyz,
    xy_range: Sequence[float],
    path: str | Path,
    occupancy=None,
    zoom: float = 15.0,
    title: str | None = None,
) -> Path:
    """Write the LiDAR bird's-eye-view picture (2 × 2 panels).

    Args:
        points_xyz: ``(P, 3)`` input points (coloured by height).
        masked_gt_xyz: ``(Q, 3)`` the ground-truth points inside the masked voxels.
        pred_xyz: ``(R, 3)`` points predicted for the masked voxels.
        xy_range: ``(x_min, y_min, x_max, y_max)`` in metres (the voxel grid's range).
        path: output PNG.
        occupancy: optional ``(X, Y)`` predicted occupancy probability (max over z) of the masked voxels,
            NaN where there is no decoder voxel.
        zoom: half-width in metres of the zoomed panel around the ego vehicle.
    """
    pts, gt, pred = _np(points_xyz).reshape(-1, 3), _np(masked_gt_xyz).reshape(-1, 3), _np(pred_xyz).reshape(-1, 3)
    x0, y0, x1, y1 = (float(v) for v in xy_range)
    fig = _figure(13, 12.5)
    axes = fig.subplots(2, 2)
    z_all = np.concatenate([pts[:, 2], gt[:, 2], pred[:, 2]]) if len(pts) else np.zeros(1)
    zlim = (float(np.percentile(z_all, 1)), float(np.percentile(z_all, 99)) + 1e-3)

    def scatter(ax, xyz, **kw):
        return ax.scatter(xyz[:, 0], xyz[:, 1], s=kw.pop("s", 1.0), linewidths=0, **kw)

    ax = axes[0, 0]
    sc = scatter(ax, pts, c=pts[:, 2], cmap="viridis", vmin=zlim[0], vmax=zlim[1])
    fig.colorbar(sc, ax=ax, fraction=0.046, pad=0.02).set_label("z [m]", fontsize=_FONT)
    ax.set_title(f"input points ({len(pts)})", fontsize=_FONT + 1)

    for ax, lim, label in ((axes[0, 1], (x0, y0, x1, y1), "masked voxels"),
                           (axes[1, 1], (-zoom, -zoom, zoom, zoom), f"masked voxels, ±{zoom:g} m")):
        scatter(ax, pred, c="tab:red", s=1.5, alpha=0.5, label=f"predicted ({len(pred)})")
        scatter(ax, gt, c="black", s=1.0, label=f"ground truth ({len(gt)})")  # on top: the target
        ax.set_title(label, fontsize=_FONT + 1)
        ax.legend(loc="upper right", fontsize=_FONT - 1, markerscale=6)
        ax.set_xlim(lim[0], lim[2])
        ax.set_ylim(lim[1], lim[3])

    ax = axes[1, 0]
    if occupancy is not None:
        occ = _np(occupancy)
        im = ax.imshow(occ.T, origin="lower", extent=(x0, x1, y0, y1), cmap="magma", vmin=0, vmax=1,
                       interpolation="nearest")
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02).set_label("P(real voxel)", fontsize=_FONT)
        ax.set_title("predicted occupancy of the hidden (masked + fake) voxels", fontsize=_FONT + 1)
    else:
        ax.set_axis_off()
    for ax in (axes[0, 0], axes[0, 1], axes[1, 0]):
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
    for ax in axes.flat:
        ax.set_aspect("equal")
        ax.tick_params(labelsize=_FONT - 1)
        ax.set_xlabel("x [m]", fontsize=_FONT)
        ax.set_ylabel("y [m]", fontsize=_FONT)
    if title:
        fig.suptitle(title, fontsize=_FONT + 2)
    fig.tight_layout()
    return _save(fig, path)


def plot_loss_curve(records: Sequence[dict] | str | Path, path: str | Path, title: str | None = None) -> Path:
    """Write total loss and its terms against the step (log scale) above the learning rate.

    Args:
        records: ``metrics.jsonl`` records (or the run directory / file to read them from).
        path: output PNG.
    """
    if isinstance(records, (str, Path)):
        from unim2ae.train.logging import read_metrics

        records = read_metrics(records)
    recs = [r for r in records if isinstance(r.get("loss"), (int, float)) and not r.get("skipped")]
    if not recs:
        raise ValueError("plot_loss_curve: no finite loss records")
    steps = np.array([r["step"] for r in recs])
    fig = _figure(10, 7)
    ax, ax_lr = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    ax.plot(steps, [r["loss"] for r in recs], color="black", lw=2, label="total")
    terms = sorted({k for r in recs for k in r if k.startswith("terms/")})
    for k in terms:
        vals = np.array([r.get(k, np.nan) for r in recs], dtype=float)
        ax.plot(steps, vals, lw=1.2, label=k.removeprefix("terms/"))
    positive = all(r["loss"] > 0 for r in recs)
    if positive:
        ax.set_yscale("log")
    ax.set_ylabel("loss", fontsize=_FONT)
    ax.legend(fontsize=_FONT - 1, ncol=2)
    ax.grid(alpha=0.3)
    ax.set_title(title or f"pre-training loss ({len(recs)} logged steps)", fontsize=_FONT + 1)
    ax_lr.plot(steps, [r["lr"] for r in recs], color="tab:blue")
    ax_lr.set_ylabel("lr", fontsize=_FONT)
    ax_lr.set_xlabel("optimizer step", fontsize=_FONT)
    ax_lr.grid(alpha=0.3)
    for a in (ax, ax_lr):
        a.tick_params(labelsize=_FONT - 1)
    fig.tight_layout()
    return _save(fig, path)
