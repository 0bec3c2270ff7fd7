"""``unim2ae demo`` on a very small world: builds the data, trains, draws; a second call reuses the run."""

from __future__ import annotations

from PIL import Image

from unim2ae.cli import main
from unim2ae.train.checkpoint import load_checkpoint


def test_demo_builds_trains_and_draws(tmp_path, capsys):
    out, data = tmp_path / "run", tmp_path / "data"
    args = ["demo", "--out", str(out), "--data", str(data), "--scenes", "1", "--samples-per-scene", "2",
            "--image-size", "352", "198", "--azimuth-steps", "256", "--steps", "2", "--samples", "1"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "building a synthetic dataset" in text and "% lower" in text
    assert (data / "v1.0-mini").is_dir() and load_checkpoint(out).step == 2
    for rel in ("viz/loss_curve.png", "viz/after/cam_0.png", "viz/after/lidar_bev_0.png", "viz/before/cam_0.png"):
        assert Image.open(out / rel).size[0] >= 800, rel
    # again: the data and the finished run are reused, only the pictures are redrawn
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "building" not in text and "pre-training" not in text and "found the run" in text
