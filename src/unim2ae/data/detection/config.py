"""Configuration of the detection fine-tuning data path (reference §2.1-§2.5, §9).

The point loader, the image pipeline and the normalisation are the pre-training ones
(:class:`~unim2ae.data.config.DataConfig` in ``base``); the global LiDAR augmentation, the box filters,
the GT paste, the label fraction and the image switch are here. ``base.rot_lim``, ``base.scale_lim``
and ``base.bev_flip_prob`` (the pre-training LiDAR augmentation) are not read by the detection dataset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from unim2ae.data.config import DataConfig
from unim2ae.data.detection.fraction import check_fraction
from unim2ae.data.detection.gt_database import OFFICIAL_SAMPLE_GROUPS


def official_base() -> DataConfig:
    """The fine-tuning point and image loader (reference §2.2 steps 1-3, 6, 10, 13, 15): 9 sweeps drawn at
    random in training (the 9 most recent at test, §13.2), empty sweeps padded, 1 m close filter, points
    strictly inside the range (no margin), image resize U(0.38, 0.55), test 0.48. A resize below 0.44
    makes a 1600-px image narrower than the 704-px crop: the crop starts at its left edge and the rest
    is black, as the official PIL crop pads it (reference §13.9)."""
    return DataConfig(
        resize_lim=(0.38, 0.55),
        test_resize=0.48,
        num_sweeps=9,
        random_sweeps=True,
        pad_empty_sweeps=True,
        close_radius=1.0,
        range_margin=0.0,
        shuffle_points=True,
    )


@dataclass(frozen=True)
class DetectionDataConfig:
    """Everything the detection dataset needs besides the voxel grid (defaults: the official LiDAR-only run).

    Attributes:
        base: points (sweeps, close filter, range margin, shuffle) and images (size, resize, flips).
        rot_lim: global rotation about z, ``U(lo, hi)`` rad.
        scale_lim: global uniform scale ``U(lo, hi)``.
        trans_std: global translation ``N(0, trans_std^2)`` per axis (m).
        flip_x_prob, flip_y_prob: independent BEV mirrors of x and of y.
        load_images: decode and augment the six images; off: the sample's image tensors are empty
            (``(0, 3, H, W)``, ``lidar2img``/``img_aug`` ``(0, 4, 4)``) -- the LiDAR-only detector.
        label_fraction: 0.2 / 0.4 / 0.6 / 0.8 / 1.0 of the training keyframes (reference §9).
        gt_paste_stop_epoch: the GT paste runs while ``epoch < gt_paste_stop_epoch`` (official 15 of 20
            for the LiDAR-only detector; -1 never, the fusion configs); needs a database.
        sample_groups: the paste's ``(class, objects per frame)``, in sampling order.
        db_min_points: database objects with fewer points are never pasted.
    """

    base: DataConfig = field(default_factory=official_base)
    rot_lim: tuple[float, float] = (-math.pi / 4, math.pi / 4)
    scale_lim: tuple[float, float] = (0.9, 1.1)
    trans_std: float = 0.5
    flip_x_prob: float = 0.5
    flip_y_prob: float = 0.5
    load_images: bool = True
    label_fraction: float = 1.0
    gt_paste_stop_epoch: int = 15
    sample_groups: tuple[tuple[str, int], ...] = OFFICIAL_SAMPLE_GROUPS
    db_min_points: int = 5

    def __post_init__(self) -> None:
        for name in ("rot_lim", "scale_lim"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"DetectionDataConfig.{name} = {(lo, hi)}: low > high")
        if self.scale_lim[0] <= 0 or self.trans_std < 0:
            raise ValueError("DetectionDataConfig.scale_lim must be > 0 and trans_std >= 0")
        if not (0 <= self.flip_x_prob <= 1 and 0 <= self.flip_y_prob <= 1):
            raise ValueError("DetectionDataConfig flip probabilities must be in [0, 1]")
        object.__setattr__(self, "label_fraction", check_fraction(self.label_fraction))
        if self.db_min_points < 0 or any(n < 0 for _, n in self.sample_groups):
            raise ValueError("DetectionDataConfig.db_min_points and sample_groups counts must be >= 0")

    @classmethod
    def paper(cls) -> DetectionDataConfig:
        """TransFusion-L-SST / UniM2AE-L (``sstv2.yaml``): GT paste in epochs 0-14; images skipped (the
        official pipeline loads them but the LiDAR-only model never reads them)."""
        return cls(load_images=False)

    @classmethod
    def fusion(cls) -> DetectionDataConfig:
        """BEVFusion-SST / UniM2AE (w/MMIM): images on (rotated ±5.4°), no GT paste (``gt_paste_stop_epoch -1``)."""
        return cls(base=replace(official_base(), rot_lim_deg=(-5.4, 5.4)), load_images=True, gt_paste_stop_epoch=-1)

    @classmethod
    def tiny(cls) -> DetectionDataConfig:
        """CPU runs: 2 sweeps, half-size images (as :meth:`DataConfig.tiny`), images off."""
        base = replace(official_base(), image_size=(128, 352), resize_lim=(0.22, 0.275), test_resize=0.24, num_sweeps=2)
        return cls(base=base, load_images=False)
