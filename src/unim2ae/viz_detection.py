"""Pictures of 3-D detections: predicted against ground-truth boxes (matplotlib, PNG).

- :func:`box_corners_3d`: the 8 corners of each box (pure torch, fp32), in :data:`CORNER_ORDER`.
- :func:`project_box_edges`: the 12 edges of each box projected into one camera and clipped to its image.
- :func:`draw_bev_detections`: bird's-eye view of the points with the ground truth in one colour
  (:data:`GT_COLOR`) and the predictions above a score threshold coloured by class, with heading ticks.
- :func:`draw_camera_detections`: the projected box edges over every camera image, in a grid.

Axis names: ``M`` boxes, ``P`` points, ``Ncam`` cameras, ``H, W`` image size. Boxes are ``(M, 9)`` fp32
``(x, y, z, l, w, h, yaw, vx, vy)`` in the key LiDAR frame (docs/data.md): ``z`` is the box centre,
``l`` lies along the heading, ``yaw`` counter-clockwise from +x; only the first 7 columns are drawn.
Labels index :data:`unim2ae.downstream.detection.classes.DETECTION_CLASSES`.

Like :mod:`unim2ae.viz`, matplotlib is imported inside the functions only, through the object API and
the Agg canvas; the ``*_figure`` functions return the figure (to render it to an array) and the
``draw_*`` functions write it as a PNG.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from unim2ae.downstream.detection.classes import DETECTION_CLASSES, NUM_CLASSES
from unim2ae.downstream.detection.iou import box_corners_bev
from unim2ae.geometry.projection import MIN_DEPTH, project_points
from unim2ae.viz import _FONT, _figure, _np, _save

#: corner ``i`` of :func:`box_corners_3d`, as ``(along heading, to the left, up)`` signs in the box frame:
#: the bottom face counter-clockwise from the front-left corner (front-left, rear-left, rear-right,
#: front-right: the order of :func:`~unim2ae.downstream.detection.iou.box_corners_bev`), then the top face.
CORNER_ORDER: tuple[tuple[int, int, int], ...] = (
    (1, 1, -1), (-1, 1, -1), (-1, -1, -1), (1, -1, -1),
    (1, 1, 1), (-1, 1, 1), (-1, -1, 1), (1, -1, 1),
)
#: the 12 edges as corner index pairs: bottom ring, top ring, verticals.
BOX_EDGES: tuple[tuple[int, int], ...] = (
    (0, 1), (1, 2), (2, 3), (3, 0),
    (4, 5), (5, 6), (6, 7), (7, 4),
    (0, 4), (1, 5), (2, 6), (3, 7),
)
#: ground-truth boxes, in every picture.
GT_COLOR = "#000000"
#: one colour per detection class (tab10 with its grey replaced: the points are grey).
CLASS_COLORS: tuple[str, ...] = (
    "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd",
    "#8c564b", "#e377c2", "#e6b800", "#bcbd22", "#17becf",
)
POINT_COLOR = "#bdbdbd"
#: the six nuScenes cameras as they sit around the car: front row left to right, then the back row.
_CAMERA_LAYOUT = ("FRONT_LEFT", "FRONT", "FRONT_RIGHT", "BACK_LEFT", "BACK", "BACK_RIGHT")


# ---- geometry (pure torch, fp32) -----------------------------------------------------------------
def _check_boxes(boxes: torch.Tensor, what: str) -> torch.Tensor:
    boxes = torch.as_tensor(boxes)
    if boxes.ndim != 2 or boxes.shape[1] < 7:
        raise ValueError(f"{what}: boxes must be (M, 9) (x, y, z, l, w, h, yaw, vx, vy), got {tuple(boxes.shape)}")
    return boxes


def box_corners_3d(boxes: torch.Tensor) -> torch.Tensor:
    """The 8 corners of each box, in :data:`CORNER_ORDER` (bottom 4, then top 4; front-left first).

    The BEV corners are :func:`~unim2ae.downstream.detection.iou.box_corners_bev`'s; z adds ``-h/2, +h/2``.

    Args:
        boxes: ``(M, >=7)`` ``(x, y, z_centre, l, w, h, yaw, ...)``; l along the heading, yaw
            counter-clockwise from +x.
    Returns:
        ``(M, 8, 3)`` fp32 corners in the boxes' frame (computed with autocast off).
    """
    boxes = _check_boxes(boxes, "box_corners_3d")
    with torch.autocast(device_type=boxes.device.type, enabled=False):
        b = boxes[:, :7].float()
        xy = box_corners_bev(b)  # (M, 4, 2)
        z = b[:, 2:3] + 0.5 * b[:, 5:6] * torch.tensor([-1.0, 1.0], device=b.device)  # (M, 2) bottom, top
        return torch.cat([xy.repeat(1, 2, 1), z.repeat_interleave(4, dim=1)[..., None]], dim=-1)


def clip_segments(segments: torch.Tensor, width: float, height: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Clip 2-D segments to the rectangle ``[0, width] x [0, height]`` (Liang-Barsky).

    Args:
        segments: ``(..., 2, 2)`` ``(end, uv)`` fp32.
    Returns:
        clipped ``(..., 2, 2)`` (the part inside; meaningless where not kept), keep ``(...)`` bool
        (some part of the segment is inside).
    """
    seg = segments.float()
    p0, d = seg[..., 0, :], seg[..., 1, :] - seg[..., 0, :]
    # p * t <= q for the four sides u >= 0, u <= width, v >= 0, v <= height
    p = torch.stack([-d[..., 0], d[..., 0], -d[..., 1], d[..., 1]], dim=-1)
    q = torch.stack([p0[..., 0], width - p0[..., 0], p0[..., 1], height - p0[..., 1]], dim=-1)
    ratio = q / torch.where(p == 0, torch.ones_like(p), p)
    inf = torch.full_like(ratio, math.inf)
    t_in = torch.where(p < 0, ratio, -inf).amax(dim=-1).clamp(min=0.0)
    t_out = torch.where(p > 0, ratio, inf).amin(dim=-1).clamp(max=1.0)
    keep = (t_in <= t_out) & ~((p == 0) & (q < 0)).any(dim=-1)
    clipped = torch.stack([p0 + t_in[..., None] * d, p0 + t_out[..., None] * d], dim=-2)
    return clipped, keep


def project_box_edges(boxes: torch.Tensor, lidar2img: torch.Tensor, width: int, height: int,
                      min_depth: float = MIN_DEPTH) -> tuple[torch.Tensor, torch.Tensor]:
    """The 12 edges (:data:`BOX_EDGES`) of each box in one camera's image, clipped to the image.

    An edge is kept when both its corners are in front of the camera (depth > ``min_depth``) and part of
    it lies inside ``[0, W] x [0, H]``; edges crossing the camera plane are dropped, not cut.

    Args:
        boxes: ``(M, >=7)`` boxes in the LiDAR frame; lidar2img: ``(4, 4)`` (augmentation folded in).
    Returns:
        segments ``(M, 12, 2, 2)`` fp32 pixel ``(u, v)`` of both ends (clipped), visible ``(M, 12)`` bool.
    """
    lidar2img = torch.as_tensor(lidar2img)
    if lidar2img.shape != (4, 4):
        raise ValueError(f"project_box_edges: lidar2img must be (4, 4), got {tuple(lidar2img.shape)}")
    corners = box_corners_3d(boxes)  # (M, 8, 3)
    with torch.autocast(device_type=corners.device.type, enabled=False):
        uv, _, front = project_points(corners.reshape(-1, 3), lidar2img.float(), min_depth)
        uv, front = uv.reshape(-1, 8, 2), front.reshape(-1, 8)
        edges = torch.tensor(BOX_EDGES, device=corners.device)  # (12, 2)
        segments, keep = clip_segments(uv[:, edges], float(width), float(height))  # (M, 12, 2, 2)
        return segments, keep & front[:, edges].all(dim=-1)


# ---- inputs -> numpy ----------------------------------------------------------------------------
def _labels(labels, n: int, what: str) -> np.ndarray:
    lab = _np(labels).astype(np.int64).reshape(-1)
    if lab.shape != (n,):
        raise ValueError(f"{what}: {lab.shape[0]} labels for {n} boxes")
    if n and (lab.min() < 0 or lab.max() >= NUM_CLASSES):
        raise ValueError(f"{what}: labels must be in [0, {NUM_CLASSES}) (DETECTION_CLASSES), got {sorted(set(lab))}")
    return lab


def _predictions(boxes, scores, labels, threshold: float, what: str):
    """Keep the predictions with score >= threshold: ``(boxes (K, 9) tensor, labels (K,), total)``."""
    boxes = _check_boxes(boxes, what)
    sc = _np(scores).reshape(-1)
    if sc.shape[0] != boxes.shape[0]:
        raise ValueError(f"{what}: {sc.shape[0]} scores for {boxes.shape[0]} predicted boxes")
    lab = _labels(labels, boxes.shape[0], what)
    keep = sc >= threshold
    return boxes[torch.from_numpy(keep).to(boxes.device)], lab[keep], int(boxes.shape[0])


def _legend_handles(gt_lab: np.ndarray, pred_lab: np.ndarray, gt_what: str = "ground truth"):
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=GT_COLOR, lw=2.0, label=f"{gt_what} ({len(gt_lab)})")]
    for c in sorted(set(gt_lab.tolist()) | set(pred_lab.tolist())):
        handles.append(Line2D([], [], color=CLASS_COLORS[c], lw=2.0,
                              label=f"{DETECTION_CLASSES[c]}: {int((pred_lab == c).sum())} pred, "
                                    f"{int((gt_lab == c).sum())} gt"))
    return handles


# ---- bird's-eye view ----------------------------------------------------------------------------
def bev_detections_figure(points, gt_boxes, gt_labels, pred_boxes, pred_scores, pred_labels, *,
                          xy_range: Sequence[float], score_threshold: float = 0.3, title: str | None = None):
    """The BEV picture as a matplotlib ``Figure`` (see :func:`draw_bev_detections`); ``fig.axes[0]`` is the map."""
    from matplotlib.collections import LineCollection

    pts = _np(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"draw_bev_detections: points must be (P, >=3), got {pts.shape}")
    gt = _check_boxes(gt_boxes, "draw_bev_detections")
    gt_lab = _labels(gt_labels, gt.shape[0], "draw_bev_detections (ground truth)")
    pred, pred_lab, n_pred = _predictions(pred_boxes, pred_scores, pred_labels, score_threshold,
                                          "draw_bev_detections (predictions)")
    x0, y0, x1, y1 = (float(v) for v in xy_range)

    fig = _figure(12.5, 10)
    ax = fig.add_subplot(1, 1, 1)
    ax.scatter(pts[:, 0], pts[:, 1], s=0.4, c=POINT_COLOR, linewidths=0, rasterized=True)

    def outline(boxes: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """Closed bottom rectangles ``(M, 5, 2)`` and heading ticks centre -> front middle ``(M, 2, 2)``."""
        c = _np(box_corners_3d(boxes)[:, :4, :2])  # (M, 4, 2) front-left, rear-left, rear-right, front-right
        ring = np.concatenate([c, c[:, :1]], axis=1)
        centre = c.mean(axis=1)
        return ring, np.stack([centre, 0.5 * (c[:, 0] + c[:, 3])], axis=1)

    ring, tick = outline(gt)
    ax.add_collection(LineCollection(list(ring) + list(tick), colors=GT_COLOR, linewidths=2.0, zorder=3))
    ring, tick = outline(pred)
    colors = [CLASS_COLORS[c] for c in pred_lab]
    ax.add_collection(LineCollection(list(ring) + list(tick), colors=colors + colors, linewidths=1.4, zorder=4))

    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=_FONT - 1)
    ax.set_xlabel("x [m] (nuScenes LiDAR: to the right)", fontsize=_FONT)
    ax.set_ylabel("y [m] (nuScenes LiDAR: forward)", fontsize=_FONT)
    ax.legend(handles=_legend_handles(gt_lab, pred_lab), loc="upper left", bbox_to_anchor=(1.02, 1.0),
              fontsize=_FONT - 1, borderaxespad=0.0)
    head = f"{title}\n" if title else ""
    ax.set_title(f"{head}BEV, LiDAR x to the right, y upward: {len(gt_lab)} ground-truth boxes, "
                 f"{len(pred_lab)} of {n_pred} predictions with score >= {score_threshold:g}", fontsize=_FONT + 1)
    fig.tight_layout()
    return fig


def draw_bev_detections(points, gt_boxes, gt_labels, pred_boxes, pred_scores, pred_labels, path: str | Path, *,
                        xy_range: Sequence[float], score_threshold: float = 0.3, title: str | None = None) -> Path:
    """Write the bird's-eye view of one sample's detections.

    Orientation as :func:`unim2ae.viz.plot_lidar_bev`: LiDAR x to the right, y upward, equal scale. In the
    nuScenes LIDAR_TOP frame +y is the driving direction and +x points to the car's right, so the car drives
    up the picture. Ground-truth boxes are drawn in :data:`GT_COLOR`, predictions with ``score >= score_threshold``
    in their class colour (:data:`CLASS_COLORS`); each box has a heading tick from its centre to the
    middle of its front edge. The legend counts predictions and ground truth per class.

    Args:
        points: ``(P, >=3)`` LiDAR points (x, y used).
        gt_boxes: ``(M, 9)``; gt_labels: ``(M,)`` int indices into ``DETECTION_CLASSES``.
        pred_boxes: ``(N, 9)``; pred_scores: ``(N,)``; pred_labels: ``(N,)``.
        path: output PNG.
        xy_range: ``(x_min, y_min, x_max, y_max)`` in metres (the detector grid's range).
    """
    fig = bev_detections_figure(points, gt_boxes, gt_labels, pred_boxes, pred_scores, pred_labels,
                                xy_range=xy_range, score_threshold=score_threshold, title=title)
    return _save(fig, path)


# ---- cameras ------------------------------------------------------------------------------------
def _image_hwc(img: np.ndarray, name: str) -> np.ndarray:
    """``(3, H, W)`` float in [0, 1] or uint8 -> ``(H, W, 3)`` for imshow."""
    if img.dtype == np.uint8:
        return img.transpose(1, 2, 0)
    img = img.astype(np.float32)
    if img.size and (img.min() < -1e-3 or img.max() > 1 + 1e-3):
        raise ValueError(f"draw_camera_detections: image of {name} has values in [{img.min():.3g}, {img.max():.3g}]; "
                         "pass [0, 1] floats or uint8 (undo the normalisation with unim2ae.viz.denormalize)")
    return np.clip(img, 0.0, 1.0).transpose(1, 2, 0)


def _camera_order(names: Sequence[str]) -> list[int]:
    """Grid order: the nuScenes layout (front row, back row) when the names are the six cameras, else as given."""
    short = [n.removeprefix("CAM_") for n in names]
    if sorted(short) == sorted(_CAMERA_LAYOUT):
        return [short.index(n) for n in _CAMERA_LAYOUT]
    return list(range(len(names)))


def camera_detections_figure(images, lidar2img, boxes, labels, camera_names: Sequence[str] | None = None, *,
                             pred_boxes=None, pred_scores=None, pred_labels=None, score_threshold: float = 0.3,
                             title: str | None = None):
    """The camera grid as a matplotlib ``Figure`` (see :func:`draw_camera_detections`).

    ``fig.axes[k]`` shows camera ``_camera_order(names)[k]`` with pixel ``(i, j)`` covering
    ``u in [i, i+1)``, ``v in [j, j+1)`` (the projection's convention).
    """
    from matplotlib.collections import LineCollection

    if isinstance(images, torch.Tensor) and images.dtype == torch.uint8:
        imgs = images.detach().cpu().numpy()  # _np would turn it into floats in 0..255
    else:
        imgs = _np(images)
    l2i = torch.as_tensor(lidar2img).float()
    if imgs.ndim != 4 or imgs.shape[1] != 3 or l2i.shape != (imgs.shape[0], 4, 4):
        raise ValueError(f"draw_camera_detections: images must be (Ncam, 3, H, W) and lidar2img (Ncam, 4, 4), got "
                         f"{imgs.shape} and {tuple(l2i.shape)}")
    ncam, _, h, w = imgs.shape
    names = list(camera_names) if camera_names is not None else [f"cam {i}" for i in range(ncam)]
    if len(names) != ncam:
        raise ValueError(f"draw_camera_detections: {len(names)} camera names for {ncam} images")
    gt = _check_boxes(boxes, "draw_camera_detections").cpu()
    gt_lab = _labels(labels, gt.shape[0], "draw_camera_detections (ground truth)")
    if pred_boxes is None:
        pred, pred_lab, n_pred = gt[:0], gt_lab[:0], 0
    else:
        pred, pred_lab, n_pred = _predictions(pred_boxes, pred_scores, pred_labels, score_threshold,
                                              "draw_camera_detections (predictions)")
        pred = pred.cpu()

    ncol = min(3, ncam)
    nrow = math.ceil(ncam / ncol)
    cell_w = 5.0
    fig = _figure(ncol * cell_w, nrow * (cell_w * h / w + 0.5) + 1.2)  # + a title per row, suptitle, legend
    axes = fig.subplots(nrow, ncol, squeeze=False).reshape(-1)
    for ax, i in zip(axes, _camera_order(names), strict=False):
        ax.imshow(_image_hwc(imgs[i], names[i]), extent=(0, w, h, 0), interpolation="nearest")
        counts = []
        for bx, color, lw, what in ((gt, None, 2.0, "gt"), (pred, pred_lab, 1.4, "pred")):
            seg, vis = project_box_edges(bx, l2i[i].cpu(), w, h)
            seg, vis = seg.numpy(), vis.numpy()
            per_box = np.repeat(np.arange(len(bx)), 12).reshape(-1, 12)[vis]
            colors = [GT_COLOR] * len(per_box) if color is None else [CLASS_COLORS[color[b]] for b in per_box]
            ax.add_collection(LineCollection(seg[vis], colors=colors, linewidths=lw, zorder=3 if color is None else 4))
            counts.append(f"{len(np.unique(per_box))} {what}")
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"{names[i].removeprefix('CAM_')}: {', '.join(counts)}", fontsize=_FONT)
    for ax in axes[ncam:]:
        ax.set_axis_off()
    head = f"{title}\n" if title else ""
    fig.suptitle(f"{head}{len(gt_lab)} ground-truth boxes (black), {len(pred_lab)} of {n_pred} predictions with "
                 f"score >= {score_threshold:g} (class colours)", fontsize=_FONT + 1)
    fig.legend(handles=_legend_handles(gt_lab, pred_lab), loc="lower center", ncol=4, fontsize=_FONT - 1)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    return fig


def draw_camera_detections(images, lidar2img, boxes, labels, path: str | Path,
                           camera_names: Sequence[str] | None = None, *, pred_boxes=None, pred_scores=None,
                           pred_labels=None, score_threshold: float = 0.3, title: str | None = None) -> Path:
    """Write the box edges projected into every camera, one panel per camera.

    Ground truth (``boxes``, ``labels``) is drawn in :data:`GT_COLOR`, the optional predictions with
    ``score >= score_threshold`` in their class colour. Only edges with both corners in front of a camera
    are drawn (:func:`project_box_edges`), clipped to the image. Six nuScenes cameras are laid out as
    around the car (front row FRONT_LEFT, FRONT, FRONT_RIGHT; back row BACK_LEFT, BACK, BACK_RIGHT).

    Args:
        images: ``(Ncam, 3, H, W)`` float in [0, 1] or uint8 (undo ImageNet normalisation first).
        lidar2img: ``(Ncam, 4, 4)`` LiDAR -> augmented image pixels (as in ``Sample.lidar2img``).
        boxes: ``(M, 9)`` ground truth; labels: ``(M,)`` indices into ``DETECTION_CLASSES``.
        path: output PNG.
        camera_names: ``Ncam`` names (``CAM_`` prefix optional).
        pred_boxes, pred_scores, pred_labels: optional ``(N, 9)``, ``(N,)``, ``(N,)`` predictions.
    """
    fig = camera_detections_figure(images, lidar2img, boxes, labels, camera_names, pred_boxes=pred_boxes,
                                   pred_scores=pred_scores, pred_labels=pred_labels,
                                   score_threshold=score_threshold, title=title)
    return _save(fig, path)
