"""Configuration of the camera branch: masked Swin-T encoder, pixel decoder and norm-pix loss.

Image sizes are never stored here: every module reads them from its input tensors, so any
``H, W`` divisible by the final stride (32 for Swin-T) works.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CameraConfig:
    """Hyper-parameters of the camera branch (defaults = the official Swin-T pre-training setup).

    Encoder (official ``MAESwinEncoder``): patch 4, dim 96, depths [2,2,6,2], heads [3,6,12,24],
    window 7, MLP ratio 4, qkv bias, LayerNorm eps 1e-6, no absolute position embedding, no drop-path.
    Masking: 75 % of the final-stride grid cells removed (``shared_mask`` = the official one mask
    for all cameras and samples; default is one mask per image).
    Decoder (official ``MAESwinDecoder``): 512-d, 1 block, 16 heads, MLP ratio 4, fixed 2-D sin-cos
    positions, linear to ``stride² · in_chans`` per final-stride cell; norm-pix targets.
    """

    in_chans: int = 3
    patch_size: int = 4
    embed_dim: int = 96
    depths: tuple[int, ...] = (2, 2, 6, 2)
    num_heads: tuple[int, ...] = (3, 6, 12, 24)
    window_size: int = 7
    mlp_ratio: float = 4.0
    qkv_bias: bool = True
    norm_eps: float = 1e-6
    # window-attention padding buckets (tokens per window); None = derived from the window size
    attn_buckets: tuple[int, ...] | None = None
    # activation checkpointing of every Swin block while training (official use_checkpoint=True)
    checkpoint: bool = False
    # stages whose (pre-downsample) maps are also returned as dense features, for an FPN (official
    # downstream: (1, 2, 3) = /8, /16, /32 at 192/384/768 for Swin-T); () = final tokens only
    out_stages: tuple[int, ...] = ()
    # stochastic depth: the rate of the last block, linearly spaced from 0 at the first block (mmdet's rule); training
    # only, one draw per image and residual branch. Official pre-training 0; fine-tuning 0.2 (det) / 0.3 (seg)
    drop_path: float = 0.0

    mask_ratio: float = 0.75
    shared_mask: bool = False

    decoder_dim: int = 512
    decoder_depth: int = 1
    decoder_heads: int = 16
    decoder_mlp_ratio: float = 4.0
    mask_token_std: float = 0.02

    norm_pix_loss: bool = True
    norm_pix_eps: float = 1e-6

    def __post_init__(self) -> None:
        depths, heads = tuple(int(d) for d in self.depths), tuple(int(h) for h in self.num_heads)
        object.__setattr__(self, "depths", depths)
        object.__setattr__(self, "num_heads", heads)
        if self.attn_buckets is not None:
            object.__setattr__(self, "attn_buckets", tuple(int(b) for b in self.attn_buckets))
        out_stages = tuple(int(s) for s in self.out_stages)
        object.__setattr__(self, "out_stages", out_stages)
        if list(out_stages) != sorted(set(out_stages)) or any(not 0 <= s < len(depths) for s in out_stages):
            raise ValueError(f"CameraConfig: out_stages {out_stages} must be increasing stage indices in "
                             f"[0, {len(depths)})")
        if len(depths) != len(heads) or not depths:
            raise ValueError(f"CameraConfig: depths {depths} and num_heads {heads} need the same non-zero length")
        if any(d < 1 for d in depths):
            raise ValueError(f"CameraConfig: every stage needs at least one block, got depths {depths}")
        for i, h in enumerate(heads):
            if self.stage_dim(i) % h:
                raise ValueError(f"CameraConfig: stage {i} dim {self.stage_dim(i)} is not divisible by {h} heads")
        if self.decoder_dim % self.decoder_heads:
            raise ValueError(
                f"CameraConfig: decoder_dim {self.decoder_dim} is not divisible by {self.decoder_heads} heads"
            )
        if self.decoder_dim % 4:
            raise ValueError(f"CameraConfig: decoder_dim {self.decoder_dim} must be divisible by 4 (2-D sin-cos)")
        if not 0.0 <= self.mask_ratio < 1.0:
            raise ValueError(f"CameraConfig: mask_ratio must be in [0, 1), got {self.mask_ratio}")
        if not 0.0 <= self.drop_path < 1.0:
            raise ValueError(f"CameraConfig: drop_path must be in [0, 1), got {self.drop_path}")
        if self.window_size < 1 or self.patch_size < 1:
            raise ValueError("CameraConfig: window_size and patch_size must be >= 1")

    # ---- derived numbers -------------------------------------------------------------------
    @property
    def num_stages(self) -> int:
        return len(self.depths)

    def stage_dim(self, stage: int) -> int:
        """Channels of stage ``stage`` (doubling at every patch merging)."""
        return self.embed_dim * 2**stage

    @property
    def out_dim(self) -> int:
        """Channels of the final-stage tokens (768 for Swin-T)."""
        return self.stage_dim(self.num_stages - 1)

    @property
    def stride(self) -> int:
        """Pixels per final-stage cell (32 for Swin-T); the mask grid and the decoder patch size."""
        return self.patch_size * 2 ** (self.num_stages - 1)

    # ---- presets ---------------------------------------------------------------------------
    @classmethod
    def paper(cls) -> CameraConfig:
        """The official Swin-T pre-training configuration."""
        return cls()

    @classmethod
    def tiny(cls) -> CameraConfig:
        """Same structure (4 stages, stride 32, shifted windows, merging), CPU-test sized."""
        return cls(
            embed_dim=16,
            depths=(1, 1, 2, 1),
            num_heads=(1, 2, 2, 4),
            window_size=4,
            decoder_dim=64,
            decoder_heads=2,
        )
