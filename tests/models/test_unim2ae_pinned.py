"""Pinned losses: the tiny and paper presets on a fixed seed (real frame, one synthetic keyframe) give the
numbers recorded before the encoder/decoder recomposition (tests/models/pinned_losses.json). Parameters are
drawn per name (``pinned_losses.deterministic_init``), so module construction order does not matter.

On this CPU with one thread the numbers are bit-identical; the comparison allows 1e-5 relative so that another
CPU's BLAS kernels (summation order) do not fail it. The suite checks the paper preset on the real frame only (a
paper case costs ~40 s on one core); the synthetic keyframe is checked at the tiny preset, and its paper pin
stays in the JSON (``pinned_terms("paper", "synthetic", ...)`` reproduces it).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from pinned_losses import CASES, pinned_terms

PINS = json.loads((Path(__file__).parent / "pinned_losses.json").read_text())
CHECKED = tuple(c for c in CASES if c != ("paper", "synthetic"))


@pytest.mark.slow
@pytest.mark.parametrize("preset_name,source", CHECKED, ids=[f"{p}-{s}" for p, s in CHECKED])
def test_pinned_losses(preset_name, source, real_frame, tmp_path_factory):
    got = pinned_terms(preset_name, source, real_frame, tmp_path_factory.getbasetemp())
    want = PINS[f"{preset_name}/{source}"]
    assert set(got) == set(want)
    for name, value in want.items():
        assert got[name] == pytest.approx(value, rel=1e-5, abs=0), name
