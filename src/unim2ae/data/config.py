"""Data pipeline configuration: image size, augmentation ranges, sweeps, filters, normalisation.

The voxel range is not here: the dataset takes a :class:`~unim2ae.geometry.VoxelGrid` and derives the
data range filter from it (``range_margin`` inside the model range, reference §1.2 step 8).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

# Final stride of the camera encoder (Swin-T: 4-px patches, three 2x mergings): network images are
# whole multiples of it. ``CameraConfig.stride`` derives the same number from the encoder's structure.
IMAGE_STRIDE = 32
# Width in px of the nuScenes camera images the presets' resize factors are written for (1600 x 900).
REFERENCE_IMAGE_WIDTH = 1600


@dataclass(frozen=True)
class DataConfig:
    """Everything the data pipeline needs besides the voxel grid (defaults = the official config).

    Attributes:
        image_size: ``(H, W)`` network input; both divisible by :data:`IMAGE_STRIDE` (32).
        resize_lim: per-camera training resize ``r ~ U(lo, hi)`` of the original image.
        test_resize: the deterministic resize of the test setting (crop centred horizontally).
        bot_pct_lim: fraction of the resized height cut from the bottom, ``U(lo, hi)`` (0 = keep bottom).
        flip_prob: per-camera horizontal flip probability (training).
        rot_lim_deg: per-camera image rotation ``U(lo, hi)`` degrees, counter-clockwise about the image
            centre, after the flip (training; official fine-tuning ``(-5.4, 5.4)``, pre-training none).
        rot_lim: LiDAR rotation about z, ``U(lo, hi)`` radians.
        scale_lim: LiDAR uniform scale ``U(lo, hi)``.
        bev_flip_prob: LiDAR BEV flip of y (drawn independently of the image flips).
        num_sweeps: previous sweeps added to the key frame (10 frames in total by default).
        random_sweeps: in training, pick ``num_sweeps`` of the available sweeps at random when there
            are more (mmdet3d's training default); off: the most recent ones, as the official
            pre-training config does (``test_mode=True`` in its train pipeline too).
        pad_empty_sweeps: when a keyframe has no sweep at all, repeat its key frame ``num_sweeps``
            times (the official ``pad_empty_sweeps``); off by default: such a keyframe simply has
            fewer points.
        close_radius: the square ``|x| < r and |y| < r`` filter applied to every frame in its own
            sensor frame (removes the ego vehicle's roof returns).
        range_margin: metres the data range filter sits inside the voxel grid's range.
        shuffle_points: shuffle the points in training (the official ``PointShuffle``).
        filter_boxes: keep only detection-class boxes with at least ``box_min_lidar_points`` LiDAR
            points (the official ``num_lidar_pts > 0`` mask) whose centre is inside the BEV data range.
        jpeg_draft: decode JPEGs at reduced size (DCT scaling) when the resize allows it.
        check_projection: raise when a camera's calibration projects no key-frame point into its image.
        mean, std: ImageNet normalisation of RGB in ``[0, 1]``.
    """

    image_size: tuple[int, int] = (256, 704)
    resize_lim: tuple[float, float] = (0.44, 0.61)
    test_resize: float = 0.48
    bot_pct_lim: tuple[float, float] = (0.0, 0.0)
    flip_prob: float = 0.5
    rot_lim_deg: tuple[float, float] = (0.0, 0.0)
    rot_lim: tuple[float, float] = (-0.3925, 0.3925)
    scale_lim: tuple[float, float] = (0.95, 1.05)
    bev_flip_prob: float = 0.5
    num_sweeps: int = 9
    random_sweeps: bool = False
    pad_empty_sweeps: bool = False
    close_radius: float = 2.0
    range_margin: float = 0.05
    shuffle_points: bool = True
    filter_boxes: bool = True
    box_min_lidar_points: int = 1
    jpeg_draft: bool = True
    check_projection: bool = True
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)

    def __post_init__(self) -> None:
        h, w = self.image_size
        if h <= 0 or w <= 0 or h % IMAGE_STRIDE or w % IMAGE_STRIDE:
            raise ValueError(f"DataConfig.image_size {self.image_size} must be positive multiples of {IMAGE_STRIDE}")
        object.__setattr__(self, "rot_lim_deg", tuple(float(v) for v in self.rot_lim_deg))
        for name in ("resize_lim", "rot_lim", "rot_lim_deg", "scale_lim", "bot_pct_lim"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"DataConfig.{name} = {(lo, hi)}: low > high")
        if self.resize_lim[0] <= 0 or self.test_resize <= 0 or self.scale_lim[0] <= 0:
            raise ValueError("DataConfig resize and scale factors must be > 0")
        if not (0 <= self.flip_prob <= 1 and 0 <= self.bev_flip_prob <= 1):
            raise ValueError("DataConfig flip probabilities must be in [0, 1]")
        if self.num_sweeps < 0 or self.close_radius < 0 or self.range_margin < 0:
            raise ValueError("DataConfig num_sweeps, close_radius and range_margin must be >= 0")

    @classmethod
    def paper(cls) -> DataConfig:
        """The official pre-training pipeline (reference §1.2, §13): 256x704 images of 1600x900."""
        return cls()

    @classmethod
    def tiny(cls) -> DataConfig:
        """Half-size images (128x352 from 1600x900: every resize factor halved), 2 sweeps; for CPU runs."""
        return cls(image_size=(128, 352), resize_lim=(0.22, 0.305), test_resize=0.24, num_sweeps=2)

    def for_source_width(self, width: int, reference_width: int = REFERENCE_IMAGE_WIDTH) -> DataConfig:
        """The same augmentation for images stored ``width`` px wide instead of ``reference_width``
        (:data:`REFERENCE_IMAGE_WIDTH`, 1600): every resize factor is scaled by ``reference_width / width``
        (the crop keeps its size), so a 1600-px-wide preset works on e.g. an 800-px synthetic world."""
        f = reference_width / width
        lo, hi = self.resize_lim
        return replace(self, resize_lim=(lo * f, hi * f), test_resize=self.test_resize * f)
