"""Bad input gets a DataError naming the file and the problem (never a silent skip, never a deep crash)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from unim2ae.data.config import DataConfig
from unim2ae.data.dataset import PretrainDataset
from unim2ae.data.errors import DataError
from unim2ae.data.loading import load_points


def _broken_copy(src: str, tmp_path: Path, data: bytes, name: str | None = None) -> Path:
    dst = tmp_path / (name or Path(src).name)
    dst.write_bytes(data)
    return dst


def _sample_with(real_index, paper_grid, cfg: DataConfig | None = None, **changes):
    k = replace(real_index.keyframes[0], **changes)
    return PretrainDataset([k], cfg or DataConfig.tiny(), paper_grid, train=False)[0]


def _with_camera(real_index, cam_index: int, **changes):
    k = real_index.keyframes[0]
    cams = list(k.cameras)
    cams[cam_index] = replace(cams[cam_index], **changes)
    return tuple(cams)


def test_truncated_pcd_bin(real_index, paper_grid, tmp_path):
    src = real_index.keyframes[0].lidar_path
    bad = _broken_copy(src, tmp_path, Path(src).read_bytes()[:-7])
    with pytest.raises(DataError, match="not a multiple of 20") as e:
        _sample_with(real_index, paper_grid, lidar_path=str(bad))
    assert str(bad) in str(e.value)


def test_pcd_bin_with_wrong_point_size(tmp_path):
    bad = tmp_path / "four_floats.pcd.bin"
    np.zeros((7, 4), dtype=np.float32).tofile(bad)  # 112 bytes: not 5 floats per point
    with pytest.raises(DataError, match="not a multiple of 20"):
        load_points(bad)
    assert load_points(bad, num_features=4).shape == (7, 4)


def test_empty_and_missing_pcd_bin(tmp_path):
    empty = tmp_path / "empty.pcd.bin"
    empty.write_bytes(b"")
    with pytest.raises(DataError, match="empty") as e:
        load_points(empty)
    assert str(empty) in str(e.value)
    with pytest.raises(DataError, match="not found"):
        load_points(tmp_path / "missing.pcd.bin")


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_points(real_index, paper_grid, tmp_path, value):
    pts = load_points(real_index.keyframes[0].lidar_path).copy()
    pts[123, 1] = value
    bad = tmp_path / "nan.pcd.bin"
    pts.tofile(bad)
    with pytest.raises(DataError, match="NaN or inf.*row 123") as e:
        _sample_with(real_index, paper_grid, lidar_path=str(bad))
    assert str(bad) in str(e.value)


def test_cloud_empty_after_filtering(real_index, paper_grid, tmp_path):
    pts = np.zeros((50, 5), dtype=np.float32)
    pts[:, 0] = np.linspace(-1.5, 1.5, 50)  # all inside the 2 m close square
    bad = tmp_path / "close.pcd.bin"
    pts.tofile(bad)
    cfg = replace(DataConfig.tiny(), check_projection=False)
    with pytest.raises(DataError, match="no LiDAR point .* left after") as e:
        _sample_with(real_index, paper_grid, cfg, lidar_path=str(bad))
    assert str(bad) in str(e.value)
    pts[:, 0] = 80.0  # all beyond the range
    pts.tofile(bad)
    with pytest.raises(DataError, match="no LiDAR point"):
        _sample_with(real_index, paper_grid, cfg, lidar_path=str(bad))


def test_missing_jpeg(real_index, paper_grid, tmp_path):
    missing = tmp_path / "gone.jpg"
    cams = _with_camera(real_index, 2, path=str(missing))
    with pytest.raises(DataError, match="camera image not found") as e:
        _sample_with(real_index, paper_grid, cameras=cams)
    assert str(missing) in str(e.value)


def test_truncated_jpeg(real_index, paper_grid, tmp_path):
    src = real_index.keyframes[0].cameras[1].path
    data = Path(src).read_bytes()
    bad = _broken_copy(src, tmp_path, data[: len(data) // 2])
    cams = _with_camera(real_index, 1, path=str(bad))
    for draft in (True, False):
        cfg = replace(DataConfig.tiny(), jpeg_draft=draft)
        with pytest.raises(DataError, match="corrupt or truncated") as e:
            _sample_with(real_index, paper_grid, cfg, cameras=cams)
        assert str(bad) in str(e.value)


def test_garbage_jpeg(real_index, paper_grid, tmp_path):
    bad = tmp_path / "garbage.jpg"
    bad.write_bytes(b"\x00not a jpeg" * 100)
    cams = _with_camera(real_index, 0, path=str(bad))
    with pytest.raises(DataError, match="not a readable image") as e:
        _sample_with(real_index, paper_grid, cameras=cams)
    assert str(bad) in str(e.value)


def test_image_size_differs_from_tables(real_index, paper_grid):
    cams = _with_camera(real_index, 3, width=1920, height=1080)
    with pytest.raises(DataError, match="image is 1600x900 but the tables say 1920x1080") as e:
        _sample_with(real_index, paper_grid, cameras=cams)
    assert str(e.value).startswith(f"{cams[3].path}: ")


def test_calibration_that_projects_nothing(real_index, paper_grid):
    k = real_index.keyframes[0]
    k_bad = k.cameras[4].intrinsics.copy()
    k_bad[0, 2] = 1e6  # principal point far outside the image
    cams = _with_camera(real_index, 4, intrinsics=k_bad)
    with pytest.raises(DataError, match="CAM_BACK_LEFT calibration projects none") as e:
        _sample_with(real_index, paper_grid, cameras=cams)
    assert k.cameras[4].path in str(e.value)
