"""The nuScenes index against the real frame (expected.json), its cache and its sweep chain."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from unim2ae.data.dataset import count_in_image
from unim2ae.data.errors import DataError, TableError
from unim2ae.data.loading import load_points
from unim2ae.data.nuscenes import CAMERAS, CLASSES, IGNORE_LABEL, NuScenesIndex, default_cache_dir
from unim2ae.data.transforms import transform_xyz


def test_index_loads_real_frame(real_index, real_expected):
    assert len(real_index) == 1
    k = real_index.keyframes[0]
    assert k.token == real_expected["sample_token"]
    assert k.scene_name == real_expected["scene_name"]
    assert k.lidar_token == real_expected["lidar"]["sample_data_token"]
    assert k.lidar_path.endswith(real_expected["lidar"]["filename"])
    assert tuple(c.name for c in k.cameras) == CAMERAS
    assert k.sweeps == ()  # the fixture has no sweeps
    for cam in k.cameras:
        exp = real_expected["cameras"][cam.name]
        assert cam.path.endswith(exp["filename"])
        assert (cam.width, cam.height) == (exp["width"], exp["height"])
        assert cam.timestamp_us == exp["timestamp_us"]


def test_official_splits(real_index, real_expected):
    k = real_index.keyframes[0]
    assert [x.token for x in real_index.select(real_expected["eval_split"])] == [k.token]
    assert len(real_index.select("mini_val")) == 0
    assert len(real_index.select("val")) == 0
    assert [x.token for x in real_index.select(scenes=[k.scene_name])] == [k.token]
    assert len(real_index.select("mini_train", scenes=["scene-0553"])) == 0
    assert len(real_index.select()) == len(real_index)
    with pytest.raises(KeyError, match="unknown split"):
        real_index.select("trainval")


def test_point_count(real_index, real_expected):
    pts = load_points(real_index.keyframes[0].lidar_path)
    assert pts.shape == (real_expected["lidar"]["num_points"], real_expected["lidar"]["num_features"])
    assert pts.dtype == np.float32


def test_calibration_matches_expected(real_index, real_expected):
    k = real_index.keyframes[0]
    np.testing.assert_allclose(k.lidar2ego, real_expected["lidar2ego"], atol=1e-5)
    np.testing.assert_allclose(k.ego2global, real_expected["ego2global"], atol=1e-4)  # float32 of ~1e3 m
    for cam in k.cameras:
        exp = real_expected["cameras"][cam.name]
        np.testing.assert_allclose(cam.lidar2cam, exp["lidar2cam"], atol=1e-5, err_msg=cam.name)
        np.testing.assert_allclose(cam.intrinsics, exp["cam2img"], atol=1e-5, err_msg=cam.name)


def test_points_in_image_per_camera(real_index, real_expected):
    k = real_index.keyframes[0]
    xyz = load_points(k.lidar_path)[:, :3]
    for cam in k.cameras:
        exp = real_expected["cameras"][cam.name]["points_in_image"]
        assert count_in_image(xyz, cam.lidar2img, cam.width, cam.height) == exp, cam.name


def test_boxes_match_expected(real_index, real_expected):
    boxes = real_index.keyframes[0].boxes
    assert len(boxes) == real_expected["num_boxes"]
    assert sum(b.label >= 0 for b in boxes) == real_expected["num_boxes_detection_classes"]
    for b, e in zip(boxes, real_expected["boxes"]):
        assert b.token == e["sample_annotation_token"]
        assert b.label == e["label"] and b.class_name == e["class_name"], b.token
        assert b.category_name == e["category_name"]
        assert (b.label == IGNORE_LABEL) == (b.class_name is None)
        if b.class_name is not None:
            assert CLASSES[b.label] == b.class_name
        np.testing.assert_allclose(b.center, e["center_lidar"], atol=1e-6)
        np.testing.assert_allclose(b.size_lwh, e["size_lwh"], atol=1e-9)
        assert abs(np.angle(np.exp(1j * (b.yaw - e["yaw_lidar"])))) < 1e-6
        assert (b.num_lidar_pts, b.num_radar_pts) == (e["num_lidar_pts"], e["num_radar_pts"])
        # No neighbouring keyframes in the fixture: the devkit cannot compute a velocity (NaN), the
        # dataset turns it into 0 as mmdet3d does. expected.json's values came from the full scene.
        assert np.isnan(b.velocity).all()


def test_cache_hit_roundtrip_and_invalidation(frame_copy, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    built = NuScenesIndex.build(frame_copy, "v1.0-mini", cache_dir=cache)
    assert len(list(cache.glob("index-*.npz"))) == 1

    calls = []
    real_from_devkit = NuScenesIndex.from_devkit.__func__

    def counting(cls, *a, **kw):
        calls.append(a)
        return real_from_devkit(cls, *a, **kw)

    monkeypatch.setattr(NuScenesIndex, "from_devkit", classmethod(counting))
    cached = NuScenesIndex.build(frame_copy, "v1.0-mini", cache_dir=cache)
    assert calls == []  # served from the cache
    a, b = built.keyframes[0], cached.keyframes[0]
    assert (a.token, a.lidar_path, len(a.boxes)) == (b.token, b.lidar_path, len(b.boxes))
    for ca, cb in zip(a.cameras, b.cameras):
        np.testing.assert_array_equal(ca.lidar2cam, cb.lidar2cam)
        assert ca.path == cb.path
    for ba, bb in zip(a.boxes, b.boxes):
        np.testing.assert_array_equal(ba.center, bb.center)
        assert ba.yaw == bb.yaw and ba.label == bb.label
        np.testing.assert_array_equal(np.isnan(ba.velocity), np.isnan(bb.velocity))

    # the key is the tables' content: a new mtime alone is still a hit ...
    table = frame_copy / "v1.0-mini" / "sample.json"
    st = table.stat()
    os.utime(table, ns=(st.st_atime_ns, st.st_mtime_ns + 5_000_000_000))
    NuScenesIndex.build(frame_copy, "v1.0-mini", cache_dir=cache)
    assert calls == []
    # ... and a same-size edit that keeps the mtime (cp -p, rsync -a) is a rebuild
    st = table.stat()
    text = table.read_text()
    scene = json.loads(text)[0]["scene_token"]
    edited = text.replace(scene, scene[::-1])
    assert len(edited) == len(text) and edited != text
    table.write_text(edited)
    os.utime(table, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert table.stat().st_size == st.st_size and table.stat().st_mtime_ns == st.st_mtime_ns
    with pytest.raises(DataError, match=f"scene_token.*{scene[::-1]} is not in scene.json"):
        NuScenesIndex.build(frame_copy, "v1.0-mini", cache_dir=cache)
    assert len(calls) == 1
    table.write_text(text)
    # a different max_sweeps is a different cache entry
    NuScenesIndex.build(frame_copy, "v1.0-mini", max_sweeps=3, cache_dir=cache)
    assert len(calls) == 2 and len(list(cache.glob("index-*.npz"))) == 2
    # the same tables under another dataroot reuse the entry (the key is the content, not the path)
    moved = frame_copy.rename(tmp_path / "moved")
    again = NuScenesIndex.build(moved, "v1.0-mini", cache_dir=cache)
    assert len(calls) == 2 and again.dataroot == str(moved.resolve())
    assert again.keyframes[0].lidar_path.startswith(str(moved.resolve()))


def test_corrupt_cache_is_rebuilt(frame_copy, tmp_path):
    cache = tmp_path / "cache"
    NuScenesIndex.build(frame_copy, "v1.0-mini", cache_dir=cache)
    (f,) = cache.glob("index-*.npz")
    f.write_text("{not json")
    assert len(NuScenesIndex.build(frame_copy, "v1.0-mini", cache_dir=cache)) == 1


def test_default_cache_dir_is_the_user_cache(frame_copy, tmp_path, monkeypatch):
    monkeypatch.delenv("UNIM2AE_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_dir() == tmp_path / "xdg" / "unim2ae"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_cache_dir() == tmp_path / "home" / ".cache" / "unim2ae"
    monkeypatch.setenv("UNIM2AE_CACHE_DIR", str(tmp_path / "env"))
    assert default_cache_dir() == tmp_path / "env"
    # never written into the (writable) dataroot by default
    before = {p for p in frame_copy.rglob("*")}
    NuScenesIndex.build(frame_copy, "v1.0-mini")
    assert {p for p in frame_copy.rglob("*")} == before
    assert len(list((tmp_path / "env").glob("index-*.npz"))) == 1


def test_missing_version_folder_names_the_path(real_frame, tmp_path):
    with pytest.raises(DataError) as e:
        NuScenesIndex.build(real_frame, "v1.0-trainval", cache_dir=tmp_path)
    assert str(Path(real_frame).resolve() / "v1.0-trainval") in str(e.value)
    with pytest.raises(DataError, match="dataroot does not exist"):
        NuScenesIndex.build(tmp_path / "nowhere", "v1.0-mini", cache_dir=tmp_path)


def test_unloadable_tables_are_a_data_error(frame_copy, tmp_path):
    table = frame_copy / "v1.0-mini" / "sample.json"
    table.unlink()
    with pytest.raises(TableError, match="1 problem.*: sample: table file not found") as e:
        NuScenesIndex.build(frame_copy, "v1.0-mini", cache_dir=tmp_path)
    assert e.value.path == str(table.resolve())


def test_keyframe_without_a_camera_names_the_table(frame_copy, tmp_path, real_expected):
    table = frame_copy / "v1.0-mini" / "sample_data.json"
    gone = real_expected["cameras"]["CAM_BACK"]["filename"]
    table.write_text(json.dumps([r for r in json.loads(table.read_text()) if r["filename"] != gone]))
    with pytest.raises(TableError, match="has no key-frame CAM_BACK row") as e:
        NuScenesIndex.build(frame_copy, "v1.0-mini", cache_dir=tmp_path)
    assert str(e.value).startswith(f"{table.resolve()}: ")


def test_test_set_look_alike_without_annotations(frame_copy, tmp_path, paper_grid):
    """Any version folder works; a test-set layout (no annotations) gives keyframes without boxes."""
    from unim2ae.data.config import DataConfig
    from unim2ae.data.dataset import PretrainDataset

    tables = frame_copy / "v1.0-test"
    (frame_copy / "v1.0-mini").rename(tables)
    for name in ("sample_annotation", "instance"):
        (tables / f"{name}.json").write_text("[]")
    index = NuScenesIndex.build(frame_copy, "v1.0-test", cache_dir=tmp_path)
    assert index.version == "v1.0-test" and len(index) == 1
    k = index.keyframes[0]
    assert k.boxes == () and len(k.cameras) == len(CAMERAS)
    assert "test" in index.splits
    s = PretrainDataset(index, DataConfig.tiny(), paper_grid, train=True, seed=0)[0]
    assert s.boxes.shape == (0, 9) and s.labels.shape == (0,) and len(s.points) > 1000


def test_sweep_chain_maps_sweep_onto_key(frame_with_sweep, tmp_path):
    root, expected, lag = frame_with_sweep
    k = NuScenesIndex.build(root, "v1.0-mini", cache_dir=tmp_path).keyframes[0]
    assert len(k.sweeps) == 1
    (s,) = k.sweeps
    assert s.time_lag == pytest.approx(lag, abs=1e-9)
    np.testing.assert_allclose(s.sweep2lidar, expected, atol=1e-6)
    key = load_points(k.lidar_path)
    back = transform_xyz(load_points(s.path), s.sweep2lidar)
    np.testing.assert_allclose(back[:, :3], key[:, :3], atol=2e-4)  # float32 storage of ~100 m
    # max_sweeps=0 keeps none
    assert NuScenesIndex.build(root, "v1.0-mini", max_sweeps=0, cache_dir=tmp_path).keyframes[0].sweeps == ()


def test_sweep_ego_motion_matters(frame_with_sweep, tmp_path):
    """Without the ego motion (sweep2lidar = identity) the sweep would not land on the key points."""
    root, _, _ = frame_with_sweep
    k = NuScenesIndex.build(root, "v1.0-mini", cache_dir=tmp_path).keyframes[0]
    sweep = load_points(k.sweeps[0].path)
    key = load_points(k.lidar_path)
    assert np.abs(sweep[:, :3] - key[:, :3]).max() > 0.5


def test_cache_file_is_pickle_free(frame_copy, tmp_path):
    NuScenesIndex.build(frame_copy, "v1.0-mini", cache_dir=tmp_path)
    (f,) = tmp_path.glob("index-*.npz")
    with np.load(f, allow_pickle=False) as z:  # would raise on any pickled object
        meta = json.loads(z["meta_json"].tobytes())
        assert meta["version"] == "v1.0-mini" and len(z["kf_token"]) == 1
        assert not Path(z["kf_lidar_path"][0].decode()).is_absolute()  # relative to the dataroot
        assert all(z[k].dtype != object for k in z.files)

def test_velocity_is_rotated_into_the_lidar_frame(real_frame, real_expected, monkeypatch):
    """Feed the devkit the global velocities behind expected.json's LiDAR-frame values (which came
    from the full scene); the index must rotate them back (global -> ego -> LiDAR, no translation)."""
    from nuscenes.nuscenes import NuScenes

    e2g = np.asarray(real_expected["ego2global"])[:3, :3]
    l2e = np.asarray(real_expected["lidar2ego"])[:3, :3]
    # the converters take the global (vx, vy, 0) to the LiDAR frame: v_lidar = (R_e2g R_l2e)^T (vx, vy, 0)
    global2lidar_xy = (e2g @ l2e).T[:2, :2]
    v_global = {}
    for b in real_expected["boxes"]:
        v = b["velocity_lidar"]
        v3 = np.full(3, np.nan) if v[0] is None else np.append(np.linalg.solve(global2lidar_xy, v), 0.0)
        v_global[b["sample_annotation_token"]] = v3
    monkeypatch.setattr(NuScenes, "box_velocity", lambda self, token, max_time_diff=1.5: v_global[token])
    boxes = NuScenesIndex.from_devkit(real_frame, "v1.0-mini").keyframes[0].boxes
    for b, e in zip(boxes, real_expected["boxes"]):
        if e["velocity_lidar"][0] is None:
            assert np.isnan(b.velocity).all()
        else:
            # the tables' float64 poses vs the float32 matrices of expected.json
            np.testing.assert_allclose(b.velocity, e["velocity_lidar"], atol=1e-5, err_msg=b.token)


def test_ci_turns_a_missing_real_frame_into_a_failure(tmp_path):
    """``.ci/run`` sets UNIM2AE_REQUIRE_REAL_FRAME=1; with it a real-frame test fails instead of skipping."""
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[2]
    assert "export UNIM2AE_REQUIRE_REAL_FRAME=1" in (repo / ".ci" / "run").read_text()
    env = {**os.environ, "UNIM2AE_REAL_FRAME": str(tmp_path / "absent"), "UNIM2AE_REQUIRE_REAL_FRAME": "1"}
    test = f"{Path(__file__).relative_to(repo)}::test_point_count"
    cmd = [sys.executable, "-m", "pytest", test, "-q", "-p", "no:cacheprovider"]
    proc = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "real nuScenes frame not found" in proc.stdout, proc.stdout[-2000:]
