"""The key tables: official module names (hollow-503/UniM2AE ``Finetune/bevfusion`` + ``Pretrain``, mmdet / mmcv
bricks) -> our module names, one builder per module family. Read from (official repository, HEAD 4c5379e):

- ``Finetune/bevfusion/mmdet3d/models/fusion_models/bevfusion_sst.py``: ``encoders.lidar.{voxelize, voxel_encoder,
  middle_encoder, backbone}``, ``encoders.camera.{backbone, neck, vtransform}``, ``fuser``, ``decoder.{backbone,
  neck}``, ``heads.object`` (the voxeliser and ``SSTInputLayerV2`` hold no tensors).
- ``necks/voxel_encoder.py`` (``DynamicVFE.vfe_layers.{i}.{linear, norm}``), ``backbones/sst_v2.py``
  (``block_list.{i}.encoder_list.{j}.{win_attn.self_attn, linear1, linear2, norm1, norm2}``, the attached convs
  ``conv_layer.{k}.{0: conv, 1: norm}``), ``backbones/second.py`` (``blocks.{i}`` = one flat ``nn.Sequential``
  conv, BN, ReLU, conv, BN, ReLU, ...), ``necks/second.py`` (``deblocks.{i}.{0: (de)conv, 1: BN}``),
  ``heads/bbox/transfusion.py`` + ``utils/transformer.py`` (TransFusionHead, ``TransformerDecoderLayer``,
  ``PositionEmbeddingLearned``, ``FFN`` whose heads are ``{name}.0`` = mmcv ``ConvModule`` (``conv``, ``bn``) and
  ``{name}.1`` = the final conv).
- ``Pretrain/tools/convert.py`` (the export's renames), ``Pretrain/mmdet3d/models/mmim/*``: the MMIM is an mmcv
  ``DetrTransformerEncoder`` of ``BaseTransformerLayer``s: ``layers.{i}.attentions.0.*``, ``ffns.0.layers.{0.0, 1}``,
  ``norms.{0, 1}``; ``Pretrain/mmdet3d/models/backbones/swin.py`` (the pre-training Swin, Microsoft names).
- mmdet 2.x ``backbones/swin.py`` (``stages.{i}.blocks.{j}.{norm1, attn.w_msa.{qkv, proj,
  relative_position_bias_table, relative_position_index}, norm2, ffn.layers.{0.0, 1}}``, ``stages.{i}.downsample``,
  ``patch_embed.{projection, norm}``, the out-index norms ``norm{s}``).

Our side is read from the modules themselves (``downstream/detection/model.py`` and the modules it builds,
``models/camera/swin.py``, ``models/fusion/mmim.py``).
"""

from __future__ import annotations

from unim2ae.downstream.detection.head import REGRESSION_HEADS
from unim2ae.downstream.interop.rules import (
    BATCHNORM,
    LINEAR,
    MULTIHEAD_ATTENTION,
    NORM,
    WEIGHT_ONLY,
    KeyRule,
)
from unim2ae.downstream.interop.transforms import (
    conv1d_to_linear,
    flatten_token,
    negated_conv1d_to_linear,
    official_dim_to_ours,
    official_rot_to_ours,
    unfold_merge_to_ours,
    z_major_queries_to_x_major,
)

# the official config's object_classes (Finetune/bevfusion/configs/nuscenes/default.yaml), the heatmap's channel order
OFFICIAL_OBJECT_CLASSES: tuple[str, ...] = (
    "car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle", "bicycle", "pedestrian",
    "traffic_cone",
)


def lidar_encoder_rules(official: str = "encoders.lidar.", ours: str = "lidar.") -> tuple[KeyRule, ...]:
    """DynamicVFE + the SST v2 blocks (fine-tuning checkpoints and the pre-training export use the same names)."""
    vfe, sst = f"{official}voxel_encoder.vfe_layers.{{i}}", f"{official}backbone.block_list.{{i}}.encoder_list.{{j}}"
    our_vfe, our_sst = f"{ours}vfe.vfe_layers.{{i}}", f"{ours}encoder.blocks.{{i}}.layers.{{j}}"
    return (
        KeyRule(f"{vfe}.linear", f"{our_vfe}.0", WEIGHT_ONLY),
        KeyRule(f"{vfe}.norm", f"{our_vfe}.1", BATCHNORM),
        KeyRule(f"{sst}.win_attn.self_attn", f"{our_sst}.self_attn", MULTIHEAD_ATTENTION),
        KeyRule(f"{sst}.linear1", f"{our_sst}.linear1", LINEAR),
        KeyRule(f"{sst}.linear2", f"{our_sst}.linear2", LINEAR),
        KeyRule(f"{sst}.norm1", f"{our_sst}.norm1", NORM),
        KeyRule(f"{sst}.norm2", f"{our_sst}.norm2", NORM),
    )


def attached_conv_rules(official: str = "encoders.lidar.backbone.", ours: str = "attached.") -> tuple[KeyRule, ...]:
    """SSTv2's ``conv_layer.{k}`` = (conv, norm, ReLU) -> :class:`~unim2ae.downstream.bev.AttachedConvs`."""
    return (
        KeyRule(f"{official}conv_layer.{{k}}.0", f"{ours}convs.{{k}}.0", WEIGHT_ONLY),
        KeyRule(f"{official}conv_layer.{{k}}.1", f"{ours}convs.{{k}}.1", BATCHNORM),
    )


def _flat_sequential(part: int):
    """Official SECOND stage = one flat Sequential of (conv, BN, ReLU) triples; ours nests each triple: official
    index ``n`` is our layer ``n // 3``, part ``n % 3`` (0 conv, 1 BN)."""

    def fields(f: dict[str, int]) -> dict[str, int] | None:
        return {"i": f["i"], "k": f["n"] // 3} if f["n"] % 3 == part else None

    return fields


def bev_decoder_rules(official: str = "decoder.", ours: str = "decoder.") -> tuple[KeyRule, ...]:
    """SECOND (``backbone``) + SECONDFPN (``neck``) -> :class:`~unim2ae.downstream.bev.BEVDecoder`."""
    second = f"{official}backbone.blocks.{{i}}.{{n}}"
    return (
        KeyRule(second, f"{ours}backbone.blocks.{{i}}.{{k}}.0", WEIGHT_ONLY, fields=_flat_sequential(0)),
        KeyRule(second, f"{ours}backbone.blocks.{{i}}.{{k}}.1", BATCHNORM, fields=_flat_sequential(1)),
        KeyRule(f"{official}neck.deblocks.{{i}}.0", f"{ours}neck.deblocks.{{i}}.0", WEIGHT_ONLY),
        KeyRule(f"{official}neck.deblocks.{{i}}.1", f"{ours}neck.deblocks.{{i}}.1", BATCHNORM),
    )


_HEAD_TRANSFORMS = {
    "dim": (official_dim_to_ours, "rows (log w, log l, log h) -> (log l, log w, log h)"),
    "rot": (official_rot_to_ours, "rows (sin θ, cos θ) -> (sin yaw, cos yaw) = (-row 1, -row 0), θ = -yaw - π/2"),
}


def transfusion_head_rules(official: str = "heads.object.", ours: str = "head.") -> tuple[KeyRule, ...]:
    """TransFusionHead -> :class:`~unim2ae.downstream.detection.head.TransFusionHead` (box code converted)."""
    o, d = official, f"{official}decoder.{{l}}"
    od = f"{ours}decoder.{{l}}"
    rules = [
        KeyRule(f"{o}shared_conv", f"{ours}shared_conv", LINEAR),
        KeyRule(f"{o}heatmap_head.0.conv", f"{ours}heatmap_head.0", WEIGHT_ONLY),
        KeyRule(f"{o}heatmap_head.0.bn", f"{ours}heatmap_head.1", BATCHNORM),
        KeyRule(f"{o}heatmap_head.1", f"{ours}heatmap_head.3", LINEAR),
        KeyRule(f"{o}class_encoding", f"{ours}class_encoding", LINEAR),
        KeyRule(f"{d}.self_attn", f"{od}.self_attn", MULTIHEAD_ATTENTION),
        KeyRule(f"{d}.multihead_attn", f"{od}.multihead_attn", MULTIHEAD_ATTENTION),
    ]
    rules += [KeyRule(f"{d}.{m}", f"{od}.{m}", LINEAR) for m in ("linear1", "linear2")]
    rules += [KeyRule(f"{d}.{m}", f"{od}.{m}", NORM) for m in ("norm1", "norm2", "norm3")]
    for pe in ("self_posembed", "cross_posembed"):
        p, op = f"{d}.{pe}.position_embedding_head", f"{od}.{pe}.position_embedding_head"
        rules += [KeyRule(f"{p}.0", f"{op}.0", LINEAR), KeyRule(f"{p}.1", f"{op}.1", BATCHNORM),
                  KeyRule(f"{p}.3", f"{op}.3", LINEAR)]
    for name in [n for n, _ in REGRESSION_HEADS] + ["heatmap"]:
        p, op = f"{o}prediction_heads.{{l}}.{name}", f"{ours}prediction_heads.{{l}}.heads.{name}"
        transform, note = _HEAD_TRANSFORMS.get(name, (None, ""))
        rules += [
            KeyRule(f"{p}.0.conv", f"{op}.0", WEIGHT_ONLY),
            KeyRule(f"{p}.0.bn", f"{op}.1", BATCHNORM),
            KeyRule(f"{p}.1", f"{op}.3", LINEAR, transform=transform, note=note),
        ]
    return tuple(rules)


def mmdet_swin_rules(official: str, ours: str, num_stages: int = 4, unfold_order: bool = False) -> tuple[KeyRule, ...]:
    """mmdet SwinTransformer names -> :class:`~unim2ae.models.camera.swin.MaskedSwin` (Microsoft names).

    Args:
        official / ours: the two prefixes (e.g. ``"encoders.camera.backbone."`` -> ``"camera."``).
        num_stages: Swin stages; mmdet's out-index norm of the last stage, ``norm{num_stages - 1}``, is our ``norm``.
        unfold_order: the PatchMerging tensors are in mmdet's Unfold channel order (a model trained with mmdet's
            Swin, e.g. a fine-tuned BEVFusion-SST) and are reordered to ours; False for the official pre-training
            export, whose tensors were trained in our order and copied unreordered by ``convert.py``.
    """
    blk, ob = f"{official}stages.{{i}}.blocks.{{j}}", f"{ours}layers.{{i}}.blocks.{{j}}"
    last = num_stages - 1
    merge = dict(transform=unfold_merge_to_ours, note="PatchMerging channels: mmdet Unfold order -> ours") \
        if unfold_order else {}
    return (
        KeyRule(f"{official}patch_embed.projection", f"{ours}patch_embed.proj", LINEAR),
        KeyRule(f"{official}patch_embed.norm", f"{ours}patch_embed.norm", NORM),
        KeyRule(f"{blk}.norm1", f"{ob}.norm1", NORM),
        KeyRule(f"{blk}.attn.w_msa.qkv", f"{ob}.attn.qkv", LINEAR),
        KeyRule(f"{blk}.attn.w_msa.proj", f"{ob}.attn.proj", LINEAR),
        KeyRule(f"{blk}.attn.w_msa", f"{ob}.attn", ("relative_position_bias_table",)),
        KeyRule(f"{blk}.attn.w_msa", None, ("relative_position_index",),
                note="derived index buffer; ours computes it from the token coordinates"),
        KeyRule(f"{blk}.norm2", f"{ob}.norm2", NORM),
        KeyRule(f"{blk}.ffn.layers.0.0", f"{ob}.mlp.fc1", LINEAR),
        KeyRule(f"{blk}.ffn.layers.1", f"{ob}.mlp.fc2", LINEAR),
        KeyRule(f"{official}stages.{{i}}.downsample.reduction", f"{ours}layers.{{i}}.downsample.reduction",
                WEIGHT_ONLY, **merge),
        KeyRule(f"{official}stages.{{i}}.downsample.norm", f"{ours}layers.{{i}}.downsample.norm", NORM, **merge),
        KeyRule(f"{official}norm{{s}}", f"{ours}norm{{s}}", NORM, fields=lambda f: f if f["s"] != last else None),
        KeyRule(f"{official}norm{last}", f"{ours}norm", NORM),
        # the pre-training export's final norm (convert.py keeps the name; mmdet has no such module)
        KeyRule(f"{official}norm", f"{ours}norm", NORM),
    )


def mmim_rules(official: str = "fuser.", ours: str = "mmim.") -> tuple[KeyRule, ...]:
    """The pre-trained MMIM layers (mmcv ``BaseTransformerLayer``s, operation order self_attn, norm, ffn, norm)
    -> :class:`~unim2ae.models.fusion.mmim.MMIM` layers. The level encoding is never exported."""
    lay, ol = f"{official}layers.{{i}}", f"{ours}layers.{{i}}"
    attn = tuple(f"{m}.{t}" for m in ("sampling_offsets", "attention_weights", "value_proj", "output_proj")
                 for t in LINEAR)
    return (
        KeyRule(f"{lay}.attentions.0", f"{ol}.self_attn", attn),
        KeyRule(f"{lay}.ffns.0.layers.0.0", f"{ol}.ffn.0", LINEAR),
        KeyRule(f"{lay}.ffns.0.layers.1", f"{ol}.ffn.3", LINEAR),
        KeyRule(f"{lay}.norms.0", f"{ol}.norm1", NORM),
        KeyRule(f"{lay}.norms.1", f"{ol}.norm2", NORM),
    )


# ---- the camera path and the fusers of the fusion detectors ------------------------------------------------
def _conv_bn_sequence(official: str, ours: str, convs: tuple[int, ...], bns: tuple[int, ...],
                      conv_tensors: tuple[str, ...]) -> list[KeyRule]:
    """A flat ``nn.Sequential`` of (conv, BN, ReLU) slots with the same indices on both sides."""
    return ([KeyRule(f"{official}.{n}", f"{ours}.{n}", conv_tensors) for n in convs]
            + [KeyRule(f"{official}.{n}", f"{ours}.{n}", BATCHNORM) for n in bns])


def camera_neck_rules(official: str = "encoders.camera.neck.", ours: str = "camera_neck.") -> tuple[KeyRule, ...]:
    """GeneralizedLSSFPN (mit-han-lab BEVFusion ``necks/generalized_lss.py``): ``lateral_convs.{i}`` and
    ``fpn_convs.{i}``, mmcv ConvModules (``conv`` without bias, ``bn``), level ``i`` = the same index as ours
    (:class:`~unim2ae.downstream.camera.fpn.GeneralizedLSSFPN` ``lateral.{i}`` / ``fpn.{i}`` = (conv, BN, ReLU))."""
    rules = []
    for off, our in (("lateral_convs", "lateral"), ("fpn_convs", "fpn")):
        rules += [KeyRule(f"{official}{off}.{{i}}.conv", f"{ours}{our}.{{i}}.0", WEIGHT_ONLY),
                  KeyRule(f"{official}{off}.{{i}}.bn", f"{ours}{our}.{{i}}.1", BATCHNORM)]
    return tuple(rules)


def depth_lss_rules(official: str = "encoders.camera.vtransform.", ours: str = "vtransform.") -> tuple[KeyRule, ...]:
    """DepthLSSTransform (``vtransforms/depth_lss.py``): ``dtransform`` (conv 0, 3, 6 with bias; BN 1, 4, 7) and
    ``depthnet`` (conv 0, 3, 6 with bias; BN 1, 4), the same Sequential indices as ours. The ``frustum``
    Parameter (``requires_grad=False``, ``[D, fH, fW, 3]``) is geometry derived from the config: ours builds it
    from ``image_size``, ``feature_size`` and ``dbound`` and is not a tensor of the model."""
    return tuple(
        _conv_bn_sequence(f"{official}dtransform", f"{ours}dtransform", (0, 3, 6), (1, 4, 7), LINEAR)
        + _conv_bn_sequence(f"{official}depthnet", f"{ours}depthnet", (0, 3, 6), (1, 4), LINEAR)
        + [KeyRule(official.rstrip("."), None, ("frustum",),
                   note="derived geometry (the image-plane frustum of the config's image / feature size and depth "
                        "bins); ours computes it and keeps no tensor")]
    )


def conv_fuser_rules(official: str = "fuser.", ours: str = "fuser.") -> tuple[KeyRule, ...]:
    """ConvFuser (``fusers/conv.py``, an ``nn.Sequential`` conv (no bias), BN, ReLU) ->
    :class:`~unim2ae.downstream.fuser.ConvFuser` ``fuse.{0, 1}``; input channels ``cat([camera, lidar])`` in
    both."""
    return (KeyRule(f"{official}0", f"{ours}fuse.0", WEIGHT_ONLY),
            KeyRule(f"{official}1", f"{ours}fuse.1", BATCHNORM))


def mmim_detector_rules() -> tuple[KeyRule, ...]:
    """UniM²AE w/MMIM (``fusion_models/unim2ae_mmim.py``): ``deblock_lidar`` / ``deblock_camera`` (Conv3d no
    bias, GroupNorm, ReLU), ``fuser`` (the MMIM layers, same names as the pre-training export), its
    ``level_encoding`` (fine-tuned here, unlike the export), ``deblock_fusion`` (conv 0, 3, 6 no bias; BN 1, 4, 7).
    Volumes are ``[B, C, X, Y, Z]`` in both, so the Conv3d kernels need no permutation."""
    rules = []
    for part in ("deblock_lidar", "deblock_camera"):
        rules += [KeyRule(f"{part}.0", f"{part}.0", WEIGHT_ONLY), KeyRule(f"{part}.1", f"{part}.1", NORM)]
    rules += _conv_bn_sequence("deblock_fusion", "deblock_fusion.layers", (0, 3, 6), (1, 4, 7), WEIGHT_ONLY)
    rules.append(KeyRule("level_encoding", "mmim.level_encoding", WEIGHT_ONLY))
    return tuple(rules) + mmim_rules("fuser.", "mmim.")


# ---- the full official pre-training checkpoint (Pretrain/mmdet3d/models/detectors/unim2ae.py) -------------
def sst_block_rules(official: str, ours: str) -> tuple[KeyRule, ...]:
    """SSTv2 ``block_list.{i}.encoder_list.{j}`` -> our ``blocks.{i}.layers.{j}`` (encoder and decoder alike)."""
    sst, our = f"{official}block_list.{{i}}.encoder_list.{{j}}", f"{ours}blocks.{{i}}.layers.{{j}}"
    return (
        KeyRule(f"{sst}.win_attn.self_attn", f"{our}.self_attn", MULTIHEAD_ATTENTION),
        *(KeyRule(f"{sst}.{m}", f"{our}.{m}", LINEAR) for m in ("linear1", "linear2")),
        *(KeyRule(f"{sst}.{m}", f"{our}.{m}", NORM) for m in ("norm1", "norm2")),
    )


def microsoft_swin_rules(official: str, ours: str) -> tuple[KeyRule, ...]:
    """The pre-training Swin (Microsoft names, the same as ours; PatchMerging in our child order, no reorder)."""
    blk, ob = f"{official}layers.{{i}}.blocks.{{j}}", f"{ours}layers.{{i}}.blocks.{{j}}"
    return (
        KeyRule(f"{official}patch_embed.proj", f"{ours}patch_embed.proj", LINEAR),
        KeyRule(f"{official}patch_embed.norm", f"{ours}patch_embed.norm", NORM),
        *(KeyRule(f"{blk}.{m}", f"{ob}.{m}", NORM) for m in ("norm1", "norm2")),
        *(KeyRule(f"{blk}.{m}", f"{ob}.{m}", LINEAR) for m in ("attn.qkv", "attn.proj", "mlp.fc1", "mlp.fc2")),
        KeyRule(f"{blk}.attn", f"{ob}.attn", ("relative_position_bias_table",)),
        KeyRule(f"{blk}.attn", None, ("relative_position_index",),
                note="derived index buffer; ours computes it from the token coordinates"),
        KeyRule(f"{official}layers.{{i}}.downsample.reduction", f"{ours}layers.{{i}}.downsample.reduction",
                WEIGHT_ONLY),
        KeyRule(f"{official}layers.{{i}}.downsample.norm", f"{ours}layers.{{i}}.downsample.norm", NORM),
        KeyRule(f"{official}norm", f"{ours}norm", NORM),
    )


def pretrain_full_rules(camera_grid_xyz: tuple[int, int, int] | None) -> tuple[KeyRule, ...]:
    """Every module of the official pre-training ``UniM2AE`` -> :class:`~unim2ae.models.unim2ae.UniM2AE`.

    Args:
        camera_grid_xyz: our camera query grid ``(X, Y, Z)`` (reorders the ``volume_embedding`` rows); None: the
            volume queries are left unmapped (a LiDAR-only model).
    """
    ct, cv = "camera_encoder.vtransform.", "camera_to_volume."
    vl, ol = f"{ct}volume_encoder.layers.{{i}}", f"{cv}layers.{{i}}"
    squeeze = dict(transform=conv1d_to_linear, note="1x1 Conv1d (O, I, 1) -> Linear (O, I)")
    msda = tuple(f"{m}.{t}" for m in ("sampling_offsets", "attention_weights", "value_proj") for t in LINEAR)
    blk, ob = "camera_decoder.decoder_blocks.{i}", "camera_decoder.blocks.{i}"
    rules = [
        # LiDAR: VFE + SST encoder, the SST decoder (masked / fake voxels get its mask token), volume, heads
        *lidar_encoder_rules("", "lidar."),
        *sst_block_rules("neck.", "lidar_decoder."),
        KeyRule("neck", "lidar_decoder", ("mask_token",)),
        KeyRule("deblock_lidar.0", "lidar_to_volume.conv", WEIGHT_ONLY),
        KeyRule("deblock_lidar.1", "lidar_to_volume.norm", NORM),
        KeyRule("bbox_head.conv_occupied", "lidar_heads.occupancy", LINEAR, transform=negated_conv1d_to_linear,
                note="occupancy class flipped (fidelity L1): weight and bias negated; Conv1d -> Linear"),
        KeyRule("bbox_head.conv_num_points", "lidar_heads.num_points", LINEAR, **squeeze),
        KeyRule("bbox_head.conv_chamfer", "lidar_heads.points", LINEAR, **squeeze),
        # camera: the Swin, the token grid's mask token, VolumeTransform
        *microsoft_swin_rules("camera_encoder.backbone.encoder.", "camera."),
        KeyRule(ct.rstrip("."), "camera_grid", ("mask_token",), transform=flatten_token,
                note="mask token (1, 1, C) -> (C,)"),
        KeyRule(f"{ct}transfer_conv.0", f"{cv}transfer.0", LINEAR),
        KeyRule(ct.rstrip("."), cv.rstrip("."), ("cams_embeds", "level_embeds")),
        KeyRule(f"{vl}.attentions.0.deformable_attention", f"{ol}.cross_attn.attn", msda),
        KeyRule(f"{vl}.attentions.0.output_proj", f"{ol}.cross_attn.attn.output_proj", LINEAR),
        KeyRule(f"{vl}.ffns.0.layers.0.0", f"{ol}.ffn.0", LINEAR),
        KeyRule(f"{vl}.ffns.0.layers.1", f"{ol}.ffn.3", LINEAR),
        KeyRule(f"{vl}.norms.0", f"{ol}.norm1", NORM),
        KeyRule(f"{vl}.norms.1", f"{ol}.norm2", NORM),
        KeyRule(f"{vl}.deblock.{{k}}.0", f"{ol}.conv.{{n}}", WEIGHT_ONLY,
                fields=lambda f: {"i": f["i"], "n": 3 * f["k"]}),
        KeyRule(f"{vl}.deblock.{{k}}.1", f"{ol}.conv.{{n}}", NORM, fields=lambda f: {"i": f["i"], "n": 3 * f["k"] + 1}),
        *(KeyRule(f"{ct}deblock_camera.{n}", f"{cv}deblock.{n}", WEIGHT_ONLY) for n in (0, 3)),
        *(KeyRule(f"{ct}deblock_camera.{n}", f"{cv}deblock.{n}", NORM) for n in (1, 4)),
        # MMIM, the volume -> image projection
        *mmim_rules("fusion_module.fusion_encoder.", "mmim."),
        KeyRule("fusion_module.level_encoding", "mmim.level_encoding", WEIGHT_ONLY),
        KeyRule("fusion_module.proj_cam_downsample", "volume_to_image.proj", LINEAR),
        # camera decoder (MAESwinDecoder, timm Blocks)
        KeyRule("camera_decoder.decoder_embed", "camera_decoder.embed", LINEAR),
        *(KeyRule(f"{blk}.{m}", f"{ob}.{m}", NORM) for m in ("norm1", "norm2")),
        *(KeyRule(f"{blk}.{m}", f"{ob}.{m}", LINEAR) for m in ("attn.qkv", "attn.proj", "mlp.fc1", "mlp.fc2")),
        KeyRule("camera_decoder.decoder_norm", "camera_decoder.norm", NORM),
        KeyRule("camera_decoder.decoder_pred", "camera_decoder.pred", LINEAR),
        KeyRule("camera_decoder", None, ("mask_token",),
                note="never used: the official decoder appends ids_restore - tokens = 0 mask tokens (§3.2)"),
        KeyRule("camera_decoder", None, ("decoder_pos_embed",),
                note="fixed 2-D sin-cos table (requires_grad=False); ours computes the same MAE formula"),
    ]
    if camera_grid_xyz is not None:
        rules.append(KeyRule(f"{ct}volume_embedding", f"{cv}queries", WEIGHT_ONLY,
                             transform=z_major_queries_to_x_major(camera_grid_xyz),
                             note="volume queries: rows (z, y, x)-major -> x-major"))
    return tuple(rules)
