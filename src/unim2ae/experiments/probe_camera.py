"""The camera side of the frozen map probe: the frozen camera encoder's image features, read on the ground.

The map probe of :mod:`.probe` reads the LiDAR encoder's BEV map. A camera encoder has no BEV map of its own: the
segmentation model lifts its image features with LSS, a view transform that is itself trained. So that the probe
measures the encoder and nothing learned after it, the camera probe lifts with a fixed one: the centre of every BEV
cell of the LiDAR grid is put on the ground (the plane ``z = 0`` of the ego frame, where the world's map lies:
:func:`~unim2ae.geometry.projection.ground_plane_points`), projected into each camera with the batch's
``lidar2img`` (test pipeline: the network's resized images), and each out-stage feature map of the frozen Swin is
sampled there bilinearly; the cameras that see the point are averaged, and a cell no camera sees is zeros (the
cells behind an object sample the object: the same for every encoder). The result is ``[N, C, X, Y]`` (x-major,
``C`` = the out stages' channels together) on the same grid and with the same rasters as the LiDAR map probe, so
:func:`.probe.fit_and_score` trains and scores it as it does the LiDAR features, and the two are comparable.

Axis names: ``N`` cameras (or keyframes where said), ``P`` points, ``C`` channels, ``X, Y`` grid cells.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from unim2ae.geometry.projection import ground_plane_points, in_image, project_points
from unim2ae.geometry.voxel_grid import VoxelGrid


def sample_at(maps: Sequence[torch.Tensor], uv: torch.Tensor, seen: torch.Tensor,
              image_size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear samples of each camera's feature maps at its pixels, averaged over the cameras that see a point.

    Args:
        maps: ``(N, C_s, h_s, w_s)`` per scale, each covering the whole ``W x H`` image (any stride).
        uv: ``(N, P, 2)`` pixel coordinates on the image (pixel ``(i, j)`` covers ``[i, i+1) x [j, j+1)``).
        seen: ``(N, P)`` bool: camera ``n`` sees point ``p``.
        image_size: ``(W, H)`` of the image the pixels belong to.

    Returns:
        ``feats (P, sum C_s)`` fp32 (zeros where no camera sees the point), ``count (P,)`` cameras that see it.
    """
    W, H = image_size
    N, P = seen.shape
    grid = torch.stack([2 * uv[..., 0] / W - 1, 2 * uv[..., 1] / H - 1], dim=-1).float().view(N, 1, P, 2)
    per = [F.grid_sample(m.float(), grid, mode="bilinear", align_corners=False).view(N, m.shape[1], P) for m in maps]
    w = seen.float().unsqueeze(1)  # [N, 1, P]
    count = seen.sum(0)
    feats = (torch.cat(per, dim=1) * w).sum(0) / count.clamp(min=1).float()
    return feats.t().contiguous(), count


def ground_features(maps: Sequence[torch.Tensor], lidar2img: torch.Tensor, ego_from_lidar: torch.Tensor,
                    grid: VoxelGrid, image_size: tuple[int, int]) -> torch.Tensor:
    """One keyframe's camera features on the ground under each BEV cell of ``grid``: ``[C, X, Y]`` x-major.

    Args:
        maps: ``(Ncam, C_s, h_s, w_s)`` per scale; lidar2img ``(Ncam, 4, 4)`` (augmented LiDAR -> image pixels).
        ego_from_lidar: ``(4, 4)`` ``lidar2ego @ inv(lidar_aug)``.
    """
    centres = grid.dense_centers()[:, :, 0, :2]  # [X, Y, 2] x-major
    X, Y = centres.shape[:2]
    xyz = ground_plane_points(centres.reshape(-1, 2).double(), ego_from_lidar.double()).float()  # [P, 3]
    uv, _, front = project_points(xyz.unsqueeze(0), lidar2img)  # [Ncam, P, 2]
    seen = in_image(uv, front, *image_size)
    feats, _ = sample_at(maps, uv, seen, image_size)
    return feats.t().reshape(-1, X, Y)


@torch.no_grad()
def camera_features(segmenter, dataset, grid: VoxelGrid, map_truth) -> tuple[torch.Tensor, torch.Tensor]:
    """The frozen camera encoder's ground features and the map rasters of every keyframe of ``dataset``.

    ``segmenter``: a :class:`~unim2ae.downstream.segmentation.model.Segmenter` (its ``camera`` Swin is read, nothing
    after it); ``dataset``: its test-mode dataset (images on); ``grid``: the LiDAR grid the rasters of
    ``map_truth`` (a :class:`~unim2ae.data.segmentation.ground_truth.MapGroundTruth` on
    :func:`.probe.raster_grid` of ``grid``) are drawn on.

    Returns ``(feats [N, C, X, Y] fp32, targets [N, 6, X, Y] bool)``, keyframes ``N``, x-major on ``grid``.
    """
    from unim2ae.data.batch import collate
    from unim2ae.experiments.probe import check_raster_grid, map_target

    check_raster_grid(map_truth, grid, "camera map probe")
    segmenter.eval()
    feats, targets = [], []
    for i in range(len(dataset)):
        batch = collate([dataset[i]])
        if batch.images.shape[1] == 0:
            raise ValueError("camera map probe: the dataset loads no images (data.load_images=false)")
        H, W = batch.images.shape[-2:]
        maps = segmenter.camera(batch.images[0]).features
        keyframe = dataset.keyframes[i]
        lidar_aug = batch.lidar_aug[0].double()
        ego_from_lidar = torch.tensor(keyframe.lidar2ego, dtype=torch.float64) @ torch.linalg.inv(lidar_aug)
        feats.append(ground_features(maps, batch.lidar2img[0], ego_from_lidar, grid, (int(W), int(H))))
        targets.append(map_target(map_truth, keyframe, lidar_aug))
    return torch.stack(feats), torch.stack(targets)
