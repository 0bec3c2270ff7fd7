"""Official checkpoints -> our names: the fine-tuned detectors and the pre-training export, plus a file loader.

- :func:`official_detector_state_dict_to_ours`: a TransFusion-L-SST / BEVFusion-SST checkpoint (mmdet3d 0.x names,
  ``encoders.lidar.*``, ``decoder.*``, ``heads.object.*``) into a
  :class:`~unim2ae.downstream.detection.model.Detector`, the box code converted to ours. Into a fusion detector the
  fine-tuned Swin maps too (PatchMerging reordered from mmdet's Unfold order), with the GeneralizedLSSFPN neck, the
  DepthLSS view transform and the fuser (BEVFusion-SST's ConvFuser, or UniM²AE w/MMIM's volume deblocks, MMIM
  layers, level encoding and ``deblock_fusion``; its Conv3d attached convs map by the same rules as the 2-D ones).
  Into the LiDAR-only detector a fusion checkpoint's camera and fuser are reported unmapped.
- :func:`official_pretrain_export_to_ours`: the official ``convert.py`` output (``encoders.lidar.{voxel_encoder,
  backbone}``, ``encoders.camera.backbone`` in mmdet Swin names, ``fuser``) into the names of
  :class:`~unim2ae.models.unim2ae.UniM2AE` and of our export (``lidar.vfe``, ``lidar.encoder``, ``camera``,
  ``mmim``), which the detectors share.
- :func:`official_pretrain_to_ours`: the FULL official pre-training checkpoint (``epoch_200.pth``: ``voxel_encoder``,
  ``backbone``, ``neck`` (SST decoder), ``deblock_lidar``, ``bbox_head``, ``camera_encoder.{backbone, vtransform}``,
  ``fusion_module``, ``camera_decoder``) into :class:`~unim2ae.models.unim2ae.UniM2AE`, every module, the
  occupancy head's class flipped.
- :func:`load_official`: read a ``.pth`` (``torch.load(weights_only=True)``; mmcv's ``{"state_dict", "meta"}``
  unwrapped) or ``.safetensors``, map it, load it, return the report.
"""

from __future__ import annotations

import pickle
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from unim2ae.downstream.detection.classes import DETECTION_CLASSES
from unim2ae.downstream.interop.rules import InteropError, InteropReport, KeyRule, apply_rules, report_against
from unim2ae.downstream.interop.tables import (
    OFFICIAL_OBJECT_CLASSES,
    attached_conv_rules,
    bev_decoder_rules,
    camera_neck_rules,
    conv_fuser_rules,
    depth_lss_rules,
    lidar_encoder_rules,
    mmdet_swin_rules,
    mmim_detector_rules,
    mmim_rules,
    pretrain_full_rules,
    transfusion_head_rules,
)

DETECTOR_LAYOUT = "official detector checkpoint"
PRETRAIN_LAYOUT = "official pre-training export"
PRETRAIN_FULL_LAYOUT = "official pre-training checkpoint"
# top-level modules only the full pre-training model has
PRETRAIN_FULL_MODULES: tuple[str, ...] = ("bbox_head.", "camera_encoder.", "fusion_module.", "camera_decoder.",
                                          "neck.block_list.")
# our modules the pre-training export can fill (names shared by UniM2AE, our export and the detectors)
PRETRAIN_PREFIXES: tuple[str, ...] = ("lidar.vfe.", "lidar.encoder.", "camera.", "mmim.")
# what convert.py never exports although our modules have it (official-unim2ae §9.1)
PRETRAIN_NEVER_EXPORTED: tuple[str, ...] = ("mmim.level_encoding.weight",)


def detector_rules(swin_stages: int | None = None, fuser: str = "conv") -> tuple[KeyRule, ...]:
    """TransFusion-L-SST: VFE + SST blocks, attached convs, SECOND + SECONDFPN, TransFusion head; with
    ``swin_stages`` also the camera path of a fusion detector: the fine-tuned mmdet Swin (its PatchMerging tensors
    were trained in mmdet's Unfold order and are reordered to ours), the camera neck, the DepthLSS transform and
    the ``fuser`` (``"conv"``: BEVFusion-SST's ConvFuser; ``"mmim"``: UniM²AE w/MMIM's deblocks + MMIM)."""
    rules = lidar_encoder_rules() + attached_conv_rules() + bev_decoder_rules() + transfusion_head_rules()
    if swin_stages is not None:
        if fuser not in ("conv", "mmim"):
            raise ValueError(f"detector_rules: unknown fuser {fuser!r}; known: conv, mmim")
        rules += mmdet_swin_rules("encoders.camera.backbone.", "camera.", swin_stages, unfold_order=True)
        rules += camera_neck_rules() + depth_lss_rules()
        rules += conv_fuser_rules() if fuser == "conv" else mmim_detector_rules()
    return rules


def pretrain_export_rules(swin_stages: int = 4) -> tuple[KeyRule, ...]:
    """The ``convert.py`` export: VFE + SST blocks, the Swin (pre-training channel order: no reordering), MMIM."""
    return (lidar_encoder_rules()
            + mmdet_swin_rules("encoders.camera.backbone.", "camera.", swin_stages, unfold_order=False)
            + mmim_rules())


def _check_class_order() -> None:
    if OFFICIAL_OBJECT_CLASSES != DETECTION_CLASSES:
        raise InteropError(f"the official object_classes {OFFICIAL_OBJECT_CLASSES} differ from ours "
                           f"{DETECTION_CLASSES}: the heatmap channels would need a permutation")


def official_detector_state_dict_to_ours(
    sd: Mapping[str, torch.Tensor], model: nn.Module, source: str = "<state_dict>"
) -> tuple[dict[str, torch.Tensor], InteropReport]:
    """Map an official fine-tuned detector's state_dict onto ``model`` (a :class:`Detector`).

    Args:
        sd: official tensors (``{"state_dict": ...}`` already unwrapped); model: gives our names and shapes.
    Returns:
        (our key -> tensor, only keys ``model`` has; the report). ``model.load_state_dict(mapped, strict=True)``
        succeeds exactly when ``report.missing`` is empty.
    Raises:
        InteropError: a mapped tensor's shape differs from ours (message names both keys), or a key is ambiguous.
    """
    _check_class_order()
    camera = getattr(model, "camera", None)
    rules = detector_rules(camera.cfg.num_stages if camera is not None else None,
                           getattr(getattr(model, "cfg", None), "fuser", "conv"))
    return report_against(apply_rules(sd, rules), model.state_dict(), source, DETECTOR_LAYOUT)


def official_pretrain_export_to_ours(
    sd: Mapping[str, torch.Tensor], model: nn.Module | None = None, source: str = "<state_dict>",
    swin_stages: int = 4,
) -> tuple[dict[str, torch.Tensor], InteropReport]:
    """Map the official pre-training export (``unim2ae-pre.pth`` and its ``-lidar-only`` / ``-seg`` / ``-seg-c``
    variants) to our names.

    Without ``model``: every mapped tensor is returned; ``report.missing`` lists what the export never has
    (``mmim.level_encoding.weight`` when it holds MMIM layers). With ``model``: only keys ``model`` has (shapes
    checked); ``missing`` = ``model``'s tensors under :data:`PRETRAIN_PREFIXES` that the export does not fill.
    """
    mapping = apply_rules(sd, pretrain_export_rules(swin_stages))
    if model is None:
        has_mmim = any(k.startswith("mmim.") for k in mapping.tensors)
        return report_against(mapping, None, source, PRETRAIN_LAYOUT, PRETRAIN_NEVER_EXPORTED if has_mmim else ())
    own = {k: v for k, v in model.state_dict().items() if k.startswith(PRETRAIN_PREFIXES)}
    return report_against(mapping, own, source, PRETRAIN_LAYOUT)


def official_pretrain_to_ours(
    sd: Mapping[str, torch.Tensor], model: nn.Module, source: str = "<state_dict>"
) -> tuple[dict[str, torch.Tensor], InteropReport]:
    """Map the full official pre-training checkpoint onto ``model`` (a :class:`~unim2ae.models.unim2ae.UniM2AE`).

    Returns:
        (our key -> tensor, only keys ``model`` has; the report: ``missing`` = our tensors without a source,
        ``unmapped`` = official tensors without a counterpart, ``ignored`` = derived / unused ones).
    Raises:
        InteropError: a shape mismatch (another config: build ``model`` with the checkpoint's sizes).
    """
    to_volume = getattr(model, "camera_to_volume", None)
    grid = to_volume.camera_grid.grid_size if to_volume is not None else None
    return report_against(apply_rules(sd, pretrain_full_rules(grid)), model.state_dict(), source,
                          PRETRAIN_FULL_LAYOUT)


# ---- files -----------------------------------------------------------------------------------------------
def read_official(path: str | Path, trust_pickle: bool = False) -> dict[str, torch.Tensor]:
    """The tensors of an official ``.pth`` (mmcv ``{"state_dict": ..., "meta": ...}`` or a bare state_dict) or a
    ``.safetensors``. ``torch.load(weights_only=True)`` unless ``trust_pickle`` (only for files you trust: an
    unrestricted unpickle runs arbitrary code)."""
    path = Path(path)
    if not path.is_file():
        raise InteropError(f"{path}: no such checkpoint file")
    if path.suffix == ".safetensors":
        import safetensors.torch

        return safetensors.torch.load_file(str(path), device="cpu")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=not trust_pickle)
    except pickle.UnpicklingError as e:
        raise InteropError(f"{path}: holds Python objects beyond tensors and plain containers, which the safe "
                           f"loader refuses; pass trust_pickle=True (--trust-pickle) only if you trust the file "
                           f"({str(e).splitlines()[0]})") from e
    if isinstance(obj, Mapping) and isinstance(obj.get("state_dict"), Mapping):
        obj = obj["state_dict"]
    if not isinstance(obj, Mapping):
        raise InteropError(f"{path}: holds a {type(obj).__name__}, not a state_dict")
    bad = [k for k, v in obj.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise InteropError(f"{path}: non-tensor entries {bad[:5]}: not a state_dict")
    return dict(obj)


def detect_layout(keys) -> str:
    """:data:`DETECTOR_LAYOUT` when the keys hold a detection head or BEV decoder, :data:`PRETRAIN_FULL_LAYOUT`
    when they hold a module only the pre-training model has, :data:`PRETRAIN_LAYOUT` when they hold only encoders /
    the fuser."""
    keys = list(keys)
    if any(k.startswith(("heads.", "decoder.")) for k in keys):
        return DETECTOR_LAYOUT
    if any(k.startswith(PRETRAIN_FULL_MODULES) for k in keys):
        return PRETRAIN_FULL_LAYOUT
    if keys and all(k.startswith(("encoders.", "fuser.")) for k in keys):
        return PRETRAIN_LAYOUT
    raise InteropError(f"not an official UniM²AE checkpoint: top-level names {sorted({k.split('.')[0] for k in keys})}")


def load_official(model: nn.Module, path: str | Path, trust_pickle: bool = False, strict: bool = False,
                  layout: str | None = None) -> InteropReport:
    """Read, map and load an official checkpoint into ``model`` (in place); return the report.

    Args:
        layout: :data:`DETECTOR_LAYOUT`, :data:`PRETRAIN_LAYOUT` or :data:`PRETRAIN_FULL_LAYOUT`; None detects it
            from the keys.
        strict: raise when any of the model's tensors in scope stays without a source (``report.missing``).
    """
    sd = read_official(path, trust_pickle)
    layout = layout or detect_layout(sd)
    if layout == DETECTOR_LAYOUT:
        mapped, report = official_detector_state_dict_to_ours(sd, model, str(path))
    elif layout == PRETRAIN_LAYOUT:
        mapped, report = official_pretrain_export_to_ours(sd, model, str(path))
    elif layout == PRETRAIN_FULL_LAYOUT:
        mapped, report = official_pretrain_to_ours(sd, model, str(path))
    else:
        raise InteropError(f"unknown layout {layout!r}")
    if not mapped:
        raise InteropError(f"{path}: none of its {len(sd)} tensors fit {type(model).__name__}\n{report.summary()}")
    if strict and report.missing:
        raise InteropError(f"{path}: {len(report.missing)} tensors of the model have no source\n{report.summary()}")
    model.load_state_dict(mapped, strict=False)  # every mapped key is the model's, shapes checked
    return report
