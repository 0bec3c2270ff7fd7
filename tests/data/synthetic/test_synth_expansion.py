"""The synthetic map expansion: nuScenes location names, disjoint scenes in one city map, the devkit
schema read by NuScenesMap, the layers read back, deterministic bytes."""

from __future__ import annotations

import json

import numpy as np
from shapely.geometry import Polygon

from unim2ae.data.synthetic import SyntheticConfig
from unim2ae.data.synthetic.expansion import expansion_json
from unim2ae.data.synthetic.maps import MAP_LAYERS, build_map, load_map_layers, scene_layers
from unim2ae.data.synthetic.placement import LOCATIONS, location_of_scene, scene_layout


def _scene_map(cfg: SyntheticConfig, index: int):
    """The first steps of ``build_world``: the same layout and map."""
    rng = np.random.default_rng([cfg.seed, index, 11])
    layout, bounds = scene_layout(cfg, index, rng)
    return build_map(layout, rng), bounds


def test_scenes_take_the_four_city_maps_and_never_overlap():
    cfg = SyntheticConfig(samples_per_scene=40)  # a long timeline: the largest worlds of these tests
    assert [location_of_scene(i) for i in range(6)] == [*LOCATIONS, LOCATIONS[0], LOCATIONS[1]]
    boxes = {i: _scene_map(cfg, i)[1] for i in range(9)}
    for i in boxes:
        for j in boxes:
            if i < j and location_of_scene(i) == location_of_scene(j):
                a, b = boxes[i], boxes[j]
                assert a[2] < b[0] or b[2] < a[0] or a[3] < b[1] or b[3] < a[1], (i, j)
    assert all(b[0] > 0 and b[1] > 0 for b in boxes.values())


def test_two_scenes_of_one_location_load_in_nuscenesmap(tmp_path):
    from nuscenes.map_expansion.map_api import NuScenesMap

    cfg = SyntheticConfig(seed=2, samples_per_scene=1)
    (m0, b0), (m4, b4) = _scene_map(cfg, 0), _scene_map(cfg, 4)
    doc = expansion_json(LOCATIONS[0], [(0, m0), (4, m4)], (b4[2] + 40, max(b0[3], b4[3]) + 40), cfg.seed)
    again = expansion_json(LOCATIONS[0], [(0, m0), (4, m4)], (b4[2] + 40, max(b0[3], b4[3]) + 40), cfg.seed)
    assert json.dumps(doc) == json.dumps(again)
    path = tmp_path / "maps" / "expansion" / f"{LOCATIONS[0]}.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(doc))
    nmap = NuScenesMap(str(tmp_path), LOCATIONS[0])
    assert len(nmap.drivable_area) == 2 and nmap.version == "1.3"
    for name in ("ped_crossing", "walkway", "stop_line", "carpark_area"):
        assert len(getattr(nmap, name)) >= len(m0.polygons[name]) + len(m4.polygons[name])
    assert all(nmap.get("ped_crossing", t) for s in nmap.stop_line for t in s["ped_crossing_tokens"])
    tokens = [r["token"] for layer in ("node", "line", "polygon") for r in doc[layer]]
    assert len(tokens) == len(set(tokens))
    # the layers read back are the world's polygons, to the millimetre
    back, own = load_map_layers(tmp_path, LOCATIONS[0]), scene_layers(m0)
    for name in MAP_LAYERS:
        assert len(back[name]) >= len(own[name]) + len(scene_layers(m4)[name]), name
    stored = Polygon(back["drivable_area"][0][0], back["drivable_area"][0][1:])
    world = Polygon(own["drivable_area"][0][0], own["drivable_area"][0][1:])
    assert stored.symmetric_difference(world).area < 1e-3 * world.area
    # every stored polygon is valid (the devkit silently skips invalid ones)
    xy = {n["token"]: (n["x"], n["y"]) for n in doc["node"]}
    for p in doc["polygon"]:
        rings = [[xy[t] for t in p["exterior_node_tokens"]]] + [[xy[t] for t in h["node_tokens"]] for h in p["holes"]]
        assert Polygon(rings[0], rings[1:]).is_valid


def test_written_dataroot_has_one_map_per_location(synth_root, synth_nusc):
    from nuscenes.map_expansion.map_api import NuScenesMap

    log = synth_nusc.log[0]
    assert log["location"] == LOCATIONS[0]
    assert (synth_root / "maps" / "expansion" / f"{LOCATIONS[0]}.json").is_file()
    assert [m["log_tokens"] for m in synth_nusc.map] == [[log["token"]]]
    nmap = NuScenesMap(str(synth_root), LOCATIONS[0])
    # every key-frame ego position is on the drivable area
    for sample in synth_nusc.sample:
        sd = synth_nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        x, y, _ = synth_nusc.get("ego_pose", sd["ego_pose_token"])["translation"]
        assert nmap.layers_on_point(x, y, ["drivable_area"])["drivable_area"]
