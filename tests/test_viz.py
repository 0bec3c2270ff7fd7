"""viz: readable PNGs from plain tensors; matplotlib is imported lazily."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from PIL import Image

from unim2ae import viz

MEAN, STD = (123.675, 116.28, 103.53), (58.395, 57.12, 57.375)


def test_camera_grid_has_one_row_per_camera(tmp_path):
    imgs = torch.randn(3, 3, 32, 88)
    removed = torch.zeros(3, 32, 88, dtype=torch.bool)
    removed[:, :16, :32] = True
    out = viz.plot_camera_reconstruction(imgs, removed, imgs * 0.5, MEAN, STD, tmp_path / "cam.png",
                                         names=["FRONT", "LEFT", "RIGHT"])
    w, h = Image.open(out).size
    assert w >= 1200 and h >= 300  # large enough to read
    with pytest.raises(ValueError, match="do not fit"):
        viz.plot_camera_reconstruction(imgs, removed[:2], imgs, MEAN, STD, tmp_path / "bad.png")


def test_camera_row_is_original_masked_reconstruction_and_pasted():
    torch.manual_seed(0)
    img, rec = torch.randn(3, 32, 64) * 0.3, torch.randn(3, 32, 64) * 0.3
    removed = torch.zeros(32, 64, dtype=torch.bool)
    removed[:, 32:] = True  # the right half removed
    orig, masked, recon, pasted = viz.camera_panels(img, removed, rec, MEAN, STD)
    np.testing.assert_array_equal(orig, viz.denormalize(img, MEAN, STD))
    np.testing.assert_array_equal(recon, viz.denormalize(rec, MEAN, STD))
    np.testing.assert_array_equal(masked[:, :32], orig[:, :32])
    assert (masked[:, 32:] == 0.5).all()
    np.testing.assert_array_equal(pasted[:, :32], orig[:, :32])
    np.testing.assert_array_equal(pasted[:, 32:], recon[:, 32:])


def test_denormalize_inverts_normalisation():
    rgb = torch.rand(3, 4, 5) * 255
    norm = (rgb - torch.tensor(MEAN)[:, None, None]) / torch.tensor(STD)[:, None, None]
    np.testing.assert_allclose(viz.denormalize(norm, MEAN, STD), rgb.permute(1, 2, 0).numpy() / 255, atol=1e-5)


def test_lidar_bev_and_loss_curve(tmp_path):
    pts = torch.rand(500, 3) * 20 - 10
    occ = np.full((40, 40), np.nan)
    occ[10:20, 10:20] = 0.7
    out = viz.plot_lidar_bev(pts, pts[:100], pts[:100] + 0.1, (-10, -10, 10, 10), tmp_path / "bev.png", occupancy=occ)
    assert Image.open(out).size[0] >= 1000
    recs = [{"step": s, "loss": 2.0 / s, "lr": 1e-3, "terms/a": 1.0 / s, "skipped": False} for s in range(1, 20)]
    recs.append({"event": "done"})
    out = viz.plot_loss_curve(recs, tmp_path / "loss.png")
    assert Image.open(out).size[0] >= 800
    with pytest.raises(ValueError, match="no finite loss"):
        viz.plot_loss_curve([{"event": "start"}], tmp_path / "none.png")


def test_library_imports_do_not_pull_matplotlib():
    code = ("import sys, unim2ae.viz, unim2ae.train.loop, unim2ae.train.checkpoint; "
            "assert 'matplotlib' not in sys.modules, 'matplotlib imported eagerly'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
