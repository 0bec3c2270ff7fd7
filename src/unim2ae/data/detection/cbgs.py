"""Class-balanced grouping and sampling (CBGS, reference §2.5): a fixed resampled list of frames.

For every class ``c``, ``n_c`` = the frames whose valid boxes contain ``c``; ``D = sum_c |n_c|``. Each class
draws ``int(|n_c| * (1/K) / (|n_c| / D))`` (about ``D / K``) frames of ``n_c`` with replacement; the
concatenation is the epoch (``len`` about ``D``), fixed for the whole run; the DataLoader shuffles it.
A class with no frame draws nothing (the official code would divide by zero).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch


def cbgs_indices(frame_classes: Sequence[np.ndarray], num_classes: int, seed: int = 0) -> np.ndarray:
    """The resampled frame list.

    Args:
        frame_classes: per frame, an int array of the labels of its valid boxes (repeats allowed,
            labels outside ``[0, num_classes)`` ignored).
        num_classes: ``K``.
        seed: the draw is ``numpy.random.default_rng(seed)``'s (class order 0..K-1).
    Returns:
        ``(~D,)`` int64 frame indices.
    """
    per_class: list[list[int]] = [[] for _ in range(num_classes)]
    for i, labels in enumerate(frame_classes):
        for c in np.unique(np.asarray(labels, dtype=np.int64)):
            if 0 <= c < num_classes:
                per_class[c].append(i)
    total = sum(len(v) for v in per_class)
    rng = np.random.default_rng(seed)
    out = []
    for frames in per_class:
        if not frames:
            continue
        ratio = (1.0 / num_classes) / (len(frames) / total)
        out.append(rng.choice(np.asarray(frames, dtype=np.int64), int(len(frames) * ratio), replace=True))
    return np.concatenate(out).astype(np.int64) if out else np.zeros((0,), dtype=np.int64)


class CBGSDataset(torch.utils.data.Dataset):
    """``ds[i] = dataset.load(indices[i], key=i)``: the CBGS list over a detection dataset.

    The augmentation of item ``i`` is seeded by ``(seed, epoch, i)`` (not by the frame), so the copies of
    one frame differ within an epoch. ``set_epoch`` is passed on.

    Args:
        dataset: a :class:`~unim2ae.data.detection.dataset.DetectionDataset` (its ``frame_labels()``
            gives the classes of each frame).
        seed: seed of the resampling (computed once, here).
    """

    def __init__(self, dataset, seed: int = 0) -> None:
        self.dataset = dataset
        self.indices = cbgs_indices(dataset.frame_labels(), dataset.num_classes, seed)
        if len(self.indices) == 0:
            raise ValueError("CBGSDataset: no frame has a valid box of any detection class")

    def __len__(self) -> int:
        return len(self.indices)

    def set_epoch(self, epoch: int) -> None:
        self.dataset.set_epoch(epoch)

    def __getitem__(self, index: int):
        return self.dataset.load(int(self.indices[index]), key=int(index))
