"""``unim2ae visualize --checkpoint CKPT --out DIR``: pictures of a pre-training or a fine-tuning checkpoint.

Pre-training, per sample: ``cam_<i>.png`` (a row per camera: original / masked / reconstruction /
reconstruction with the visible patches pasted in) and ``lidar_bev_<i>.png`` (input points; the masked voxels'
true and predicted points, full range and zoomed; predicted occupancy of the masked and fake voxels); masks are
drawn from ``--seed``.

Detection, per sample: ``det_bev_<i>.png`` (predicted boxes by class over the points, ground truth in black) and
``det_cam_<i>.png`` (both projected into the six cameras); predictions below ``--score-threshold`` are not drawn.

Segmentation, per sample: ``seg_<i>.png`` (per map class, the ground-truth raster beside the predicted
probability, over the points; x to the right, y up).

All: ``loss_curve.png`` from the run's ``metrics.jsonl``. Samples use the deterministic test pipeline.
"""

from __future__ import annotations

HELP = ("write pictures of a checkpoint: reconstructions (pre-training), boxes (detection) or map rasters "
        "(segmentation), and the loss curve")


def add_arguments(parser) -> None:
    parser.add_argument("--checkpoint", required=True, help="checkpoint directory, or a run directory (newest)")
    parser.add_argument("--data", default=None, help="dataroot (default: the one in the checkpoint's config)")
    parser.add_argument("--version", default=None, help="table folder (default: the checkpoint's)")
    parser.add_argument("--split", default=None, help="split (default: the checkpoint's)")
    parser.add_argument("--out", required=True, help="output folder for the PNGs")
    parser.add_argument("--samples", type=int, default=1, help="how many samples to draw (default 1)")
    parser.add_argument("--first", type=int, default=0, help="index of the first sample (default 0)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the masks (pre-training)")
    parser.add_argument("--score-threshold", type=float, default=0.3,
                        help="draw predicted boxes with at least this score (detection)")


# ---- outputs -> pictures (pure tensor math) -------------------------------------------------------
def camera_reconstruction(images, mask, pred, patch: int, norm_pix: bool, eps: float):
    """Reconstructed images and removed-pixel masks of one sample.

    Args:
        images: ``(Ncam, 3, H, W)`` network inputs; mask: ``(Ncam, h·w)`` bool removed cells;
        pred: ``(Ncam, h·w, p·p·3)`` decoder output (norm-pix space when ``norm_pix``).
    Returns:
        recon ``(Ncam, 3, H, W)`` in the inputs' normalised space, removed ``(Ncam, H, W)`` bool.
    """
    from unim2ae.models.camera.losses import patchify, unpatchify
    from unim2ae.models.camera.masking import upsample_mask

    h, w = images.shape[-2] // patch, images.shape[-1] // patch
    pred = pred.float()
    if norm_pix:  # undo the per-patch standardisation with the true patch's statistics (official vis_image)
        target = patchify(images.float(), patch)
        mean = target.mean(dim=-1, keepdim=True)
        var = target.var(dim=-1, keepdim=True, unbiased=True)
        pred = pred * (var + eps).sqrt() + mean
    return unpatchify(pred, (h, w), patch), upsample_mask(mask, (h, w), patch)


def lidar_reconstruction(dec, pred, grid, sample: int = 0) -> dict:
    """Masked voxels' true and predicted points (metres) and the occupancy BEV of one sample.

    Args:
        dec: :class:`~unim2ae.models.unim2ae.LidarDecoderOutput`; pred: the LiDAR predictions;
        grid: the LiDAR :class:`~unim2ae.geometry.VoxelGrid`; sample: batch index.
    Returns:
        ``gt_xyz (Q, 3)``, ``pred_xyz (R, 3)``, ``occupancy (X, Y)`` (NaN where no masked/fake voxel).
    """
    import torch

    in_sample = dec.coords_bzyx[:, 0] == sample
    rows = (dec.masked & in_sample).nonzero()[:, 0]
    coords = dec.coords_bzyx[rows]
    gt = grid.offsets_to_xyz(dec.targets.points[rows], coords)[~dec.targets.padding[rows]]
    predicted = grid.offsets_to_xyz(pred.points[rows], coords).reshape(-1, 3)
    hidden = (~dec.visible & in_sample).nonzero()[:, 0]
    gx, gy, _ = grid.grid_size
    occ = torch.full((gx * gy,), float("nan"))
    c = dec.coords_bzyx[hidden].cpu()
    prob = torch.sigmoid(pred.occupancy_logit[hidden].float()).cpu()
    cell = c[:, 3] * gy + c[:, 2]  # (x, y) cell, max over z
    occ = occ.scatter_reduce(0, cell, prob, reduce="amax", include_self=False)
    return {"gt_xyz": gt, "pred_xyz": predicted, "occupancy": occ.view(gx, gy)}


def draw_sample(model, cfg, sample, out_dir, name: str, generator) -> list:
    """Run ``model`` on one sample and write its pictures; returns the written paths."""
    from pathlib import Path

    import torch

    from unim2ae import viz
    from unim2ae.data.batch import collate
    from unim2ae.data.nuscenes import CAMERAS

    batch = collate([sample])
    with torch.no_grad():
        out = model(batch, generator=generator)
    out_dir = Path(out_dir)
    written = []
    losses = ", ".join(f"{k} {v.item():.3f}" for k, v in out.terms.items() if k.startswith("lidar"))
    if out.camera_pred is not None:
        c = cfg.model.camera
        recon, removed = camera_reconstruction(batch.images[0], out.camera_mask, out.camera_pred, c.stride,
                                               c.norm_pix_loss, c.norm_pix_eps)
        names = list(CAMERAS)[: batch.images.shape[1]]
        written.append(viz.plot_camera_reconstruction(
            batch.images[0], removed, recon, cfg.data.mean, cfg.data.std, out_dir / f"cam_{name}.png", names=names,
            title=f"sample {sample.token[:8]}: camera reconstruction ({c.mask_ratio:.0%} of patches removed)"))
    if out.lidar is not None:
        grid = cfg.model.lidar.grid
        rec = lidar_reconstruction(out.lidar, out.lidar_predictions, grid)
        pts = batch.points[:, :3]
        pts = pts[grid.in_range(pts)]
        x0, y0, _ = grid.min_xyz
        x1, y1, _ = grid.max_xyz
        written.append(viz.plot_lidar_bev(
            pts, rec["gt_xyz"], rec["pred_xyz"], (x0, y0, x1, y1), out_dir / f"lidar_bev_{name}.png",
            occupancy=rec["occupancy"], zoom=min(15.0, (x1 - x0) / 4),
            title=f"sample {sample.token[:8]}: LiDAR reconstruction\n{losses}"))
    return written


def source_of(args, source):
    """The checkpoint's data source with ``--data`` / ``--version`` / ``--split`` applied where given."""
    import dataclasses

    return dataclasses.replace(source, root=args.data or source.root, version=args.version or source.version,
                               split=source.split if args.split is None else args.split)


def draw_detections(model, cfg, sample, out_dir, name: str, score_threshold: float) -> list:
    """Detect on one sample and write its BEV and camera pictures; returns the written paths."""
    from pathlib import Path

    import torch

    from unim2ae import viz, viz_detection
    from unim2ae.data.batch import collate
    from unim2ae.data.nuscenes import CAMERAS

    det = model.detect(collate([sample]))[0]
    grid = cfg.model.lidar.grid
    (x0, y0, _), (x1, y1, _) = grid.min_xyz, grid.max_xyz
    out_dir = Path(out_dir)
    title = f"sample {sample.token[:8]}: {len(sample.boxes)} GT boxes"
    written = [viz_detection.draw_bev_detections(
        sample.points, sample.boxes, sample.labels, det.boxes, det.scores, det.labels, out_dir / f"det_bev_{name}.png",
        xy_range=(x0, y0, x1, y1), score_threshold=score_threshold, title=title)]
    if sample.images.shape[0]:
        base = cfg.data.base
        imgs = torch.stack([torch.from_numpy(viz.denormalize(im, base.mean, base.std)).permute(2, 0, 1)
                            for im in sample.images])
        written.append(viz_detection.draw_camera_detections(
            imgs, sample.lidar2img, sample.boxes, sample.labels, out_dir / f"det_cam_{name}.png", list(CAMERAS),
            pred_boxes=det.boxes, pred_scores=det.scores, pred_labels=det.labels, score_threshold=score_threshold,
            title=title))
    return written


def run_detection(args, ck) -> int:
    import dataclasses

    from unim2ae.downstream import run_config as frc
    from unim2ae.train.checkpoint import load_weights

    # bad configs and data raise the project's errors: the CLI's error boundary names them (exit 2 / 3)
    cfg = frc.loads(ck.config_yaml, f"{ck.path}/config.yaml")
    src = source_of(args, cfg.source)
    # the camera pictures need the images even when the detector reads none
    cfg = dataclasses.replace(cfg, source=src, data=dataclasses.replace(cfg.data, load_images=True))
    dataset = frc.build_dataset(cfg, train=False)
    model = frc.build_model(cfg)
    load_weights(model, ck.weights, ck.path)
    model.eval()
    written = []
    for i in range(args.first, min(len(dataset), args.first + args.samples)):
        written += draw_detections(model, cfg, dataset[i], args.out, str(i), args.score_threshold)
    return _finish(args, ck, written, "detection fine-tuning loss")


def run_segmentation(args, ck) -> int:
    """``seg_<i>.png`` per sample: each map class's ground truth beside the predicted probability
    (:mod:`unim2ae.viz_segmentation`)."""
    import dataclasses

    from unim2ae import viz_segmentation
    from unim2ae.downstream import run_config as frc
    from unim2ae.train.checkpoint import load_weights

    cfg = frc.loads_any(ck.config_yaml, f"{ck.path}/config.yaml")
    cfg = dataclasses.replace(cfg, source=source_of(args, cfg.source))
    dataset = frc.build_segmentation_dataset(cfg, train=False)
    model = frc.build_segmenter(cfg)
    load_weights(model, ck.weights, ck.path)
    model.eval()
    written = []
    for i in range(args.first, min(len(dataset), args.first + args.samples)):
        written += viz_segmentation.draw_sample(model, cfg, dataset[i], args.out, str(i))
    return _finish(args, ck, written, "segmentation fine-tuning loss")


def _finish(args, ck, written: list, what: str) -> int:
    from pathlib import Path

    from unim2ae import viz
    from unim2ae.train.logging import METRICS

    metrics = ck.path.parent.parent / METRICS
    if metrics.is_file():
        try:
            written.append(viz.plot_loss_curve(metrics, Path(args.out) / "loss_curve.png",
                                               title=f"{ck.path.parent.parent.name}: {what}"))
        except ValueError as e:  # no finite loss logged yet
            print(f"visualize: no loss curve: {e}")
    for p in written:
        print(f"wrote {p}")
    return 0


def run(args) -> int:
    import dataclasses
    from pathlib import Path

    import torch
    import yaml

    from unim2ae.config import ConfigError
    from unim2ae.train import run_config as rc
    from unim2ae.train.checkpoint import load_checkpoint, load_weights

    ck = load_checkpoint(args.checkpoint, with_state=False)
    try:
        meta = yaml.safe_load(ck.config_yaml)
    except yaml.YAMLError as e:
        raise ConfigError(f"{ck.path}/config.yaml: {e}") from e
    if isinstance(meta, dict) and meta.get("task") == "detection":
        return run_detection(args, ck)
    if isinstance(meta, dict) and meta.get("task") == "segmentation":
        return run_segmentation(args, ck)
    # bad configs and data raise the project's errors: the CLI's error boundary names them (exit 2 / 3)
    cfg = rc.loads(ck.config_yaml, f"{ck.path}/config.yaml")
    cfg = dataclasses.replace(cfg, source=source_of(args, cfg.source))
    dataset = rc.build_dataset(cfg, train=False)
    model = rc.build_model(cfg)
    load_weights(model, ck.weights, ck.path)
    model.eval()
    out = Path(args.out)
    written = []
    generator = torch.Generator().manual_seed(args.seed)
    last = min(len(dataset), args.first + args.samples)
    for i in range(args.first, last):
        written += draw_sample(model, cfg, dataset[i], out, str(i), generator)
    return _finish(args, ck, written, "pre-training loss")
