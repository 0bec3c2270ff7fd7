"""Helpers of the segmentation ground-truth tests (imported by name: a unique module name)."""

from __future__ import annotations

import json
from pathlib import Path

from unim2ae.data.synthetic import CameraConfig, LidarConfig, SyntheticConfig


def seg_config() -> SyntheticConfig:
    """One scene, one keyframe, tiny sensors: the map is what these tests read."""
    return SyntheticConfig(
        scenes=1,
        samples_per_scene=1,
        seed=3,
        camera=CameraConfig(image_size=(32, 18)),
        lidar=LidarConfig(azimuth_steps=96),
    )


def write_expansion(root: Path, location: str, polygons: dict, lines: dict) -> Path:
    """A minimal devkit map expansion: ``polygons`` / ``lines`` ``{layer: [[(x, y), ...], ...]}`` (global m)."""
    doc: dict = {"version": "1.3", "canvas_edge": [2000.0, 2000.0], "node": [], "line": [], "polygon": []}
    for layer in (
        "drivable_area",
        "road_segment",
        "road_block",
        "lane",
        "ped_crossing",
        "walkway",
        "stop_line",
        "carpark_area",
        "road_divider",
        "lane_divider",
        "traffic_light",
        "lane_connector",
    ):
        doc[layer] = []
    doc.update({"arcline_path_3": {}, "connectivity": {}})

    def nodes(pts) -> list[str]:
        out = []
        for x, y in pts:
            t = f"n{len(doc['node'])}"
            doc["node"].append({"token": t, "x": float(x), "y": float(y)})
            out.append(t)
        return out

    for layer, polys in polygons.items():
        for k, pts in enumerate(polys):
            pt = f"p{len(doc['polygon'])}"
            doc["polygon"].append({"token": pt, "exterior_node_tokens": nodes(pts), "holes": []})
            if layer == "drivable_area":
                doc[layer].append({"token": f"{layer}{k}", "polygon_tokens": [pt]})
            elif layer == "stop_line":
                doc[layer].append(
                    {
                        "token": f"{layer}{k}",
                        "polygon_token": pt,
                        "stop_line_type": "STOP_SIGN",
                        "ped_crossing_tokens": [],
                        "traffic_light_tokens": [],
                    }
                )
            else:
                doc[layer].append({"token": f"{layer}{k}", "polygon_token": pt})
    for layer, ls in lines.items():
        for k, pts in enumerate(ls):
            lt = f"l{len(doc['line'])}"
            doc["line"].append({"token": lt, "node_tokens": nodes(pts)})
            doc[layer].append({"token": f"{layer}{k}", "line_token": lt})
    path = root / "maps" / "expansion" / f"{location}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))
    return path
