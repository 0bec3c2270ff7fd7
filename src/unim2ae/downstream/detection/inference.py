"""Run a fine-tuned detector over keyframes and write the devkit submission (then evaluate it).

The test pipeline is the official one (§2.3): no augmentation, the deterministic 9 most recent sweeps, one
sample per forward (the official test batch). Boxes leave the model in the key LiDAR frame and become
global devkit entries in :func:`~unim2ae.downstream.detection.submission.detections_to_submission`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from unim2ae.data.batch import collate
from unim2ae.downstream.detection.outputs import Detections
from unim2ae.downstream.detection.submission import detections_to_submission, write_submission


@torch.no_grad()
def predict(model, dataset, *, device: str | torch.device = "cpu", progress: bool = False) -> list[Detections]:
    """``model.detect`` on every sample of ``dataset`` (test mode), one at a time; boxes on the CPU."""
    model.eval().to(device)
    out = []
    items = range(len(dataset))
    if progress:
        from tqdm import tqdm

        items = tqdm(items, desc="detect", leave=False)
    for i in items:
        batch = collate([dataset[i]]).to(device)
        det = model.detect(batch)[0]
        out.append(Detections(det.boxes.float().cpu(), det.scores.float().cpu(), det.labels.cpu()))
    return out


def write_predictions(path: str | Path, keyframes: Sequence, detections: Sequence[Detections],
                      class_range=None) -> Path:
    """The devkit submission of ``detections`` (one per keyframe, same order)."""
    if len(keyframes) != len(detections):
        raise ValueError(f"write_predictions: {len(keyframes)} keyframes but {len(detections)} detections")
    results = {kf.token: detections_to_submission(kf, det, class_range) for kf, det in zip(keyframes, detections)}
    return write_submission(path, results)


def load_detector(checkpoint: str | Path):
    """``(cfg, model)`` of a fine-tuning checkpoint (a ``step_*`` directory or a run directory: its newest)."""
    from unim2ae.downstream import run_config as frc
    from unim2ae.train import checkpoint as ckpt

    c = ckpt.load_checkpoint(checkpoint, with_state=False)
    cfg = frc.loads(c.config_yaml, str(c.path / "config.yaml"))
    model = frc.build_model(cfg)
    ckpt.load_weights(model, c.weights, c.path)
    return cfg, model, c
