"""Typed containers between the data pipeline and the model.

Axis names: ``P`` points, ``Ncam`` cameras, ``H, W`` network image size, ``M`` boxes.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import torch

POINT_FEATURES = ("x", "y", "z", "intensity", "dt")


@dataclass(frozen=True)
class Sample:
    """One keyframe ready for the model.

    Attributes:
        points: ``(P, 5)`` fp32 ``(x, y, z, intensity, dt)`` in the *augmented* key-LiDAR frame.
        images: ``(Ncam, 3, H, W)`` fp32, ImageNet-normalised, augmented per camera.
        lidar2img: ``(Ncam, 4, 4)`` fp32; maps augmented points onto augmented images
            (``img_aug @ lidar2img_raw @ inv(lidar_aug)``).
        img_aug: ``(Ncam, 4, 4)`` pixel transform of each camera's resize/crop/flip.
        lidar_aug: ``(4, 4)`` rotation/scale/flip applied to the points and boxes.
        boxes: ``(M, 9)`` fp32 ``(x, y, z, l, w, h, yaw, vx, vy)`` in the augmented LiDAR frame.
        labels: ``(M,)`` int64 class index: ``unim2ae.data.nuscenes.CLASSES`` in the pre-training dataset,
            ``unim2ae.downstream.detection.classes.DETECTION_CLASSES`` in the detection dataset.
        token: the nuScenes sample token.
        masks: ``(6, X, Y)`` bool BEV map rasters, x-major (segmentation only; ``None`` elsewhere).
    """

    points: torch.Tensor
    images: torch.Tensor
    lidar2img: torch.Tensor
    img_aug: torch.Tensor
    lidar_aug: torch.Tensor
    boxes: torch.Tensor
    labels: torch.Tensor
    token: str = ""
    masks: torch.Tensor | None = None


@dataclass(frozen=True)
class Batch:
    """A collated batch; points are ragged and concatenated with a batch index.

    Attributes:
        points: ``(P, 5)`` fp32, all samples concatenated.
        batch_idx: ``(P,)`` int64 sample index of each point (non-decreasing).
        images: ``(B, Ncam, 3, H, W)``; lidar2img / img_aug: ``(B, Ncam, 4, 4)``; lidar_aug ``(B, 4, 4)``.
        boxes / labels: per-sample lists (ragged).
        tokens: per-sample nuScenes tokens.
        masks: ``(B, 6, X, Y)`` bool BEV map rasters, x-major (segmentation), else ``None``.
    """

    points: torch.Tensor
    batch_idx: torch.Tensor
    images: torch.Tensor
    lidar2img: torch.Tensor
    img_aug: torch.Tensor
    lidar_aug: torch.Tensor
    boxes: list[torch.Tensor] = field(default_factory=list)
    labels: list[torch.Tensor] = field(default_factory=list)
    tokens: list[str] = field(default_factory=list)
    masks: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return int(self.images.shape[0])

    @property
    def image_size(self) -> tuple[int, int]:
        """``(H, W)`` of the network input images."""
        return int(self.images.shape[-2]), int(self.images.shape[-1])

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Batch:
        def move(v):
            if isinstance(v, torch.Tensor):
                return v.to(device, non_blocking=non_blocking)
            if isinstance(v, list):
                return [move(x) for x in v]
            return v

        return replace(self, **{f.name: move(getattr(self, f.name)) for f in fields(self)})

    def pin_memory(self) -> Batch:
        def pin(v):
            if isinstance(v, torch.Tensor):
                return v.pin_memory()
            if isinstance(v, list):
                return [pin(x) for x in v]
            return v

        return replace(self, **{f.name: pin(getattr(self, f.name)) for f in fields(self)})


def collate(samples: list[Sample]) -> Batch:
    """Stack fixed-size tensors, concatenate ragged points with a batch index."""
    if not samples:
        raise ValueError("collate: empty list of samples")
    batch_idx = torch.cat(
        [torch.full((s.points.shape[0],), i, dtype=torch.long) for i, s in enumerate(samples)]
    )
    return Batch(
        points=torch.cat([s.points for s in samples]),
        batch_idx=batch_idx,
        images=torch.stack([s.images for s in samples]),
        lidar2img=torch.stack([s.lidar2img for s in samples]),
        img_aug=torch.stack([s.img_aug for s in samples]),
        lidar_aug=torch.stack([s.lidar_aug for s in samples]),
        boxes=[s.boxes for s in samples],
        labels=[s.labels for s in samples],
        tokens=[s.token for s in samples],
        masks=_stack_masks(samples),
    )


def _stack_masks(samples: list[Sample]) -> torch.Tensor | None:
    have = [s.masks is not None for s in samples]
    if not any(have):
        return None
    if not all(have):
        raise ValueError("collate: some samples have map rasters and some do not")
    return torch.stack([s.masks for s in samples])
