"""Camera branch: masked Swin-T over visible tokens, full grid with mask tokens, pixel decoder, norm-pix loss."""

from unim2ae.models.camera.branch import CameraBranch, CameraBranchOutput
from unim2ae.models.camera.config import CameraConfig
from unim2ae.models.camera.decoder import PixelDecoder
from unim2ae.models.camera.masking import MaskTokenGrid, random_grid_mask, tokens_to_grid
from unim2ae.models.camera.swin import CameraEncoding, MaskedSwin
from unim2ae.models.camera.weights import LoadReport, load_swin_weights

__all__ = [
    "CameraBranch",
    "CameraBranchOutput",
    "CameraConfig",
    "CameraEncoding",
    "LoadReport",
    "MaskTokenGrid",
    "MaskedSwin",
    "PixelDecoder",
    "load_swin_weights",
    "random_grid_mask",
    "tokens_to_grid",
]
