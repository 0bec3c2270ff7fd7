"""Reading sensor files with checks: ``.pcd.bin`` LiDAR clouds and camera JPEGs.

Axis names: ``P`` points. A nuScenes ``.pcd.bin`` is a flat float32 array of ``P x 5`` values
``(x, y, z, intensity, ring_index)``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from unim2ae.data.errors import DataError

PCD_FEATURES = 5  # values per point stored in a nuScenes .pcd.bin


def load_points(path: str | Path, num_features: int = PCD_FEATURES) -> np.ndarray:
    """Read a ``.pcd.bin``. Returns ``(P, num_features)`` float32.

    Raises:
        DataError: missing file, size not a whole number of points, empty cloud, NaN/inf values.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "LiDAR file not found")
    record = num_features * 4
    size = path.stat().st_size
    if size == 0:
        raise DataError(path, "LiDAR file is empty (0 bytes)")
    if size % record:
        raise DataError(
            path,
            f"LiDAR file size {size} bytes is not a multiple of {record} ({num_features} float32 per point): "
            "truncated or not a nuScenes .pcd.bin",
        )
    points = np.fromfile(path, dtype=np.float32).reshape(-1, num_features)
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        bad = int((~finite).sum())
        first = int(np.argmin(finite))
        raise DataError(path, f"{bad} of {len(points)} points have NaN or inf values (first at row {first})")
    return points


def remove_close(points: np.ndarray, radius: float) -> np.ndarray:
    """Drop points with ``|x| < radius and |y| < radius`` (the official square filter). ``(P, F)`` -> ``(P', F)``."""
    if radius <= 0:
        return points
    close = (np.abs(points[:, 0]) < radius) & (np.abs(points[:, 1]) < radius)
    return points[~close]


def open_image(path: str | Path, expected_size: tuple[int, int] | None = None):
    """Open a camera image lazily (header only) and check its size. Returns a ``PIL.Image``.

    Args:
        expected_size: ``(W, H)`` the calibration refers to; a different file size is an error.
    Raises:
        DataError: missing file, not an image, or the wrong size.
    """
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise DataError(path, "camera image not found")
    try:
        img = Image.open(path)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise DataError(path, f"not a readable image: {e}") from e
    if expected_size is not None and tuple(img.size) != tuple(expected_size):
        img.close()
        w, h = expected_size
        raise DataError(path, f"image is {img.size[0]}x{img.size[1]} but the tables say {w}x{h}")
    return img


def decode(img, path: str | Path) -> None:
    """Force the (possibly drafted) decode of ``img`` in place; a corrupt or truncated file is a DataError."""
    try:
        img.load()
    except (OSError, SyntaxError, ValueError) as e:
        raise DataError(path, f"corrupt or truncated image: {e}") from e
