"""Initialise a fine-tuning model from pre-training (an export file or a pre-training checkpoint) and, for the
two-stage fusion recipe, from a stage-1 LiDAR-only detector.

Sources are named (``--init NAME=PATH``, a bare path meaning ``encoders``):

- ``encoders``: the pre-training encoders — ``lidar.vfe.*`` / ``lidar.encoder.*``, and for the fusion detectors
  ``camera.*`` (Swin-T) and ``mmim.*`` (the MMIM detector). With a ``stage1`` source as well, only the camera and
  MMIM tensors come from here (official ``convert_stage2``: every key not under the LiDAR encoder).
- ``swin``: an ImageNet / nuImages Swin-T checkpoint for the camera encoder, in the Microsoft, timm (>= 0.9) or mmdet
  layout (mmdet's PatchMerging tensors are reordered from its Unfold channel order to ours); applied after
  ``encoders``, so it replaces a pre-trained Swin.
- ``stage1``: a LiDAR-only detection fine-tuning run or checkpoint: every tensor whose name and shape match
  (LiDAR encoder, attached convs, SECOND/FPN, head); tensors of another shape (the 2-D attached convs against the
  MMIM detector's 3-D ones) are skipped and reported, as the official ``load_checkpoint(strict=False)`` does.

Parameter names are shared with :class:`~unim2ae.models.unim2ae.UniM2AE` (``lidar.vfe.*``, ``lidar.encoder.*``), so
loading is a name match — no key renaming. Every tensor of the model under the transferred prefixes is either
loaded or reported missing; every source tensor the model has no place for is reported unused; a tensor whose
shape differs is an error naming it (the SST/VFE weights do not depend on the grid, so a pre-training on
0.5 m voxels loads into 0.15 m pillars).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

# what pre-training transfers into the LiDAR-only detector (official convert.py: the VFE and the SST encoder)
LIDAR_PREFIXES: tuple[str, ...] = ("lidar.vfe.", "lidar.encoder.")
CAMERA_PREFIXES: tuple[str, ...] = ("camera.",)
MMIM_PREFIXES: tuple[str, ...] = ("mmim.",)
SOURCES = ("encoders", "stage1", "swin")


class InitError(ValueError):
    """The ``--init`` source is not a pre-training export/checkpoint, or does not fit; names the file."""


@dataclass(frozen=True)
class InitReport:
    """What :func:`load_pretrained` did. Key tuples are sorted."""

    source: str
    kind: str  # "export" | "pretraining checkpoint" | "stage-1 detector"
    loaded: tuple[str, ...]
    missing: tuple[str, ...]
    unused: tuple[str, ...]
    skipped: tuple[str, ...] = ()  # same name, another shape (stage 1 only)
    name: str = "encoders"

    def summary(self) -> str:
        def head(keys: tuple[str, ...]) -> str:
            return ", ".join(keys[:6]) + (", …" if len(keys) > 6 else "")

        lines = [f"init {self.name} from {self.kind} {self.source}: {len(self.loaded)} tensors loaded"]
        groups = sorted({".".join(k.split(".")[:2]) for k in self.loaded})
        lines.append(f"  loaded: {', '.join(groups)}")
        lines.append(f"  missing ({len(self.missing)}): {head(self.missing) or '-'}")
        lines.append(f"  unused in the source ({len(self.unused)}): {head(self.unused) or '-'}")
        if self.skipped:
            lines.append(f"  skipped, another shape ({len(self.skipped)}): {head(self.skipped)}")
        return "\n".join(lines)


def read_pretrained(path: str | Path) -> tuple[dict[str, torch.Tensor], str]:
    """The tensors of a pre-training export (``.safetensors``) or checkpoint (a run or ``step_*`` directory)."""
    from unim2ae.train import checkpoint as ckpt
    from unim2ae.train.export import ExportError, read_manifest

    path = Path(path)
    if path.is_file():
        try:
            read_manifest(path)
        except (ExportError, OSError, ValueError) as e:
            raise InitError(f"{path}: not a unim2ae export ({e})") from e
        import safetensors.torch

        return safetensors.torch.load_file(str(path), device="cpu"), "export"
    if not path.exists():
        raise InitError(f"{path}: no such export file or checkpoint directory")
    try:
        c = ckpt.load_checkpoint(path, with_state=False)
    except ckpt.CheckpointError as e:
        raise InitError(f"{path}: {e}") from e
    import yaml

    config = yaml.safe_load(c.config_yaml) or {}
    task = config.get("task", "pretrain") if isinstance(config, dict) else "pretrain"
    if task != "pretrain":
        raise InitError(f"{c.path}: a {task} fine-tuning checkpoint, not a pre-training one; --init takes a "
                        "pre-training export or checkpoint (continue a fine-tuning run with --resume)")
    return c.weights, "pretraining checkpoint"


def load_pretrained(model: nn.Module, path: str | Path, prefixes: tuple[str, ...] = LIDAR_PREFIXES) -> InitReport:
    """Copy every source tensor whose name and shape match a tensor of ``model`` under ``prefixes``."""
    source, kind = read_pretrained(path)
    own = model.state_dict()
    wanted = {k for k in own if k.startswith(prefixes)}
    loaded, mismatched = {}, []
    for k, v in source.items():
        if k not in wanted:
            continue
        if tuple(v.shape) != tuple(own[k].shape):
            mismatched.append(f"{k}: source {tuple(v.shape)} vs model {tuple(own[k].shape)}")
        else:
            loaded[k] = v
    if mismatched:
        raise InitError(f"{path}: {len(mismatched)} tensors do not fit the model (e.g. a different width): "
                        + "; ".join(mismatched[:5]))
    if not loaded:
        raise InitError(f"{path}: holds none of the model's {', '.join(p + '*' for p in prefixes)} tensors "
                        f"(its keys start with {sorted({k.split('.')[0] for k in source})})")
    with torch.no_grad():
        for k, v in loaded.items():
            own[k].copy_(v)  # state_dict tensors share storage with the parameters and buffers
    return InitReport(
        source=str(path),
        kind=kind,
        loaded=tuple(sorted(loaded)),
        missing=tuple(sorted(wanted - set(loaded))),
        unused=tuple(sorted(set(source) - set(loaded))),
    )


def read_stage1(path: str | Path) -> dict[str, torch.Tensor]:
    """The weights of a LiDAR-only detection fine-tuning run or checkpoint (task detection, modalities lidar)."""
    import yaml

    from unim2ae.train import checkpoint as ckpt

    try:
        c = ckpt.load_checkpoint(path, with_state=False)
    except ckpt.CheckpointError as e:
        raise InitError(f"{path}: {e}") from e
    config = yaml.safe_load(c.config_yaml) or {}
    model = config.get("model", {}) if isinstance(config, dict) else {}
    if not isinstance(config, dict) or config.get("task") != "detection" or model.get("modalities") != "lidar":
        raise InitError(f"{c.path}: stage1 must be a LiDAR-only detection fine-tuning checkpoint (task detection, "
                        f"modalities lidar), got task {config.get('task', 'pretrain')!r}")
    return c.weights


def load_stage1(model: nn.Module, path: str | Path) -> InitReport:
    """Copy every tensor of the stage-1 detector whose name and shape match ``model``; report the rest."""
    source = read_stage1(path)
    own = model.state_dict()
    loaded = {k: v for k, v in source.items() if k in own and tuple(v.shape) == tuple(own[k].shape)}
    skipped = sorted(k for k in source if k in own and k not in loaded)
    if not loaded:
        raise InitError(f"{path}: no tensor of the stage-1 detector fits this model")
    with torch.no_grad():
        for k, v in loaded.items():
            own[k].copy_(v)
    stage1_parts = tuple(sorted({k.split(".")[0] + "." for k in source}))
    return InitReport(source=str(path), kind="stage-1 detector", loaded=tuple(sorted(loaded)),
                      missing=tuple(sorted(k for k in own if k.startswith(stage1_parts) and k not in source)),
                      unused=tuple(sorted(k for k in source if k not in own)), skipped=tuple(skipped), name="stage1")


def load_swin(model: nn.Module, path: str | Path) -> InitReport:
    """An ImageNet / nuImages Swin checkpoint into ``model.camera`` (Microsoft / timm / mmdet layouts)."""
    from unim2ae.models.camera.weights import load_swin_weights, read_state_dict

    camera = getattr(model, "camera", None)
    if camera is None:
        raise InitError("--init swin=…: this model has no camera encoder (--modalities both)")
    try:
        raw = read_state_dict(path)
    except (OSError, ValueError, RuntimeError) as e:
        raise InitError(f"{path}: not a readable Swin checkpoint ({e})") from e
    marker = next((k for k in raw if "patch_embed.projection." in k), None)
    if marker is not None:  # mmdet SwinTransformer names (e.g. a nuImages detector's backbone)
        from unim2ae.downstream.interop.rules import apply_rules
        from unim2ae.downstream.interop.tables import mmdet_swin_rules

        prefix = marker[: marker.index("patch_embed.projection.")]
        mapping = apply_rules({k: v for k, v in raw.items() if k.startswith(prefix)},
                              mmdet_swin_rules(prefix, "camera.", camera.cfg.num_stages, unfold_order=True))
        own = model.state_dict()
        bad = [k for k, v in mapping.tensors.items() if k in own and own[k].shape != v.shape]
        if bad:
            raise InitError(f"{path}: Swin tensors of another shape, e.g. {bad[0]}")
        loaded = {k: v for k, v in mapping.tensors.items() if k in own}
        model.load_state_dict(loaded, strict=False)
        wanted = {k for k in own if k.startswith("camera.")}
        return InitReport(source=str(path), kind="mmdet Swin", loaded=tuple(sorted(loaded)),
                          missing=tuple(sorted(wanted - set(loaded))),
                          unused=tuple(sorted(set(raw) - set(mapping.sources.values()))), name="swin")
    try:
        r = load_swin_weights(camera, raw)
    except ValueError as e:
        raise InitError(f"{path}: {e}") from e
    return InitReport(source=str(path), kind=f"{r.layout} Swin", loaded=tuple(f"camera.{k}" for k in r.loaded),
                      missing=tuple(f"camera.{k}" for k in r.missing), unused=r.unexpected + r.ignored, name="swin")


def parse_sources(specs) -> dict[str, str]:
    """``["stage1=RUN", "encoders=FILE"]`` (a bare path = ``encoders``) -> ``{name: path}``; each name once."""
    out: dict[str, str] = {}
    for spec in specs:
        name, sep, path = str(spec).partition("=")
        if not sep:
            name, path = "encoders", str(spec)
        if name not in SOURCES:
            raise InitError(f"--init {spec!r}: unknown source {name!r}; known: {', '.join(SOURCES)}")
        if name in out:
            raise InitError(f"--init: {name} given twice ({out[name]}, {path})")
        if not path:
            raise InitError(f"--init {spec!r}: no path")
        out[name] = path
    return out


def encoder_prefixes(modalities: str, fuser: str, with_stage1: bool) -> tuple[str, ...]:
    """What ``encoders`` loads into a detector of these modalities (see the module docstring)."""
    if modalities == "camera":  # the camera-only segmentation model
        return CAMERA_PREFIXES
    prefixes: tuple[str, ...] = () if with_stage1 else LIDAR_PREFIXES
    if modalities == "both":
        prefixes += CAMERA_PREFIXES + (MMIM_PREFIXES if fuser == "mmim" else ())
    return prefixes


def load_sources(model: nn.Module, specs, modalities: str = "lidar", fuser: str = "conv") -> list[InitReport]:
    """Apply every ``--init`` source to ``model``: stage 1 first, then the pre-training encoders."""
    sources = parse_sources(specs)
    if "stage1" in sources and modalities != "both":
        raise InitError("--init stage1=… is the second stage of a fusion detector (--modalities both)")
    reports = []
    if "stage1" in sources:
        reports.append(load_stage1(model, sources["stage1"]))
    if "encoders" in sources:
        prefixes = encoder_prefixes(modalities, fuser, "stage1" in sources)
        reports.append(load_pretrained(model, sources["encoders"], prefixes))
    if "swin" in sources:
        reports.append(load_swin(model, sources["swin"]))
    return reports


def report_json(reports) -> str:
    """The reports as JSON (written to ``RUN_DIR/init.json``): one object per source, keyed by its name."""
    if isinstance(reports, InitReport):
        reports = [reports]
    return json.dumps({r.name: {"source": r.source, "kind": r.kind, "loaded": list(r.loaded),
                                "missing": list(r.missing), "unused": list(r.unused), "skipped": list(r.skipped)}
                       for r in reports}, indent=1)
