"""viz_segmentation: pixel colours of the rendered ground truth / prediction panels (a known raster block lands in
its class colour at its metres, x right and y up), bad shapes, and ``unim2ae visualize`` of a segmentation run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from unim2ae import viz_segmentation as vs
from unim2ae.data.segmentation.rasters import SEG_CLASSES, MapGrid

GRID = MapGrid((-10.0, 10.0), (-10.0, 10.0), 0.5)  # 40 x 40 cells
WALKWAY = SEG_CLASSES.index("walkway")


def rgb(fig) -> np.ndarray:
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(int)


def pixel(fig, ax, x, y) -> tuple[int, int]:
    dx, dy = ax.transData.transform((x, y))
    return int(round(fig.bbox.height - dy)), int(round(dx))


def blended(colour: str, alpha: float) -> np.ndarray:
    c = np.array([int(colour[i: i + 2], 16) for i in (1, 3, 5)])
    return alpha * c + (1 - alpha) * 255


def close(buf, rc, colour, tol=12) -> bool:
    return bool(np.abs(buf[rc] - colour).max() <= tol)


def _rasters():
    """Walkway ground truth: the block x in [4, 8) m, y in [-8, -2) m (cells 28..35 x 4..15); prediction p = 1 on
    the mirrored block x in [-8, -4) (the picture must tell them apart), 0.5 on drivable_area everywhere."""
    gt = torch.zeros(6, *GRID.shape, dtype=torch.bool)
    gt[WALKWAY, 28:36, 4:16] = True
    prob = torch.zeros(6, *GRID.shape)
    prob[WALKWAY, 4:12, 4:16] = 1.0
    prob[0] = 0.5
    return gt, prob


def test_the_walkway_block_has_its_colour_where_it_lies_x_right_y_up():
    gt, prob = _rasters()
    fig = vs.segmentation_figure(None, gt, prob, grid=GRID, title="t")
    buf = rgb(fig)
    ax_gt, ax_pred = fig.axes[2 * WALKWAY], fig.axes[2 * WALKWAY + 1]
    colour = vs.SEG_COLORS[WALKWAY]
    full = blended(colour, vs.RASTER_ALPHA)
    # cell i is centred at -10 + 0.5 i: cells 28..35 -> x 4..7.5, cells 4..15 -> y -8..-2.5
    assert close(buf, pixel(fig, ax_gt, 5.5, -5.0), full)
    assert close(buf, pixel(fig, ax_gt, -5.5, -5.0), (255, 255, 255))  # mirrored in x: empty
    assert close(buf, pixel(fig, ax_gt, 5.5, 5.0), (255, 255, 255))  # mirrored in y: empty
    assert close(buf, pixel(fig, ax_pred, -5.5, -5.0), full)
    assert close(buf, pixel(fig, ax_pred, 5.5, -5.0), (255, 255, 255))
    # a probability of 0.5 is drawn at half the opacity
    assert close(buf, pixel(fig, fig.axes[1], 0.0, 3.0), blended(vs.SEG_COLORS[0], vs.RASTER_ALPHA / 2))
    assert close(buf, pixel(fig, fig.axes[0], 0.0, 3.0), (255, 255, 255))
    # thresholded: p = 0.5 >= 0.4 is drawn as a full mask
    fig = vs.segmentation_figure(None, gt, prob, grid=GRID, threshold=0.4)
    buf = rgb(fig)
    assert close(buf, pixel(fig, fig.axes[1], 0.0, 3.0), blended(vs.SEG_COLORS[0], vs.RASTER_ALPHA))
    assert "x to the right, y up" in fig._suptitle.get_text()


def test_points_are_drawn_faintly_underneath():
    gt, prob = _rasters()
    pts = torch.tensor([[x, 6.0, 0.0] for x in np.linspace(-9, 9, 400)])  # a dense line at y = 6
    fig = vs.segmentation_figure(pts, gt, prob, grid=GRID)
    buf = rgb(fig)
    row, col = pixel(fig, fig.axes[2 * WALKWAY], 0.0, 6.0)
    win = buf[row - 2: row + 3, col - 2: col + 3]
    assert (win < 250).any() and (win > 170).all()  # visible, yet faint (no dark pixel)


def test_bad_shapes_raise(tmp_path):
    gt, prob = _rasters()
    with pytest.raises(ValueError, match="must be"):
        vs.segmentation_figure(None, gt[:5], prob[:5], grid=GRID)
    with pytest.raises(ValueError, match="must be"):
        vs.segmentation_figure(None, gt, prob[:, :-1], grid=GRID)
    assert vs.draw_segmentation(None, gt, prob, tmp_path / "a" / "seg.png", grid=GRID).is_file()


@pytest.mark.slow
def test_visualize_a_segmentation_run(tmp_path, capsys):
    from PIL import Image

    from unim2ae.cli import main

    root = tmp_path / "data"
    assert main(["make-demo-data", str(root), "--scenes", "1", "--samples-per-scene", "1", "--seed", "0",
                 "--image-size", "352", "198", "--azimuth-steps", "128", "--quiet"]) == 0
    run = tmp_path / "seg"
    assert main(["finetune", "--task", "segmentation", "--data", str(root), "--preset", "tiny", "--init", "none",
                 "--out", str(run), "--steps", "1", "--batch-size", "1", "--train.progress", "false"]) == 0
    out = tmp_path / "pics"
    assert main(["visualize", "--checkpoint", str(run), "--out", str(out)]) == 0
    assert "seg_0.png" in capsys.readouterr().out
    img = np.asarray(Image.open(out / "seg_0.png").convert("RGB")).astype(int)
    # the synthetic ego drives on a road: the drivable-area ground truth is drawn in its colour
    assert (np.abs(img - blended(vs.SEG_COLORS[0], vs.RASTER_ALPHA)).max(-1) <= 12).sum() > 1000
