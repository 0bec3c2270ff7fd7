"""``unim2ae import-official CKPT --out OUT``: an official UniM²AE release file in this project's names.

- The official pre-training export (``convert.py`` output: ``encoders.lidar.*``, ``encoders.camera.backbone.*``,
  ``fuser.*``) becomes an ``unim2ae export`` file (``OUT`` = ``FILE.safetensors``) for ``finetune --init``.
- The FULL official pre-training checkpoint (``epoch_200.pth``: SST decoder, reconstruction heads, VolumeTransform,
  MMIM, camera decoder, ...) maps onto the whole pre-training model (``--preset`` picks its sizes): with ``OUT`` a
  directory it becomes a pre-training run directory (``config.yaml`` + one checkpoint) that ``unim2ae visualize
  --checkpoint OUT`` and ``unim2ae export --checkpoint OUT`` read; with ``OUT`` = ``FILE.safetensors`` it becomes
  an ``unim2ae export`` of its transferable parts directly. The occupancy head's class is flipped (fidelity L1).
- An official fine-tuned detector (TransFusion-L-SST / BEVFusion-SST, mmdet3d 0.x names) becomes a fine-tuning run
  directory (``OUT``) with one checkpoint and its config, for ``unim2ae evaluate --checkpoint OUT`` and
  ``visualize``; choose the detector with ``--preset/--modalities/--fuser`` (default: the paper LiDAR-only one).

Every conversion (key tables, the box-code rows of the head, the Swin PatchMerging order) is in docs/interop.md;
``OUT``'s ``import.json`` lists what was mapped, transformed, ignored, left unmapped and missing. ``.pth`` files are
read with ``torch.load(weights_only=True)``; a file holding Python objects needs ``--trust-pickle`` (only for files
you trust: unpickling can run code).
"""

from __future__ import annotations

HELP = ("convert an official UniM2AE checkpoint (pre-training checkpoint or export, fine-tuned detector) to this "
        "project's names")


def add_arguments(parser) -> None:
    from unim2ae.config import PRESETS

    parser.add_argument("checkpoint", help="official .pth (mmcv) or .safetensors")
    parser.add_argument("--out", required=True,
                        help="FILE.safetensors for a pre-training export; a run directory for a detector; either for "
                             "a full pre-training checkpoint")
    parser.add_argument("--trust-pickle", action="store_true",
                        help="allow an unrestricted unpickle of the .pth (runs code from the file: trusted files only)")
    parser.add_argument("--preset", choices=tuple(PRESETS), default="paper", help="detector preset (default paper)")
    parser.add_argument("--modalities", choices=("lidar", "both"), default="lidar", help="detector modalities")
    parser.add_argument("--fuser", choices=("conv", "mmim"), default="conv", help="fusion detector's fuser")


def run(args) -> int:
    from pathlib import Path

    from unim2ae.downstream.interop import InteropError
    from unim2ae.downstream.interop.convert import (
        DETECTOR_LAYOUT,
        PRETRAIN_FULL_LAYOUT,
        detect_layout,
        read_official,
    )
    from unim2ae.train.checkpoint import write_atomic

    try:
        sd = read_official(args.checkpoint, args.trust_pickle)
        layout = detect_layout(sd)
        out = Path(args.out)
        importer = {DETECTOR_LAYOUT: _import_detector, PRETRAIN_FULL_LAYOUT: _import_pretraining}.get(layout,
                                                                                                   _import_export)
        report = importer(args, sd, out)
    except (InteropError, OSError, ValueError) as e:
        print(f"import-official: FAILED: {e}")
        return 1
    print(report.summary())
    json_path = out / "import.json" if out.is_dir() else out.with_suffix(".import.json")
    write_atomic(json_path, report.to_json() + "\n")
    print(f"import-official: {layout} -> {out} (report {json_path})")
    return 0


def _import_export(args, sd, out):
    """The pre-training export -> an ``unim2ae export`` of the parts it fills."""
    import torch

    from unim2ae.commands.export import TRANSFER_PARTS
    from unim2ae.downstream.interop.convert import official_pretrain_export_to_ours
    from unim2ae.models.unim2ae import UniM2AE
    from unim2ae.presets import preset
    from unim2ae.train.export import export_parts

    if out.suffix != ".safetensors":
        raise ValueError(f"{out}: a pre-training export is written to a .safetensors file")
    torch.manual_seed(0)
    model = UniM2AE(preset(args.preset))
    mapped, report = official_pretrain_export_to_ours(sd, model, str(args.checkpoint))
    model.load_state_dict(mapped, strict=False)
    parts = {name: path for name, path in TRANSFER_PARTS.items()
             if any(k.startswith(path + ".") for k in mapped)}
    if not parts:
        raise ValueError(f"{args.checkpoint}: none of its tensors fit the {args.preset} pre-training model")
    export_parts(model, parts, out, info={"imported_from": str(args.checkpoint), "layout": "official export",
                                          "missing": list(report.missing)})
    return report


def _import_pretraining(args, sd, out):
    """The full pre-training checkpoint -> a pre-training run directory, or an export of its transferable parts."""
    import torch

    from unim2ae.commands.export import TRANSFER_PARTS
    from unim2ae.downstream.interop.convert import official_pretrain_to_ours
    from unim2ae.train import run_config as rc
    from unim2ae.train.checkpoint import latest_checkpoint, save_checkpoint, state_dict_for_saving
    from unim2ae.train.export import export_parts

    cfg = rc.run_preset(args.preset)
    model = rc.build_model(cfg)
    mapped, report = official_pretrain_to_ours(sd, model, str(args.checkpoint))
    if not mapped:
        raise ValueError(f"{args.checkpoint}: none of its tensors fit the {args.preset} pre-training model")
    model.load_state_dict(mapped, strict=False)
    info = {"imported_from": str(args.checkpoint), "layout": "official pre-training checkpoint",
            "missing": list(report.missing)}
    if out.suffix == ".safetensors":
        parts = {name: path for name, path in TRANSFER_PARTS.items()
                 if any(k.startswith(path + ".") for k in mapped)}
        export_parts(model, parts, out, info=info)
        return report
    if latest_checkpoint(out / "checkpoints") is not None:
        raise ValueError(f"{out} already holds a run; choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    text = rc.dumps(cfg)
    (out / "config.yaml").write_text(text)
    with torch.no_grad():
        save_checkpoint(out / "checkpoints", 0, state_dict_for_saving(model), info, text, 1)
    return report


def _import_detector(args, sd, out):
    """An official fine-tuned detector -> a fine-tuning run directory with one checkpoint."""
    from unim2ae.downstream import run_config as frc
    from unim2ae.downstream.interop.convert import official_detector_state_dict_to_ours
    from unim2ae.train.checkpoint import latest_checkpoint, save_checkpoint, state_dict_for_saving

    if latest_checkpoint(out / "checkpoints") is not None:
        raise ValueError(f"{out} already holds a run; choose another --out")
    cfg = frc.run_preset(args.preset, args.modalities, args.fuser)
    model = frc.build_model(cfg)
    mapped, report = official_detector_state_dict_to_ours(sd, model, str(args.checkpoint))
    if not mapped:
        raise ValueError(f"{args.checkpoint}: none of its tensors fit the detector\n{report.summary()}")
    model.load_state_dict(mapped, strict=False)
    out.mkdir(parents=True, exist_ok=True)
    text = frc.dumps(cfg)
    (out / "config.yaml").write_text(text)
    save_checkpoint(out / "checkpoints", 0, state_dict_for_saving(model), {"imported_from": str(args.checkpoint)},
                    text, 1)
    return report
