"""Camera parts: the encoder (Swin-T over all tokens, or the visible ones given a mask), and the pre-training
mask-token grid, pixel decoder and norm-pix loss that ``UniM2AE`` composes around it."""

from unim2ae.models.camera.config import CameraConfig
from unim2ae.models.camera.decoder import PixelDecoder
from unim2ae.models.camera.masking import MaskTokenGrid, random_grid_mask, tokens_to_grid
from unim2ae.models.camera.swin import CameraEncoding, MaskedSwin
from unim2ae.models.camera.weights import LoadReport, load_swin_weights

__all__ = [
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
