"""Label fractions (reference §9) select the documented indices; CBGS (§2.5) balances the classes."""

from __future__ import annotations

import numpy as np
import pytest

from unim2ae.data.detection.cbgs import CBGSDataset, cbgs_indices
from unim2ae.data.detection.fraction import label_fraction_rows


@pytest.mark.parametrize(
    ("fraction", "residues"),
    [(0.2, {0}), (0.4, {0, 2}), (0.6, {0, 2, 4}), (0.8, {0, 1, 2, 3}), (1.0, {0, 1, 2, 3, 4})],
)
def test_fraction_keeps_timestamp_positions_by_residue(fraction, residues):
    rng = np.random.default_rng(0)
    ts = rng.permutation(100) * 1000 + 7  # caller order is not timestamp order
    rows = label_fraction_rows(ts, fraction)
    ranks = np.argsort(np.argsort(ts))  # position of each keyframe in timestamp order
    assert set(ranks[rows] % 5) == residues and len(rows) == 20 * len(residues)
    assert (np.diff(ts[rows]) > 0).all()  # returned in timestamp order
    assert set(rows.tolist()) == {i for i in range(100) if ranks[i] % 5 in residues}


def test_fraction_documented_positions_and_bad_fraction():
    np.testing.assert_array_equal(label_fraction_rows(np.arange(12), 0.2), [0, 5, 10])
    np.testing.assert_array_equal(label_fraction_rows(np.arange(12), 0.4), [0, 2, 5, 7, 10])
    np.testing.assert_array_equal(label_fraction_rows(np.arange(12), 0.8), [0, 1, 2, 3, 5, 6, 7, 8, 10, 11])
    with pytest.raises(ValueError, match="label_fraction"):
        label_fraction_rows(np.arange(12), 0.5)


def test_cbgs_balances_single_class_frames():
    counts = [500, 200, 80, 40, 20, 10, 5, 3, 2, 1]
    frames = [np.array([c]) for c, n in enumerate(counts) for _ in range(n)]
    idx = cbgs_indices(frames, 10, seed=0)
    drawn = np.bincount([int(frames[i][0]) for i in idx], minlength=10)
    d = sum(counts)
    assert (np.abs(drawn - d / 10) <= 1).all(), drawn
    assert abs(len(idx) - d) <= 10


def test_cbgs_multi_class_frames_length_and_seed():
    rng = np.random.default_rng(0)
    frames = [rng.choice(10, size=rng.integers(1, 4), p=np.linspace(2, 0.2, 10) / 11) for _ in range(300)]
    d = sum(len(np.unique(f)) for f in frames)
    a, b, c = cbgs_indices(frames, 10, 0), cbgs_indices(frames, 10, 0), cbgs_indices(frames, 10, 1)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert abs(len(a) - d) <= 10
    # every class is in at least ~D/10 of the drawn frames; the rarest class gains share
    per_class = np.array([sum(k in frames[i] for i in a) for k in range(10)])
    before = np.array([sum(k in f for f in frames) for k in range(10)])
    assert per_class[9] / len(a) > 2 * before[9] / len(frames)
    assert per_class.min() >= len(a) / 10 - 1


def test_cbgs_skips_empty_classes_and_wrapper_passes_its_index():
    frames = [np.array([0]), np.array([0, 3]), np.array([3]), np.array([], dtype=np.int64)]
    # D = 4 (class 0 in 2 frames, class 3 in 2); each present class draws int(2 * (1/10) / (2/4)) = int(0.4) = 0
    assert len(cbgs_indices(frames, 10, seed=0)) == 0
    # with K = 4 classes: int(2 * (1/4) / (2/4)) = 1 draw each, from that class's frames
    idx = cbgs_indices(frames, 4, seed=0)
    assert len(idx) == 2 and idx[0] in (0, 1) and idx[1] in (1, 2)

    class Fake:
        num_classes = 2

        def __init__(self):
            self.epoch = None

        def frame_labels(self):
            return [np.array([0]), np.array([0, 1]), np.array([1]), np.array([], dtype=np.int64)]

        def set_epoch(self, e):
            self.epoch = e

        def load(self, index, key):
            return index, key

    fake = Fake()
    ds = CBGSDataset(fake, seed=0)
    ds.set_epoch(4)
    assert fake.epoch == 4 and len(ds) == 4  # 2 classes x int(2 * 0.5 / 0.5)
    assert set(ds.indices.tolist()) <= {0, 1, 2}
    assert [ds[i] for i in range(len(ds))] == [(int(j), i) for i, j in enumerate(ds.indices)]
