"""A per-sample cache of map rasters, keyed by sample token + augmentation + grid.

Rasters are packed bits (``np.packbits``, 6 x 200 x 200 -> 30 kB). Two levels: an in-memory LRU of
``max_items`` entries (per process, so per DataLoader worker) and, when ``directory`` is given, one
``<key>.npy`` file per raster shared by every process and run (written atomically: temp file + rename).
The key hashes the sample token, the location, the augmentation matrix rounded to 1e-6, the flips and
the grid, so a training sample with a fresh augmentation is a miss and the un-augmented evaluation
rasters are hits from the second epoch on.
"""

from __future__ import annotations

import hashlib
import os
from collections import OrderedDict
from pathlib import Path

import numpy as np

from unim2ae.data.segmentation.rasters import MapGrid

KEY_FORMAT = 1


def raster_key(
    token: str, location: str, lidar_aug: np.ndarray | None, flips: tuple[bool, bool] | None, grid: MapGrid
) -> str:
    """A 40-hex-digit key of one sample's raster."""
    a = np.eye(4) if lidar_aug is None else np.asarray(lidar_aug, dtype=np.float64)
    aug = np.round(a, 6) + 0.0  # + 0.0 turns -0.0 into 0.0
    h = hashlib.sha1(f"{KEY_FORMAT}|{token}|{location}|{flips}|{grid}|".encode())
    h.update(aug.tobytes())
    return h.hexdigest()


class MapRasterCache:
    """``get(key, shape)`` / ``put(key, mask)`` of ``(C, X, Y)`` bool rasters; counts hits and misses."""

    def __init__(self, directory: str | Path | None = None, max_items: int = 512):
        if max_items < 0:
            raise ValueError(f"MapRasterCache.max_items must be >= 0, got {max_items}")
        self.directory = None if directory is None else Path(directory)
        self.max_items = int(max_items)
        self._memory: OrderedDict[str, np.ndarray] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def _path(self, key: str) -> Path:
        return self.directory / f"{key}.npy"

    def get(self, key: str, shape: tuple[int, ...]) -> np.ndarray | None:
        """The cached raster of ``key`` (``shape`` bool) or ``None``."""
        packed = self._memory.get(key)
        if packed is not None:
            self._memory.move_to_end(key)
        elif self.directory is not None and self._path(key).is_file():
            packed = np.load(self._path(key))
            self._remember(key, packed)
        if packed is None:
            self.misses += 1
            return None
        self.hits += 1
        return np.unpackbits(packed, count=int(np.prod(shape))).astype(bool).reshape(shape)

    def put(self, key: str, mask: np.ndarray) -> None:
        packed = np.packbits(np.asarray(mask, dtype=bool).ravel())
        self._remember(key, packed)
        if self.directory is not None:
            self.directory.mkdir(parents=True, exist_ok=True)
            tmp = self.directory / f".{key}.{os.getpid()}.tmp.npy"
            np.save(tmp, packed)
            os.replace(tmp, self._path(key))

    def _remember(self, key: str, packed: np.ndarray) -> None:
        if self.max_items == 0:
            return
        self._memory[key] = packed
        self._memory.move_to_end(key)
        while len(self._memory) > self.max_items:
            self._memory.popitem(last=False)
