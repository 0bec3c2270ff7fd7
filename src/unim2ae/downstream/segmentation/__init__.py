"""BEV map segmentation fine-tuning: models, head, focal losses, map IoU (docs/segmentation.md)."""

from unim2ae.downstream.segmentation.decoder import LSSFPN, GeneralizedResNet, ResNetDecoder, ResNetDecoderConfig
from unim2ae.downstream.segmentation.head import BEVSegmentationHead, resample_bev, sample_grid
from unim2ae.downstream.segmentation.losses import SEGMENTATION_LOSS_NAMES, segmentation_losses, sigmoid_focal_loss
from unim2ae.downstream.segmentation.metrics import MAP_THRESHOLDS, MapIoU, MapIoUResult, confusion_counts
from unim2ae.downstream.segmentation.model import SegmentationConfig, SegmentationOutput, Segmenter

__all__ = [
    "BEVSegmentationHead",
    "GeneralizedResNet",
    "LSSFPN",
    "MAP_THRESHOLDS",
    "MapIoU",
    "MapIoUResult",
    "ResNetDecoder",
    "ResNetDecoderConfig",
    "SEGMENTATION_LOSS_NAMES",
    "SegmentationConfig",
    "SegmentationOutput",
    "Segmenter",
    "confusion_counts",
    "resample_bev",
    "sample_grid",
    "segmentation_losses",
    "sigmoid_focal_loss",
]
