"""Pre-training variants: each one the paper's ablation switch as dotted overrides of ``unim2ae pretrain``.

A variant is a pre-training run of its own (one run directory, ``OUT/pretrain/<name>``). Two rows of two
tables that name the same variant (the default UniM2AE is also the 75/70 masking row and the 2-z-layer row;
the BEV variant is also the 1-z-layer row) share that run. ``scratch`` is no pre-training at all.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass


@dataclass(frozen=True)
class Variant:
    """Attributes:
        name: run-directory name and the ``variant`` column of ``results.csv``.
        label: how the report names it.
        overrides: dotted overrides of the pre-training preset (``model.modalities=lidar`` ...); ``()`` = the preset.
        pretrained: False only for the scratch variants (the detector starts from its initialisation).
        has_lidar: whether the pre-training has a LiDAR encoder (the LiDAR detector transfers only that).
        model_overrides: dotted overrides of the model's shape (``model.lidar.d_model=64`` ...), given to the
            pre-training and to every fine-tuning and frozen probe of the variant alike: an export loads only into
            a model of its own shape. A scratch variant with them is the random model of that shape
            (:func:`random_twin`).
    """

    name: str
    label: str
    overrides: tuple[str, ...] = ()
    pretrained: bool = True
    has_lidar: bool = True
    model_overrides: tuple[str, ...] = ()


# the paper's LiDAR loss (Chamfer + occupancy); the official code adds a point-count term (fidelity L10)
PAPER_LOSS = ("model.loss_weights.lidar_num_points=0",)


# twice the tiny / small presets' LiDAR width (32): the VFE's last layer, the SST tokens and its feed-forward layer
LIDAR_WIDTH_64 = ("model.lidar.vfe_channels=[16,64]", "model.lidar.d_model=64", "model.lidar.ffn_dim=128")


def _mask(camera: float, lidar: float) -> tuple[str, ...]:
    return (f"model.camera.mask_ratio={camera}", f"model.lidar.mask_ratio={lidar}")


def _with_paper_loss(base: Variant) -> Variant:
    return Variant(f"{base.name}_paper_loss", f"{base.label}, the paper's LiDAR loss", (*base.overrides, *PAPER_LOSS))


def _lidar_width_64(base: Variant) -> Variant:
    return dataclasses.replace(base, name=f"{base.name}_lidar64", label=f"{base.label}, LiDAR width 64",
                               model_overrides=(*base.model_overrides, *LIDAR_WIDTH_64))


_VARIANTS = (
    Variant("scratch", "Random (scratch)", pretrained=False),
    Variant("lidar_only", "LiDAR-only pre-training", ("model.modalities=lidar",)),
    Variant("camera_only", "camera-only pre-training", ("model.modalities=camera",), has_lidar=False),
    Variant("cl_bev", "C+L, BEV interaction space (1 z layer)",
            ("model.fusion.volume_z=1", "model.fusion.camera_grid_scale=[2,2,1]")),
    Variant("cl_volume_no_mmim", "C+L, 3-D volume without MMIM", ("model.fusion.mmim=false",)),
    Variant("unim2ae", "UniM2AE (C+L, 3-D volume, MMIM; masks 75/70, 2 z layers)"),
    Variant("unim2ae_paper_loss", "UniM2AE with the paper's LiDAR loss (no point-count term)", PAPER_LOSS),
    Variant("mask_60_60", "UniM2AE, masks C 60 % / L 60 %", _mask(0.6, 0.6)),
    Variant("mask_70_70", "UniM2AE, masks C 70 % / L 70 %", _mask(0.7, 0.7)),
    Variant("mask_80_80", "UniM2AE, masks C 80 % / L 80 %", _mask(0.8, 0.8)),
    Variant("z4", "UniM2AE, 4 z layers", ("model.fusion.volume_z=4",)),
    Variant("z8", "UniM2AE, 8 z layers", ("model.fusion.volume_z=8",)),
)
# + the module ablation's pre-trainings with the paper's loss (table module_ablation_paper_loss) and the scratch
# and paper-loss UniM2AE models at twice the LiDAR width (table lidar_width)
VARIANTS: dict[str, Variant] = {v.name: v for v in (
    *_VARIANTS, *(_with_paper_loss(v) for v in _VARIANTS if v.name in ("lidar_only", "cl_bev", "cl_volume_no_mmim")),
    *(_lidar_width_64(v) for v in _VARIANTS if v.name in ("scratch", "unim2ae_paper_loss")))}


def variant(name: str) -> Variant:
    """The variant ``name``; an unknown name is a ``ValueError`` listing the known ones."""
    if name not in VARIANTS:
        raise ValueError(f"unknown pre-training variant {name!r}; known: {', '.join(VARIANTS)}")
    return VARIANTS[name]


def random_twin(v: Variant) -> str:
    """The scratch variant of ``v``'s model shape (``v`` itself when it is one): the random model a pre-training of
    that shape is compared with; a ``ValueError`` when no such variant exists."""
    for other in VARIANTS.values():
        if not other.pretrained and other.model_overrides == v.model_overrides:
            return other.name
    raise ValueError(f"variant {v.name!r}: no scratch variant has its model overrides {v.model_overrides}")
