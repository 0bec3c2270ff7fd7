"""``unim2ae export --checkpoint CKPT --out FILE.safetensors``: the transferable pre-trained parts.

Parts (those the model has): the LiDAR VFE and SST encoder, the camera Swin-T, MMIM and the two
volume transforms (LiDAR → volume, camera → volume). One safetensors file, tensors under their names
in :class:`~unim2ae.models.unim2ae.UniM2AE`, with a JSON manifest (also written as ``FILE.json``).
Load with :func:`unim2ae.train.export.load_part` / :func:`~unim2ae.train.export.load_into`.
"""

from __future__ import annotations

HELP = "export the transferable parts (VFE + SST encoder, Swin-T, MMIM, volume transforms) to one .safetensors"

# part name -> sub-module path in UniM2AE (present only when the model has it)
TRANSFER_PARTS: dict[str, str] = {
    "lidar_vfe": "lidar.vfe",
    "lidar_sst_encoder": "lidar.encoder",
    "camera_swin": "camera",
    "lidar_to_volume": "lidar_to_volume",
    "camera_to_volume": "camera_to_volume",
    "mmim": "mmim",
}


def add_arguments(parser) -> None:
    parser.add_argument("--checkpoint", required=True, help="checkpoint directory, or a run directory (newest)")
    parser.add_argument("--out", required=True, help="output .safetensors (a .json manifest is written beside it)")


def parts_of(model) -> dict[str, str]:
    """The entries of :data:`TRANSFER_PARTS` that ``model`` has (modalities and MMIM are optional)."""
    found = {}
    for name, path in TRANSFER_PARTS.items():
        try:
            module = model.get_submodule(path)
        except AttributeError:
            continue
        if module is not None:
            found[name] = path
    return found


def run(args) -> int:
    """Errors (a damaged checkpoint: CheckpointError, exit 4; an --out that is a directory: exit 2) propagate to
    the one boundary in :func:`unim2ae.cli.main`."""
    from pathlib import Path

    from unim2ae.config import ConfigError, to_dict
    from unim2ae.train import run_config as rc
    from unim2ae.train.checkpoint import load_checkpoint, load_weights
    from unim2ae.train.export import export_parts

    out = Path(args.out)
    if out.is_dir():
        raise ConfigError(f"{out}: --out is a directory; give a file name such as {out / 'encoders.safetensors'}")
    ck = load_checkpoint(args.checkpoint, with_state=False)
    cfg = rc.loads(ck.config_yaml, f"{ck.path}/config.yaml")
    model = rc.build_model(cfg)
    load_weights(model, ck.weights, ck.path)
    manifest = export_parts(model, parts_of(model), out, config=to_dict(cfg),
                            info={"checkpoint": str(ck.path), "step": ck.step})
    total = sum(p["num_params"] for p in manifest["parts"].values())
    print(f"export: wrote {out} ({total:,} parameters from {ck.path}, step {ck.step})")
    for name, part in manifest["parts"].items():
        print(f"  {name:20s} {part['module']:20s} {part['num_params']:>12,} parameters")
    return 0
