"""Label fractions of the data-efficiency experiments (reference §9, the official ``load_interval``).

The training keyframes are sorted by timestamp (stable), then keyframe ``i`` of that order is kept iff
``i mod 5`` is in the fraction's residue set. This is applied before CBGS (reference §9: fraction of
frames first, then class-balanced resampling of that subset).
"""

from __future__ import annotations

import numpy as np

# fraction -> kept residues of i mod 5 (official: load_interval 5, 2.5, 1.66, 1.25, 1)
FRACTION_RESIDUES: dict[float, tuple[int, ...]] = {
    0.2: (0,),
    0.4: (0, 2),
    0.6: (0, 2, 4),
    0.8: (0, 1, 2, 3),
    1.0: (0, 1, 2, 3, 4),
}


def check_fraction(fraction: float) -> float:
    """Return ``fraction`` as one of :data:`FRACTION_RESIDUES`' keys, else raise ``ValueError``."""
    for f in FRACTION_RESIDUES:
        if abs(float(fraction) - f) < 1e-9:
            return f
    raise ValueError(f"label_fraction must be one of {sorted(FRACTION_RESIDUES)}, got {fraction}")


def label_fraction_rows(timestamps_us: np.ndarray, fraction: float) -> np.ndarray:
    """Positions of the kept keyframes.

    Args:
        timestamps_us: ``(N,)`` keyframe timestamps, in the order of the caller's keyframes.
        fraction: one of 0.2, 0.4, 0.6, 0.8, 1.0.
    Returns:
        ``(N',)`` int64 positions into the caller's keyframes, in timestamp order.
    """
    residues = np.array(FRACTION_RESIDUES[check_fraction(fraction)])
    order = np.argsort(np.asarray(timestamps_us, dtype=np.int64), kind="stable")
    return order[np.isin(np.arange(len(order)) % 5, residues)].astype(np.int64)
