"""``unim2ae make-demo-data``: same seed -> byte-identical dataroot; map layers rasterise around a pose."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from unim2ae.cli import main
from unim2ae.data.synthetic import load_map_layers, rasterize_layers, scene_location
from unim2ae.data.synthetic.maps import MAP_LAYERS
from unim2ae.geometry.transforms import rigid_matrix


def _hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and ".unim2ae_cache" not in p.parts
    }


def _argv(out: Path, samples: int, size: tuple[int, int], azimuth: int, seed: int | None = None) -> list[str]:
    """A quiet one-scene ``make-demo-data`` command line."""
    argv = ["make-demo-data", str(out), "--scenes", "1", "--samples-per-scene", str(samples)]
    if seed is not None:
        argv += ["--seed", str(seed)]
    return argv + ["--image-size", str(size[0]), str(size[1]), "--azimuth-steps", str(azimuth), "--quiet"]


def test_command_rebuild_is_byte_identical(synth_root, synth_cfg, tmp_path, capsys):
    out = tmp_path / "again"
    argv = _argv(out, 2, synth_cfg.camera.image_size, synth_cfg.lidar.azimuth_steps, seed=synth_cfg.seed)
    assert main(argv) == 0
    assert "1 scenes, 2 samples, 20 LiDAR sweeps, 12 images" in capsys.readouterr().out
    a, b = _hashes(synth_root), _hashes(out)
    assert len(a) > 40
    assert a == b


def test_another_seed_changes_the_data(synth_cfg, tmp_path):
    out = tmp_path / "other"
    argv = _argv(out, 1, synth_cfg.camera.image_size, 64, seed=7)
    assert main(argv) == 0
    lidar = sorted((out / "samples" / "LIDAR_TOP").iterdir())
    assert len(lidar) == 1 and len(list((out / "sweeps" / "LIDAR_TOP").iterdir())) == 9
    assert np.fromfile(lidar[0], dtype=np.float32).reshape(-1, 5)[:, 4].max() == 31


def test_map_layers_rasterise_around_the_ego(synth_root, synth_nusc):
    sample = synth_nusc.sample[0]
    sd = synth_nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    ep = synth_nusc.get("ego_pose", sd["ego_pose_token"])
    scene = synth_nusc.get("scene", sample["scene_token"])
    log = synth_nusc.get("log", scene["log_token"])
    assert scene_location(synth_root, scene["name"]) == log["location"]
    layers = load_map_layers(synth_root, log["location"])
    ego2global = rigid_matrix(ep["translation"], ep["rotation"])
    bev = rasterize_layers(layers, ego2global, (-50.0, 50.0), (-50.0, 50.0), 0.5)
    assert bev.shape == (len(MAP_LAYERS), 200, 200)
    named = dict(zip(MAP_LAYERS, bev))
    assert named["drivable_area"][100, 100]  # the ego stands on the road
    assert not named["walkway"][100, 100]
    assert named["drivable_area"].mean() > 0.05 and named["walkway"].any()
    assert named["road_divider"].any() and named["ped_crossing"].any()
    # the two only share boundary cells
    assert (named["drivable_area"] & named["walkway"]).sum() < 0.01 * named["walkway"].sum()
    # the raster follows the pose: 90 degrees of yaw turns x into y
    turned = ego2global @ rigid_matrix([0, 0, 0], [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    bev_t = rasterize_layers(layers, turned, (-50.0, 50.0), (-50.0, 50.0), 0.5, names=("drivable_area",))[0]
    assert (np.rot90(bev_t, k=1) == named["drivable_area"]).mean() > 0.97
    # the devkit semantic prior agrees at the ego position
    mask = synth_nusc.get("map", log["map_token"])["mask"]
    assert mask.is_on_mask(ep["translation"][0], ep["translation"][1])


def test_missing_map_and_scene_are_named(synth_root, tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        load_map_layers(synth_root, "nowhere")
    with pytest.raises(KeyError, match="scene.json"):
        scene_location(synth_root, "no-such-scene")


def test_existing_dataset_is_refused_unless_overwrite(tmp_path, capsys):
    out = tmp_path / "ds"
    argv = _argv(out, 1, (32, 18), 32)
    assert main(argv) == 0
    stale = out / "samples" / "LIDAR_TOP" / "stale.pcd.bin"
    stale.write_bytes(b"")
    assert main(argv) == 1
    assert "already there" in capsys.readouterr().out
    assert main([*argv, "--overwrite"]) == 0
    assert not stale.exists() and (out / "v1.0-mini" / "sample.json").is_file()


def test_bev_of_every_index_keyframe_in_the_lidar_frame(synth_root):
    from unim2ae.data.nuscenes import NuScenesIndex

    index = NuScenesIndex.build(synth_root, "v1.0-mini", use_cache=False)
    for k in index.keyframes:
        layers = load_map_layers(synth_root, scene_location(synth_root, k.scene_name))
        bev = rasterize_layers(layers, k.ego2global @ k.lidar2ego, (-10.0, 10.0), (-10.0, 10.0), 0.5)
        assert bev[MAP_LAYERS.index("drivable_area"), 20, 20]  # under the LiDAR


@pytest.mark.parametrize(
    "option, problem",
    [(["--scenes", "0"], "at least one scene"), (["--image-size", "8", "8"], "at least 16x16"),
     (["--azimuth-steps", "2"], "azimuth steps")],
)
def test_bad_options_are_named_and_nothing_is_written(tmp_path, capsys, option, problem):
    out = tmp_path / "ds"
    assert main(["make-demo-data", str(out), *option, "--quiet"]) == 2
    assert problem in capsys.readouterr().out
    assert not out.exists()
