"""Pictures of BEV map segmentation: per class, the ground-truth raster beside the predicted probability.

- :func:`segmentation_figure`: one row per class, ground truth (left) and prediction (right), over the LiDAR
  points drawn faintly underneath; returns the figure (render it to an array in tests).
- :func:`draw_segmentation`: the same figure written as a PNG.

Axis names: ``K`` classes, ``X, Y`` raster cells (x-major: ``mask[k, i, j]`` is cell ``i`` along LiDAR x and ``j``
along y, as :mod:`unim2ae.data.segmentation.rasters`), ``P`` points. Orientation as :mod:`unim2ae.viz` and
:mod:`unim2ae.viz_detection`: LiDAR x to the right, y upward, equal scale. Cell ``i`` is drawn centred at
``x_min + i * resolution`` (the devkit's pixel rule, see the rasters module), so a raster lands exactly where
``NuScenesMap.get_map_mask`` put it.

Ground truth is drawn in the class colour (:data:`SEG_COLORS`) at opacity :data:`RASTER_ALPHA`; the prediction in
the same colour with opacity ``RASTER_ALPHA * p`` (``p`` the probability; with ``threshold`` the mask
``p >= threshold`` at full raster opacity). Matplotlib is imported inside the functions only (object API, Agg).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from unim2ae.data.segmentation.rasters import OFFICIAL_GRID, SEG_CLASSES, MapGrid
from unim2ae.viz import _FONT, _figure, _np, _save

#: one colour per map class, in :data:`SEG_CLASSES` order.
SEG_COLORS: tuple[str, ...] = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#e6b800")
RASTER_ALPHA = 0.8
POINT_COLOR = "#9e9e9e"


def _rgb(hex_colour: str) -> np.ndarray:
    return np.array([int(hex_colour[i: i + 2], 16) / 255.0 for i in (1, 3, 5)])


def raster_rgba(values: np.ndarray, colour: str, alpha: float = RASTER_ALPHA) -> np.ndarray:
    """``values (X, Y)`` in [0, 1] (a mask or a probability) -> ``(Y, X, 4)`` RGBA for ``imshow(origin="lower")``:
    the class colour everywhere, opacity ``alpha * value``."""
    v = np.clip(np.asarray(values, dtype=np.float64), 0.0, 1.0)
    out = np.empty((*v.T.shape, 4))
    out[..., :3] = _rgb(colour)
    out[..., 3] = alpha * v.T
    return out


def segmentation_figure(points, gt, prob, *, grid: MapGrid = OFFICIAL_GRID, classes: Sequence[str] = SEG_CLASSES,
                        threshold: float | None = None, title: str | None = None):
    """The figure of one sample: ``K`` rows of (ground truth, prediction).

    Args:
        points: ``(P, >=3)`` LiDAR points in the (augmented) LiDAR frame (x, y used), or ``None``.
        gt: ``(K, X, Y)`` bool ground-truth rasters (x-major); prob: ``(K, X, Y)`` probabilities in [0, 1].
        grid: the rasters' :class:`MapGrid`; classes: the ``K`` names.
        threshold: draw ``prob >= threshold`` instead of the probability.
    Returns:
        the figure; ``fig.axes[2 k]`` is class ``k``'s ground truth, ``fig.axes[2 k + 1]`` its prediction.
    """
    gt, prob = _np(gt).astype(bool), _np(prob).astype(np.float64)
    K = len(classes)
    if gt.shape != (K, *grid.shape) or prob.shape != gt.shape:
        raise ValueError(f"segmentation_figure: gt and prob must be (K={K}, X, Y) = {(K, *grid.shape)}, got "
                         f"{gt.shape} and {prob.shape}")
    res = grid.resolution
    (x0, x1), (y0, y1) = grid.x_range, grid.y_range
    extent = (x0 - res / 2, x1 - res / 2, y0 - res / 2, y1 - res / 2)  # cell i centred at x0 + i res
    pts = None if points is None else _np(points)[:, :2]
    if pts is not None:
        pts = pts[(pts[:, 0] >= extent[0]) & (pts[:, 0] <= extent[1]) & (pts[:, 1] >= extent[2])
                  & (pts[:, 1] <= extent[3])]
    fig = _figure(7.0, 3.3 * K + 0.8)
    shown = prob if threshold is None else (prob >= threshold).astype(np.float64)
    for k, name in enumerate(classes):
        colour = SEG_COLORS[k % len(SEG_COLORS)]
        inter = (gt[k] & (prob[k] >= (0.5 if threshold is None else threshold))).sum()
        union = (gt[k] | (prob[k] >= (0.5 if threshold is None else threshold))).sum()
        iou = f"IoU@{0.5 if threshold is None else threshold:.2f} {inter / union:.3f}" if union else "empty"
        what = "predicted probability" if threshold is None else f"predicted p >= {threshold:.2f}"
        for col, (values, label) in enumerate(((gt[k], f"{name}: ground truth"), (shown[k], f"{what} ({iou})"))):
            ax = fig.add_subplot(K, 2, 2 * k + col + 1)
            if pts is not None and len(pts):
                ax.scatter(pts[:, 0], pts[:, 1], s=0.3, c=POINT_COLOR, alpha=0.35, linewidths=0, zorder=1)
            ax.imshow(raster_rgba(values, colour), origin="lower", extent=extent, interpolation="nearest", zorder=2)
            ax.set_xlim(extent[0], extent[1])
            ax.set_ylim(extent[2], extent[3])
            ax.set_aspect("equal")
            ax.grid(False)  # the rasters are the picture
            ax.set_title(label, fontsize=_FONT - 2)
            ax.tick_params(labelsize=_FONT - 4)
    orientation = "BEV map segmentation, LiDAR x to the right, y up (m)"
    fig.suptitle(f"{title}\n{orientation}" if title else orientation, fontsize=_FONT)
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 1.0 - 0.5 / fig.get_figheight()))
    return fig


def draw_segmentation(points, gt, prob, path: str | Path, *, grid: MapGrid = OFFICIAL_GRID,
                      classes: Sequence[str] = SEG_CLASSES, threshold: float | None = None,
                      title: str | None = None) -> Path:
    """Write :func:`segmentation_figure` as a PNG at ``path``; returns the path."""
    return _save(segmentation_figure(points, gt, prob, grid=grid, classes=classes, threshold=threshold,
                                     title=title), path)


def draw_sample(model, cfg, sample, out_dir: str | Path, name: str, threshold: float | None = None) -> list[Path]:
    """Predict one :class:`~unim2ae.data.batch.Sample` (with ``masks``) with a
    :class:`~unim2ae.downstream.segmentation.Segmenter` and write ``seg_<name>.png``; returns the written paths.
    ``cfg`` is the run's :class:`~unim2ae.downstream.run_config.SegmentationRunConfig`."""
    from unim2ae.data.batch import collate

    prob = model.predict(collate([sample]))[0]
    m = cfg.model
    title = f"sample {sample.token[:8]} ({m.modalities}{'' if m.modalities == 'camera' else ', ' + m.fuser})"
    return [draw_segmentation(sample.points, sample.masks, prob, Path(out_dir) / f"seg_{name}.png",
                              grid=m.output_grid, classes=m.classes, threshold=threshold, title=title)]
