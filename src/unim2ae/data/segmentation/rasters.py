"""BEV map-segmentation ground truth of one sample through the devkit's ``NuScenesMap.get_map_mask``.

Axis names: ``C`` classes (6), ``X, Y`` raster cells along LiDAR x and y. Rasters are **x-major**
``(C, X, Y)`` bool: ``mask[c, i, j]`` is the cell at index ``i`` along x and ``j`` along y of the
(augmented) LiDAR frame. The devkit returns ``(layers, rows, cols)`` with rows along the patch's local
y and columns along its local x; :func:`devkit_to_xmajor` transposes.

The official ``LoadBEVSegmentation`` (reference §7.2), which this follows:

- ``lidar2global = ego2global @ lidar2ego @ inv(B)`` where ``B`` is the LiDAR augmentation before the
  flips (rotation, translation, scale); the patch is centred at the origin of that frame and turned by
  ``atan2`` of its x axis (degrees), ``100 x 100`` m, canvas ``200 x 200``;
- layers drivable_area, ped_crossing, walkway, stop_line, carpark_area, and divider = road_divider
  ∪ lane_divider;
- the flips come after: a mirror of x reverses axis X of the raster, a mirror of y axis Y.

Scale: the official patch is 100 m in *global* metres whatever the scale augmentation ``s``, so the
raster covers ``±50 s`` metres of the augmented frame while it is read as ``±50`` (the map does not
grow or shrink with the points). ``MapGrid.scale_patch=True`` instead takes a ``100 / s`` m patch, so
that cell ``i`` is exactly where the augmented points are; the default is the official behaviour.

Pixel centres: ``cv2`` puts pixel ``k`` at continuous coordinate ``k``, and the devkit maps local
``x`` to ``(x + 50) * 2``, so the devkit's cell ``i`` is centred at ``x = -50 + 0.5 i`` (not at the
nominal ``-50 + 0.5 (i + 1/2)`` the segmentation head samples): a quarter-metre offset inherited from
the devkit, kept as official. Polygons are filled with rounded vertices (edge pixels included), lines
drawn 2 pixels thick with truncated vertices.

``lidar_aug`` is the sample's ``(4, 4)`` ``A = F @ B`` (``p_aug = A p``, ``F = diag(±1, ±1, 1)``). The
flips are told by ``flips=(flip_x, flip_y)``; without them a mirror (``det < 0``) is read as a y flip
and no mirror as none (a double flip is a rotation by pi: the same raster up to the devkit's rounding).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SEG_CLASSES = ("drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area", "divider")
CLASS_LAYERS = {
    "drivable_area": ("drivable_area",),
    "ped_crossing": ("ped_crossing",),
    "walkway": ("walkway",),
    "stop_line": ("stop_line",),
    "carpark_area": ("carpark_area",),
    "divider": ("road_divider", "lane_divider"),
}
DEVKIT_LAYERS = tuple(layer for c in SEG_CLASSES for layer in CLASS_LAYERS[c])


@dataclass(frozen=True)
class MapGrid:
    """The BEV raster: ``x_range`` / ``y_range`` (m, LiDAR frame) at ``resolution`` m per cell.

    Default: the official 200 x 200 cells of 0.5 m over ±50 m (xbound = ybound = [-50, 50, 0.5]).
    ``scale_patch``: size the patch by the scale augmentation (see the module docstring).
    """

    x_range: tuple[float, float] = (-50.0, 50.0)
    y_range: tuple[float, float] = (-50.0, 50.0)
    resolution: float = 0.5
    scale_patch: bool = False

    def __post_init__(self):
        if self.resolution <= 0:
            raise ValueError(f"MapGrid.resolution must be > 0, got {self.resolution}")
        for name, (lo, hi) in (("x_range", self.x_range), ("y_range", self.y_range)):
            n = (hi - lo) / self.resolution
            if hi <= lo or abs(n - round(n)) > 1e-6:
                raise ValueError(f"MapGrid.{name} {(lo, hi)} must be increasing and a whole number of cells")

    @property
    def shape(self) -> tuple[int, int]:
        """``(X, Y)`` cells."""
        return (
            round((self.x_range[1] - self.x_range[0]) / self.resolution),
            round((self.y_range[1] - self.y_range[0]) / self.resolution),
        )

    @property
    def size(self) -> tuple[float, float]:
        """``(x, y)`` extent in metres."""
        return self.x_range[1] - self.x_range[0], self.y_range[1] - self.y_range[0]

    @property
    def centre(self) -> tuple[float, float]:
        return (self.x_range[0] + self.x_range[1]) / 2, (self.y_range[0] + self.y_range[1]) / 2


OFFICIAL_GRID = MapGrid()


def split_flips(lidar_aug: np.ndarray | None, flips: tuple[bool, bool] | None = None):
    """``(B (4, 4), flip_x, flip_y)`` with ``lidar_aug = F @ B``, ``F = diag(±1, ±1, 1, 1)``.

    Args:
        lidar_aug: ``(4, 4)`` sample augmentation ``p_aug = A p`` (``None``: identity).
        flips: the ``(flip_x, flip_y)`` the augmentation drew; ``None`` infers them (module docstring).
    """
    a = np.eye(4) if lidar_aug is None else np.asarray(lidar_aug, dtype=np.float64)
    if a.shape != (4, 4):
        raise ValueError(f"lidar_aug must be (4, 4), got {a.shape}")
    if flips is None:
        flips = (False, bool(np.linalg.det(a[:2, :2]) < 0))
    f = np.diag([-1.0 if flips[0] else 1.0, -1.0 if flips[1] else 1.0, 1.0, 1.0])
    return f @ a, bool(flips[0]), bool(flips[1])


def map_patch(lidar2global: np.ndarray, grid: MapGrid, scale: float = 1.0):
    """``(patch_box, patch_angle)`` of ``get_map_mask`` for the raster ``grid`` around a LiDAR pose.

    Args:
        lidar2global: ``(4, 4)`` (augmented, un-flipped) LiDAR frame -> global.
        scale: the augmentation's scale; used only when ``grid.scale_patch``.
    Returns:
        ``patch_box = (x_centre, y_centre, height, width)`` in global metres (height along the frame's y,
        width along its x), ``patch_angle`` in degrees (the frame's x axis, counter-clockwise from east).
    """
    m = np.asarray(lidar2global, dtype=np.float64)
    cx, cy = grid.centre
    centre = m[:3, :3] @ np.array([cx, cy, 0.0]) + m[:3, 3]
    axis = m[:3, :3] @ np.array([1.0, 0.0, 0.0])
    angle = float(np.degrees(np.arctan2(axis[1], axis[0])))
    k = 1.0 / scale if grid.scale_patch else 1.0
    w, h = grid.size
    return (float(centre[0]), float(centre[1]), h * k, w * k), angle


def devkit_to_xmajor(mask: np.ndarray) -> np.ndarray:
    """Devkit ``(L, rows = local y, cols = local x)`` -> x-major ``(L, X, Y)`` (a transposed view)."""
    if mask.ndim != 3:
        raise ValueError(f"expected a (L, rows, cols) devkit mask, got shape {mask.shape}")
    return mask.transpose(0, 2, 1)


def layers_to_classes(layers: np.ndarray) -> np.ndarray:
    """``(len(DEVKIT_LAYERS), X, Y)`` -> ``(6, X, Y)`` bool in ``SEG_CLASSES`` order (divider = union)."""
    named = dict(zip(DEVKIT_LAYERS, layers.astype(bool)))
    return np.stack([np.logical_or.reduce([named[n] for n in CLASS_LAYERS[c]]) for c in SEG_CLASSES])


def map_masks(
    nusc_map,
    lidar2global: np.ndarray,
    lidar_aug: np.ndarray | None = None,
    flips: tuple[bool, bool] | None = None,
    grid: MapGrid = OFFICIAL_GRID,
) -> np.ndarray:
    """The six class rasters ``(6, X, Y)`` bool (x-major) of the augmented LiDAR frame.

    Args:
        nusc_map: a ``NuScenesMap`` of the sample's location (:func:`~.devkit_map.load_map`).
        lidar2global: ``(4, 4)`` un-augmented key LiDAR -> global (``ego2global @ lidar2ego``).
        lidar_aug: ``(4, 4)`` the sample's augmentation ``A`` (``None``: identity).
        flips: ``(flip_x, flip_y)`` of ``A`` when known (see :func:`split_flips`).
        grid: the raster.
    """
    pre, flip_x, flip_y = split_flips(lidar_aug, flips)
    scale = float(np.sqrt(abs(np.linalg.det(pre[:2, :2]))))
    l2g = np.asarray(lidar2global, dtype=np.float64) @ np.linalg.inv(pre)
    patch_box, angle = map_patch(l2g, grid, scale)
    nx, ny = grid.shape
    raw = nusc_map.get_map_mask(patch_box, angle, list(DEVKIT_LAYERS), canvas_size=(ny, nx))
    out = layers_to_classes(devkit_to_xmajor(np.asarray(raw)))
    if flip_x:
        out = out[:, ::-1, :]
    if flip_y:
        out = out[:, :, ::-1]
    return np.ascontiguousarray(out)
