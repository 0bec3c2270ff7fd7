"""Reading sensor files with checks: ``.pcd.bin`` LiDAR clouds and camera JPEGs.

Axis names: ``P`` points. A nuScenes ``.pcd.bin`` is a flat float32 array of ``P x 5`` values
``(x, y, z, intensity, ring_index)``. Every failure, whatever the bytes, is a :class:`DataError`
naming the file; values outside the documented ranges (:mod:`unim2ae.data.plausibility`) are one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from unim2ae.data.errors import DataError
from unim2ae.data.plausibility import point_problem

PCD_FEATURES = 5  # values per point stored in a nuScenes .pcd.bin
# Image modes PIL converts to RGB (what the pipeline feeds the network).
RGB_CONVERTIBLE = frozenset(
    {"1", "L", "P", "RGB", "RGBA", "RGBX", "CMYK", "YCbCr", "LA", "La", "PA", "I", "F", "LAB", "HSV"}
)
# What PIL raises on bytes it cannot parse, besides OSError (truncated, corrupt, unidentified):
# malformed headers surface as any of these.
_PIL_ERRORS = (OSError, SyntaxError, ValueError, TypeError, IndexError, KeyError, EOFError, ZeroDivisionError,
               OverflowError, MemoryError, RuntimeError)


def load_points(path: str | Path, num_features: int = PCD_FEATURES) -> np.ndarray:
    """Read a ``.pcd.bin``. Returns ``(P, num_features)`` float32.

    Raises:
        DataError: missing or unreadable file, size not a whole number of points, empty cloud,
            NaN/inf values, values outside the documented ranges (coordinates, intensity).
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "LiDAR file not found")
    record = num_features * 4
    try:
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
    except OSError as e:
        raise DataError(path, f"cannot read the LiDAR file: {e.strerror or e}") from e
    if (why := point_problem(points)) is not None:
        raise DataError(path, why)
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
        DataError: missing or unreadable file, not an image, a mode that has no RGB, or the wrong size.
    """
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise DataError(path, "camera image not found")
    try:
        img = Image.open(path)
    except PermissionError as e:
        raise DataError(path, f"cannot read the camera image: {e.strerror or e}") from e
    except (*_PIL_ERRORS, Image.DecompressionBombError) as e:
        raise DataError(path, f"not a readable image: {type(e).__name__}: {e}") from e
    if img.mode not in RGB_CONVERTIBLE:
        img.close()
        raise DataError(path, f"not a readable image: mode {img.mode} has no RGB conversion")
    if expected_size is not None and tuple(img.size) != tuple(expected_size):
        img.close()
        w, h = expected_size
        raise DataError(path, f"image is {img.size[0]}x{img.size[1]} but the tables say {w}x{h}")
    return img


def decode(img, path: str | Path) -> None:
    """Force the (possibly drafted) decode of ``img`` in place; a corrupt or truncated file is a DataError."""
    from PIL import Image

    try:
        img.load()
    except (*_PIL_ERRORS, Image.DecompressionBombError) as e:
        raise DataError(path, f"corrupt or truncated image: {type(e).__name__}: {e}") from e
