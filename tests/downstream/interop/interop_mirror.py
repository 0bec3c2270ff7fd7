"""Module trees with the official parameter names, to make "official-layout" state dicts (names and shapes from
hollow-503/UniM2AE ``Finetune/bevfusion`` (HEAD 4c5379e), mmcv ``ConvModule`` / ``BaseTransformerLayer`` and mmdet
2.x Swin, read for this project; written here, not copied). Only the structure matters for the state dicts; the
few ``forward``s follow the official computation where a test compares outputs.

Official trees mirrored (``name: children``):

- ``encoders.lidar.voxel_encoder`` DynamicVFE: ``vfe_layers.{i}.{linear (no bias), norm (BN1d)}``
- ``encoders.lidar.backbone`` SSTv2: ``block_list.{i}.encoder_list.{0,1}.{win_attn.self_attn (nn.MultiheadAttention),
  linear1, linear2, norm1, norm2}``, ``conv_layer.{k}.{0 Conv2d no bias, 1 BN2d, 2 ReLU}``
- ``decoder.backbone`` SECOND: ``blocks.{i}`` a flat Sequential (Conv, BN, ReLU) x (1 + layer_nums[i])
- ``decoder.neck`` SECONDFPN: ``deblocks.{i}.{0 conv/deconv, 1 BN, 2 ReLU}``
- ``heads.object`` TransFusionHead: ``shared_conv``, ``heatmap_head.{0 ConvModule(conv, bn), 1 Conv2d}``,
  ``class_encoding``, ``decoder.{l}.{self_attn, multihead_attn, linear1, linear2, norm1-3, self_posembed,
  cross_posembed}`` (posembed: ``position_embedding_head.{0 Conv1d, 1 BN1d, 2 ReLU, 3 Conv1d}``),
  ``prediction_heads.{l}.{center, height, dim, rot, vel, heatmap}.{0 ConvModule(conv, bn), 1 Conv1d}``
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from unim2ae.downstream.detection.classes import NUM_CLASSES
from unim2ae.downstream.detection.model import DetectorConfig


class ConvModuleMirror(nn.Module):
    """mmcv ConvModule(conv, norm, ReLU) with a norm: the conv has no bias; children ``conv``, ``bn``."""

    def __init__(self, conv: nn.Module, bn: nn.Module):
        super().__init__()
        self.conv, self.bn = conv, bn

    def forward(self, x):
        return F.relu(self.bn(self.conv(x)))


class VFELayer(nn.Module):
    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.norm = nn.BatchNorm1d(cout, eps=1e-3)
        self.linear = nn.Linear(cin, cout, bias=False)

    def forward(self, x):
        return F.relu(self.norm(self.linear(x)))


class DynamicVFE(nn.Module):
    def __init__(self, in_channels: int, feat_channels: tuple[int, ...]):
        super().__init__()
        widths = [in_channels + 6, *feat_channels]  # + cluster centre + voxel centre offsets
        self.vfe_layers = nn.ModuleList(
            VFELayer(cin * (2 if i else 1), cout) for i, (cin, cout) in enumerate(zip(widths[:-1], widths[1:]))
        )


class WinAttn(nn.Module):
    def __init__(self, d: int, heads: int):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, heads)


class EncoderLayer(nn.Module):
    """Post-norm SST layer over ONE window of tokens ``x (N, d)``, ``pos (N, d)``."""

    def __init__(self, d: int, heads: int, ffn: int):
        super().__init__()
        self.win_attn = WinAttn(d, heads)
        self.linear1, self.linear2 = nn.Linear(d, ffn), nn.Linear(ffn, d)
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)

    def forward(self, x, pos):
        q = (x + pos)[:, None]  # (N, 1, d): seq-first, one window
        x = self.norm1(x + self.win_attn.self_attn(q, q, x[:, None])[0][:, 0])
        return self.norm2(x + self.linear2(F.gelu(self.linear1(x))))


class ShiftBlock(nn.Module):
    def __init__(self, d: int, heads: int, ffn: int):
        super().__init__()
        self.encoder_list = nn.ModuleList([EncoderLayer(d, heads, ffn), EncoderLayer(d, heads, ffn)])


class SSTv2(nn.Module):
    """``conv3d``: the MMIM detector's attached convs (``Conv3d`` + ``naiveSyncBN3d``, dilation on all axes)."""

    def __init__(self, d: int, heads: int, ffn: int, blocks: int, attached: int, conv3d: bool = False):
        super().__init__()
        self.block_list = nn.ModuleList(ShiftBlock(d, heads, ffn) for _ in range(blocks))
        dil = (1, 1, 2)
        conv, bn = (nn.Conv3d, nn.BatchNorm3d) if conv3d else (nn.Conv2d, nn.BatchNorm2d)
        self.conv_layer = nn.ModuleList(
            nn.Sequential(conv(d, d, 3, padding=dil[k], dilation=dil[k], bias=False), bn(d, eps=1e-3), nn.ReLU())
            for k in range(attached)
        )


class SECOND(nn.Module):
    def __init__(self, cin: int, outs, nums, strides):
        super().__init__()
        blocks = []
        for c_in, c_out, n, s in zip([cin, *outs[:-1]], outs, nums, strides):
            layers = [nn.Conv2d(c_in, c_out, 3, stride=s, padding=1, bias=False), nn.BatchNorm2d(c_out, eps=1e-3),
                      nn.ReLU()]
            for _ in range(n):
                layers += [nn.Conv2d(c_out, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out, eps=1e-3),
                           nn.ReLU()]
            blocks.append(nn.Sequential(*layers))
        self.blocks = nn.ModuleList(blocks)

    def forward(self, x):
        outs = []
        for b in self.blocks:
            x = b(x)
            outs.append(x)
        return outs


class SECONDFPN(nn.Module):
    def __init__(self, ins, outs, strides):
        super().__init__()
        deblocks = []
        for c_in, c_out, s in zip(ins, outs, strides):
            if s > 1:
                up = nn.ConvTranspose2d(c_in, c_out, int(s), stride=int(s), bias=False)
            else:
                k = int(round(1 / s))
                up = nn.Conv2d(c_in, c_out, k, stride=k, bias=False)
            deblocks.append(nn.Sequential(up, nn.BatchNorm2d(c_out, eps=1e-3), nn.ReLU()))
        self.deblocks = nn.ModuleList(deblocks)

    def forward(self, feats):
        return torch.cat([d(f) for d, f in zip(self.deblocks, feats)], 1)


class PositionEmbeddingLearned(nn.Module):
    def __init__(self, d: int):
        super().__init__()
        self.position_embedding_head = nn.Sequential(nn.Conv1d(2, d, 1), nn.BatchNorm1d(d), nn.ReLU(),
                                                     nn.Conv1d(d, d, 1))

    def forward(self, xy):  # (B, N, 2) -> (B, d, N)
        return self.position_embedding_head(xy.transpose(1, 2))


class TransformerDecoderLayer(nn.Module):
    def __init__(self, d: int, heads: int, ffn: int):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, heads)
        self.multihead_attn = nn.MultiheadAttention(d, heads)
        self.linear1, self.linear2 = nn.Linear(d, ffn), nn.Linear(ffn, d)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.self_posembed, self.cross_posembed = PositionEmbeddingLearned(d), PositionEmbeddingLearned(d)

    def forward(self, query, key, query_pos, key_pos):
        """Official order: query ``[B, d, Q]``, key ``[B, d, P]``; seq-first attention inside."""
        q_pe = self.self_posembed(query_pos).permute(2, 0, 1)
        k_pe = self.cross_posembed(key_pos).permute(2, 0, 1)
        query, key = query.permute(2, 0, 1), key.permute(2, 0, 1)
        q = query + q_pe
        query = self.norm1(query + self.self_attn(q, q, q)[0])
        query = self.norm2(query + self.multihead_attn(query + q_pe, key + k_pe, key + k_pe)[0])
        query = self.norm3(query + self.linear2(F.relu(self.linear1(query))))
        return query.permute(1, 2, 0)


class FFN(nn.Module):
    """One attribute per head: ``Sequential(ConvModule(Conv1d, BN1d), Conv1d)`` (num_conv 2)."""

    HEADS = (("center", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2), ("heatmap", NUM_CLASSES))

    def __init__(self, d: int, head_conv: int):
        super().__init__()
        for name, n in self.HEADS:
            setattr(self, name, nn.Sequential(
                ConvModuleMirror(nn.Conv1d(d, head_conv, 1, bias=False), nn.BatchNorm1d(head_conv)),
                nn.Conv1d(head_conv, n, 1),
            ))

    def forward(self, x):
        return {name: getattr(self, name)(x) for name, _ in self.HEADS}


class TransFusionHead(nn.Module):
    def __init__(self, cin: int, d: int, heads: int, ffn: int, head_conv: int):
        super().__init__()
        self.shared_conv = nn.Conv2d(cin, d, 3, padding=1, bias=True)
        self.heatmap_head = nn.Sequential(
            ConvModuleMirror(nn.Conv2d(d, d, 3, padding=1, bias=False), nn.BatchNorm2d(d)),
            nn.Conv2d(d, NUM_CLASSES, 3, padding=1),
        )
        self.class_encoding = nn.Conv1d(NUM_CLASSES, d, 1)
        self.decoder = nn.ModuleList([TransformerDecoderLayer(d, heads, ffn)])
        self.prediction_heads = nn.ModuleList([FFN(d, head_conv)])


class OfficialTransFusionLSST(nn.Module):
    """``BEVFusion_SST`` with only the LiDAR encoder (``lidar/sstv2.yaml``), sized by our :class:`DetectorConfig`."""

    def __init__(self, cfg: DetectorConfig):
        super().__init__()
        lc, b, h = cfg.lidar, cfg.bev, cfg.head
        self.encoders = nn.ModuleDict({"lidar": nn.ModuleDict({
            "voxel_encoder": DynamicVFE(lc.point_features, lc.vfe_channels),
            "backbone": SSTv2(lc.d_model, lc.num_heads, lc.ffn_dim, lc.encoder_blocks, cfg.attached_convs),
        })})
        self.decoder = nn.ModuleDict({
            "backbone": SECOND(b.in_channels, b.out_channels, b.layer_nums, b.layer_strides),
            "neck": SECONDFPN(b.out_channels, b.fpn_out_channels, b.upsample_strides),
        })
        self.heads = nn.ModuleDict({"object": TransFusionHead(
            b.out_channels_total, h.hidden_channel, h.num_heads, h.ffn_channel, h.head_conv)})


class MmdetSwin(nn.Module):
    """mmdet 2.x ``SwinTransformer`` names (the fine-tuned camera backbone): ``patch_embed.{projection, norm}``,
    ``stages.{i}.blocks.{j}.{norm1, attn.w_msa.{qkv, proj, relative_position_bias_table,
    relative_position_index}, norm2, ffn.layers.{0.0, 1}}``, ``stages.{i}.downsample.{norm LN(4C), reduction
    Linear(4C, 2C, no bias)}``, one ``norm{s}`` per out index, no final norm."""

    def __init__(self, cfg):
        super().__init__()
        w, C = cfg.window_size, cfg.embed_dim
        self.patch_embed = nn.Module()
        self.patch_embed.projection = nn.Conv2d(cfg.in_chans, C, cfg.patch_size, cfg.patch_size)
        self.patch_embed.norm = nn.LayerNorm(C)
        self.stages = nn.ModuleList()
        for i, (depth, heads) in enumerate(zip(cfg.depths, cfg.num_heads)):
            d, hidden = C * 2**i, int(C * 2**i * cfg.mlp_ratio)
            stage = nn.Module()
            stage.blocks = nn.ModuleList()
            for _ in range(depth):
                b = nn.Module()
                b.norm1, b.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
                b.attn = nn.Module()
                b.attn.w_msa = nn.Module()
                b.attn.w_msa.relative_position_bias_table = nn.Parameter(torch.zeros((2 * w - 1) ** 2, heads))
                b.attn.w_msa.register_buffer("relative_position_index", torch.zeros(w * w, w * w, dtype=torch.long))
                b.attn.w_msa.qkv, b.attn.w_msa.proj = nn.Linear(d, 3 * d), nn.Linear(d, d)
                b.ffn = nn.Module()
                b.ffn.layers = nn.Sequential(nn.Sequential(nn.Linear(d, hidden), nn.GELU()), nn.Linear(hidden, d))
                stage.blocks.append(b)
            if i < len(cfg.depths) - 1:
                stage.downsample = nn.Module()
                stage.downsample.norm = nn.LayerNorm(4 * d)
                stage.downsample.reduction = nn.Linear(4 * d, 2 * d, bias=False)
            self.stages.append(stage)
        for s in cfg.out_stages:
            self.add_module(f"norm{s}", nn.LayerNorm(C * 2**s))


class GeneralizedLSSFPN(nn.Module):
    """``lateral_convs.{i}`` (1x1, in = level i + the level above) and ``fpn_convs.{i}`` (3x3), mmcv ConvModules
    (conv without bias, BN2d, ReLU), ``i`` over all levels but the last; top-down, bilinear ``align_corners=False``
    (``camera+lidar/default.yaml``)."""

    def __init__(self, ins: tuple[int, ...], out: int):
        super().__init__()
        n = len(ins) - 1
        self.lateral_convs = nn.ModuleList(
            ConvModuleMirror(nn.Conv2d(ins[i] + (ins[i + 1] if i == n - 1 else out), out, 1, bias=False),
                             nn.BatchNorm2d(out)) for i in range(n))
        self.fpn_convs = nn.ModuleList(
            ConvModuleMirror(nn.Conv2d(out, out, 3, padding=1, bias=False), nn.BatchNorm2d(out)) for _ in range(n))

    def forward(self, feats):
        x = feats[-1]
        for i in range(len(feats) - 2, -1, -1):
            up = F.interpolate(x, size=feats[i].shape[-2:], mode="bilinear", align_corners=False)
            x = self.fpn_convs[i](self.lateral_convs[i](torch.cat([feats[i], up], 1)))
        return x


class DepthLSSTransform(nn.Module):
    """``dtransform`` / ``depthnet`` Sequentials and the ``frustum`` Parameter ``[D, fH, fW, 3]``
    (``vtransforms/{base, depth_lss}.py``; the official ``dtransform`` widths are 8, 32, 64, here the config's)."""

    def __init__(self, vt):
        super().__init__()
        c1, c2, c3 = vt.dtransform_channels
        cin = vt.in_channels
        self.frustum = nn.Parameter(torch.zeros(vt.num_depth_bins, *vt.feature_size, 3), requires_grad=False)
        self.dtransform = nn.Sequential(
            nn.Conv2d(1, c1, 1), nn.BatchNorm2d(c1), nn.ReLU(True),
            nn.Conv2d(c1, c2, 5, stride=4, padding=2), nn.BatchNorm2d(c2), nn.ReLU(True),
            nn.Conv2d(c2, c3, 5, stride=2, padding=2), nn.BatchNorm2d(c3), nn.ReLU(True),
        )
        self.depthnet = nn.Sequential(
            nn.Conv2d(cin + c3, cin, 3, padding=1), nn.BatchNorm2d(cin), nn.ReLU(True),
            nn.Conv2d(cin, cin, 3, padding=1), nn.BatchNorm2d(cin), nn.ReLU(True),
            nn.Conv2d(cin, vt.num_depth_bins + vt.out_channels, 1),
        )


def _camera_encoder(cfg: DetectorConfig) -> nn.ModuleDict:
    cam = cfg.camera
    return nn.ModuleDict({
        "backbone": MmdetSwin(cam),
        "neck": GeneralizedLSSFPN(tuple(cam.stage_dim(s) for s in cam.out_stages), cfg.camera_neck),
        "vtransform": DepthLSSTransform(cfg.vtransform),
    })


class OfficialBEVFusionSST(OfficialTransFusionLSST):
    """``bevfusion_sst.yaml``: + ``encoders.camera.{backbone, neck, vtransform}`` and the ConvFuser ``fuser`` (an
    ``nn.Sequential`` Conv2d(camera + LiDAR, out, 3, p1, no bias), BN2d, ReLU)."""

    def __init__(self, cfg: DetectorConfig):
        super().__init__(cfg)
        self.encoders["camera"] = _camera_encoder(cfg)
        cin = cfg.vtransform.out_channels + cfg.lidar.d_model
        self.fuser = nn.Sequential(nn.Conv2d(cin, cfg.fused_channels, 3, padding=1, bias=False),
                                   nn.BatchNorm2d(cfg.fused_channels), nn.ReLU(True))


class OfficialUniM2AEMMIM(OfficialTransFusionLSST):
    """``unim2ae_MMIM.yaml`` (``fusion_models/unim2ae_mmim.py``): Conv3d attached convs; ``deblock_camera`` /
    ``deblock_lidar`` (Conv3d k3 s2 p1 no bias, GroupNorm, ReLU), ``deblock_fusion`` (Conv2d 1x1, BN, ReLU,
    ConvTranspose2d k2 s2, BN, ReLU, Conv2d 1x1, BN, ReLU; no conv bias), ``level_encoding`` ``nn.Embedding(2,
    C)``, ``fuser`` the MMIM encoder (2 levels); the positional encoding and point generator hold no tensors."""

    def __init__(self, cfg: DetectorConfig):
        super().__init__(cfg)
        lc, f = cfg.lidar, cfg.fusion
        self.encoders["lidar"]["backbone"] = SSTv2(lc.d_model, lc.num_heads, lc.ffn_dim, lc.encoder_blocks,
                                                    cfg.attached_convs, conv3d=True)
        self.encoders["camera"] = _camera_encoder(cfg)
        C, G = f.volume_dim, f.norm_groups
        z = (lc.grid.grid_size[2] + 1) // 2  # after the stride-2 deblocks
        self.deblock_camera = nn.Sequential(nn.Conv3d(cfg.vtransform.out_channels, C, 3, 2, 1, bias=False),
                                            nn.GroupNorm(G, C), nn.ReLU(True))
        self.deblock_lidar = nn.Sequential(nn.Conv3d(lc.d_model, C, 3, 2, 1, bias=False), nn.GroupNorm(G, C),
                                           nn.ReLU(True))
        self.deblock_fusion = nn.Sequential(
            nn.Conv2d(2 * C * z, C, 1, bias=False), nn.BatchNorm2d(C, eps=1e-3, momentum=0.01), nn.ReLU(True),
            nn.ConvTranspose2d(C, C, 2, stride=2, bias=False), nn.BatchNorm2d(C, eps=1e-3, momentum=0.01),
            nn.ReLU(True),
            nn.Conv2d(C, cfg.fused_channels, 1, bias=False), nn.BatchNorm2d(cfg.fused_channels, eps=1e-3,
                                                                            momentum=0.01), nn.ReLU(True),
        )
        self.level_encoding = nn.Embedding(2, C)
        self.fuser = MMIMEncoder(f, 2)


def randomized(sd: dict[str, torch.Tensor], seed: int = 0) -> dict[str, torch.Tensor]:
    """Distinct random values for every tensor: N(0, 1) floats, positive running variances, random counters."""
    g = torch.Generator().manual_seed(seed)
    out = {}
    for k, v in sd.items():
        if k.endswith("num_batches_tracked"):
            out[k] = torch.randint(1, 10_000, (), generator=g, dtype=v.dtype)
        elif k.endswith("running_var"):
            out[k] = torch.rand(v.shape, generator=g) + 0.5
        else:
            out[k] = torch.randn(v.shape, generator=g)
    return out


class MicrosoftSwin(nn.Module):
    """The pre-training Swin's names (``Pretrain/mmdet3d/models/backbones/swin.py``: Microsoft layout, with the
    ``relative_position_index`` buffer)."""

    def __init__(self, cfg):
        super().__init__()
        w, C = cfg.window_size, cfg.embed_dim
        self.patch_embed = nn.Module()
        self.patch_embed.proj = nn.Conv2d(cfg.in_chans, C, cfg.patch_size, cfg.patch_size)
        self.patch_embed.norm = nn.LayerNorm(C)
        self.layers = nn.ModuleList()
        for i, (depth, heads) in enumerate(zip(cfg.depths, cfg.num_heads)):
            d = C * 2**i
            stage = nn.Module()
            stage.blocks = nn.ModuleList()
            for _ in range(depth):
                b = nn.Module()
                b.norm1, b.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
                b.attn = nn.Module()
                b.attn.relative_position_bias_table = nn.Parameter(torch.zeros((2 * w - 1) ** 2, heads))
                b.attn.register_buffer("relative_position_index", torch.zeros(w * w, w * w, dtype=torch.long))
                b.attn.qkv, b.attn.proj = nn.Linear(d, 3 * d), nn.Linear(d, d)
                b.mlp = nn.Module()
                b.mlp.fc1, b.mlp.fc2 = nn.Linear(d, int(d * cfg.mlp_ratio)), nn.Linear(int(d * cfg.mlp_ratio), d)
                stage.blocks.append(b)
            if i < len(cfg.depths) - 1:
                stage.downsample = nn.Module()
                stage.downsample.reduction = nn.Linear(4 * d, 2 * d, bias=False)
                stage.downsample.norm = nn.LayerNorm(4 * d)
            self.layers.append(stage)
        self.norm = nn.LayerNorm(C * 2 ** (len(cfg.depths) - 1))


class MMIMEncoder(nn.Module):
    """mmcv DetrTransformerEncoder of BaseTransformerLayers with MultiScaleDeformableAttention3D."""

    def __init__(self, f, levels: int):
        super().__init__()
        d, H, P = f.volume_dim, f.mmim_heads, f.mmim_points
        self.layers = nn.ModuleList()
        for _ in range(f.mmim_layers):
            layer = nn.Module()
            attn = nn.Module()
            attn.sampling_offsets = nn.Linear(d, H * levels * P * 3)
            attn.attention_weights = nn.Linear(d, H * levels * P)
            attn.value_proj, attn.output_proj = nn.Linear(d, d), nn.Linear(d, d)
            layer.attentions = nn.ModuleList([attn])
            ffn = nn.Module()
            ffn.layers = nn.Sequential(nn.Sequential(nn.Linear(d, f.mmim_ffn_dim), nn.ReLU()),
                                       nn.Linear(f.mmim_ffn_dim, d))
            layer.ffns = nn.ModuleList([ffn])
            layer.norms = nn.ModuleList([nn.LayerNorm(d), nn.LayerNorm(d)])
            self.layers.append(layer)


def _gn_conv3d(cin: int, cout: int, groups: int, deconv: bool = False) -> list[nn.Module]:
    conv = nn.ConvTranspose3d(cin, cout, 2, stride=2, bias=False) if deconv else nn.Conv3d(cin, cout, 3, padding=1,
                                                                                              bias=False)
    return [conv, nn.GroupNorm(groups, cout), nn.ReLU(True)]


class OfficialPretrainUniM2AE(nn.Module):
    """The official pre-training ``UniM2AE`` (``Pretrain/mmdet3d/models/detectors/unim2ae.py``) sized by our
    :class:`~unim2ae.config.ModelConfig`:

    - ``voxel_encoder`` DynamicVFE, ``backbone`` SSTv2 (no attached convs), ``neck`` SSTv2Decoder (``block_list``
      + ``mask_token (1, d)``), ``deblock_lidar`` (Conv3d k3 s1 p1 no bias, GN, ReLU), ``bbox_head``
      ReconstructionHead (``conv_occupied / conv_num_points / conv_chamfer``: 1x1 Conv1d);
    - ``camera_encoder.backbone.encoder`` the Microsoft-named Swin; ``camera_encoder.vtransform`` VolumeTransform:
      ``mask_token (1, 1, C)``, ``volume_embedding`` (rows z-major), ``transfer_conv.0``, ``level_embeds``,
      ``cams_embeds``, ``deblock_camera`` (ConvTranspose3d k2 s2, GN, ReLU, Conv3d, GN, ReLU),
      ``volume_encoder.layers.{i}`` volumeLayers: ``attentions.0`` BEVFormer SCA (``deformable_attention.{
      sampling_offsets, attention_weights, value_proj}``, ``output_proj``), ``ffns.0.layers``, ``norms.{0, 1}``,
      ``deblock.{k}`` (Conv3d, GN, ReLU) x 2;
    - ``fusion_module`` MMIM: ``level_encoding``, ``fusion_encoder`` (the MMIM layers), ``proj_cam_downsample``
      (1x1 Conv2d); ``camera_decoder`` MAESwinDecoder: ``decoder_embed``, ``mask_token``, ``decoder_pos_embed``
      (fixed), ``decoder_blocks`` (timm ``Block``: ``norm1, attn.{qkv, proj}, norm2, mlp.{fc1, fc2}``),
      ``decoder_norm``, ``decoder_pred``.
    """

    def __init__(self, cfg, camera_grid_cells: int, decoder_tokens: int):
        super().__init__()
        lc, cam, f = cfg.lidar, cfg.camera, cfg.fusion
        d, V, D, G = lc.d_model, f.volume_dim, f.camera_dim, f.norm_groups
        self.voxel_encoder = DynamicVFE(lc.point_features, lc.vfe_channels)
        self.backbone = SSTv2(d, lc.num_heads, lc.ffn_dim, lc.encoder_blocks, attached=0)
        self.neck = SSTv2(d, lc.num_heads, lc.ffn_dim, lc.decoder_blocks, attached=0)
        self.neck.mask_token = nn.Parameter(torch.zeros(1, d))
        self.deblock_lidar = nn.Sequential(nn.Conv3d(d, V, 3, padding=1, bias=False), nn.GroupNorm(G, V),
                                           nn.ReLU(True))
        self.bbox_head = nn.Module()
        self.bbox_head.conv_occupied = nn.Conv1d(V, 1, 1)
        self.bbox_head.conv_num_points = nn.Conv1d(V, 1, 1)
        self.bbox_head.conv_chamfer = nn.Conv1d(V, lc.num_chamfer_points * 3, 1)
        vt = nn.Module()
        vt.mask_token = nn.Parameter(torch.zeros(1, 1, cam.out_dim))
        vt.volume_embedding = nn.Embedding(camera_grid_cells, D)
        vt.transfer_conv = nn.Sequential(nn.Conv2d(cam.out_dim, D, 1), nn.ReLU(True))
        vt.level_embeds, vt.cams_embeds = nn.Parameter(torch.zeros(1, D)), nn.Parameter(torch.zeros(f.num_cameras, D))
        vt.deblock_camera = nn.Sequential(*_gn_conv3d(D, D, G, deconv=True), *_gn_conv3d(D, V, G))
        vt.volume_encoder = nn.Module()
        vt.volume_encoder.layers = nn.ModuleList()
        H, P = f.camera_heads, f.camera_points
        for _ in range(f.camera_layers):
            layer = nn.Module()
            sca = nn.Module()
            sca.deformable_attention = nn.Module()
            sca.deformable_attention.sampling_offsets = nn.Linear(D, H * P * f.camera_z_anchors * 2)
            sca.deformable_attention.attention_weights = nn.Linear(D, H * P * f.camera_z_anchors)
            sca.deformable_attention.value_proj = nn.Linear(D, D)
            sca.output_proj = nn.Linear(D, D)
            layer.attentions = nn.ModuleList([sca])
            ffn = nn.Module()
            ffn.layers = nn.Sequential(nn.Sequential(nn.Linear(D, f.camera_ffn_dim), nn.ReLU(), nn.Dropout()),
                                       nn.Linear(f.camera_ffn_dim, D))
            layer.ffns = nn.ModuleList([ffn])
            layer.norms = nn.ModuleList([nn.LayerNorm(D), nn.LayerNorm(D)])
            layer.deblock = nn.ModuleList(nn.Sequential(*_gn_conv3d(D, D, G)) for _ in range(2))
            vt.volume_encoder.layers.append(layer)
        swin = nn.Module()
        swin.encoder = MicrosoftSwin(cam)
        self.camera_encoder = nn.ModuleDict({"backbone": swin, "vtransform": vt})
        self.fusion_module = nn.Module()
        self.fusion_module.level_encoding = nn.Embedding(2, V)
        self.fusion_module.fusion_encoder = MMIMEncoder(f, 2)
        self.fusion_module.proj_cam_downsample = nn.Conv2d(V, cam.out_dim, 1)
        dec, E = nn.Module(), cam.decoder_dim
        dec.decoder_embed = nn.Linear(cam.out_dim, E)
        dec.mask_token = nn.Parameter(torch.zeros(1, 1, E))
        dec.decoder_pos_embed = nn.Parameter(torch.zeros(1, decoder_tokens, E), requires_grad=False)
        dec.decoder_blocks = nn.ModuleList()
        hidden = int(E * cam.decoder_mlp_ratio)
        for _ in range(cam.decoder_depth):
            b = nn.Module()
            b.norm1, b.norm2 = nn.LayerNorm(E, eps=1e-6), nn.LayerNorm(E, eps=1e-6)
            b.attn = nn.Module()
            b.attn.qkv, b.attn.proj = nn.Linear(E, 3 * E), nn.Linear(E, E)
            b.mlp = nn.Module()
            b.mlp.fc1, b.mlp.fc2 = nn.Linear(E, hidden), nn.Linear(hidden, E)
            dec.decoder_blocks.append(b)
        dec.decoder_norm = nn.LayerNorm(E, eps=1e-6)
        dec.decoder_pred = nn.Linear(E, cam.stride**2 * cam.in_chans)
        self.camera_decoder = dec


def official_convert(pre: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """What ``convert.py`` does (official-unim2ae §9.1), written out: prefixes, ``layers.`` -> ``stages.``,
    ``.attn.`` -> ``.attn.w_msa.``, ``patch_embed.proj`` -> ``projection``, ``mlp.fc1/fc2`` -> ``ffn.layers.0.0/1``;
    PatchMerging tensors copied as they are."""
    out = {}
    for k, v in pre.items():
        if k.startswith(("backbone.block_list", "voxel_encoder.")):
            out["encoders.lidar." + k] = v
        elif k.startswith("camera_encoder.backbone.encoder."):
            key = k.removeprefix("camera_encoder.backbone.encoder.")
            if key.startswith("layers."):
                key = "stages." + key.removeprefix("layers.").replace(".attn.", ".attn.w_msa.")
            key = key.replace("patch_embed.proj.", "patch_embed.projection.")
            key = key.replace("mlp.fc1.", "ffn.layers.0.0.").replace("mlp.fc2.", "ffn.layers.1.")
            out["encoders.camera.backbone." + key] = v
        elif k.startswith("fusion_module.fusion_encoder."):
            out["fuser." + k.removeprefix("fusion_module.fusion_encoder.")] = v
    return out


def paper_manifest(official: type[nn.Module] = OfficialTransFusionLSST,
                   cfg: DetectorConfig | None = None) -> dict[str, list[int]]:
    """Official names -> shapes at the paper size (default TransFusion-L-SST, ``lidar/sstv2.yaml``)."""
    with torch.device("meta"):
        return {k: list(v.shape) for k, v in official(cfg or DetectorConfig.paper()).state_dict().items()}


# committed manifests: file name -> (official model, our fuser or None for LiDAR-only)
MANIFESTS = {
    "official_transfusion_l_sst_paper.json": (OfficialTransFusionLSST, None),
    "official_bevfusion_sst_paper.json": (OfficialBEVFusionSST, "conv"),
    "official_unim2ae_mmim_paper.json": (OfficialUniM2AEMMIM, "mmim"),
}


def manifest_config(fuser: str | None) -> DetectorConfig:
    from unim2ae.downstream.detection.model import with_camera

    cfg = DetectorConfig.paper()
    return cfg if fuser is None else with_camera(cfg, fuser)


if __name__ == "__main__":  # regenerate the committed manifests
    import json
    from pathlib import Path

    for name, (official, fuser) in MANIFESTS.items():
        path = Path(__file__).with_name(name)
        path.write_text(json.dumps(paper_manifest(official, manifest_config(fuser)), indent=0) + "\n")
        print(f"wrote {path}")
