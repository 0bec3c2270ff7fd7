"""``unim2ae check-data``: OK on the real frame, every problem of a broken copy named, non-zero exit."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from unim2ae.cli import main
from unim2ae.data.nuscenes import NuScenesIndex


def _run(root: Path, cache: Path, *extra: str) -> int:
    return main(["check-data", str(root), "--version", "v1.0-mini", "--cache-dir", str(cache), *extra])


def test_real_frame_is_ok(real_frame, real_expected, tmp_path, capsys):
    assert _run(real_frame, tmp_path) == 0
    out = capsys.readouterr().out
    assert "check-data: OK" in out and "PROBLEM" not in out
    assert f"{real_expected['lidar']['num_points']} key LiDAR points" in out
    fewest = min(c["points_in_image"] for c in real_expected["cameras"].values())
    assert f"fewest key LiDAR points inside one image: {fewest} (CAM_FRONT " in out


def test_every_problem_is_named(frame_copy, tmp_path, capsys):
    k = NuScenesIndex.build(frame_copy, "v1.0-mini", use_cache=False).keyframes[0]
    lidar = Path(k.lidar_path)
    data = lidar.read_bytes()
    lidar.unlink()
    lidar.write_bytes(data[:-3])  # truncated cloud
    gone = Path(k.cameras[0].path)
    gone.unlink()  # missing image
    corrupt = Path(k.cameras[3].path)
    jpeg = corrupt.read_bytes()
    corrupt.unlink()
    corrupt.write_bytes(jpeg[: len(jpeg) // 3])  # truncated JPEG
    # a camera calibration whose principal point is far outside the image
    table = frame_copy / "v1.0-mini" / "calibrated_sensor.json"
    rows = json.loads(table.read_text())
    sd = {r["token"]: r for r in json.loads((frame_copy / "v1.0-mini" / "sample_data.json").read_text())}
    bad_cs = sd[k.cameras[5].token]["calibrated_sensor_token"]
    for r in rows:
        if r["token"] == bad_cs:
            r["camera_intrinsic"][0][2] = 1e6
    table.write_text(json.dumps(rows))

    assert _run(frame_copy, tmp_path) == 1
    out = capsys.readouterr().out
    problems = [line for line in out.splitlines() if line.startswith("PROBLEM")]
    assert any(str(lidar) in p and "not a multiple of 20" in p for p in problems)
    assert any(str(gone) in p and "not found" in p for p in problems)
    assert any(str(corrupt) in p and "corrupt or truncated" in p for p in problems)
    # without a readable cloud the calibration cannot be tried; with one it is caught:
    assert "FAILED: 3 problem(s) in 1 of 1 keyframes" in out
    lidar.unlink()
    lidar.write_bytes(data)
    assert _run(frame_copy, tmp_path) == 1
    out = capsys.readouterr().out
    assert any(k.cameras[5].path in line and "CAM_BACK_RIGHT calibration projects none" in line
               for line in out.splitlines())
    assert "FAILED: 3 problem(s)" in out


def test_missing_version_folder(real_frame, tmp_path, capsys):
    assert main(["check-data", str(real_frame), "--version", "v9.9-none", "--cache-dir", str(tmp_path)]) == 1
    assert str(Path(real_frame).resolve() / "v9.9-none") in capsys.readouterr().out


def test_sweeps_are_checked(frame_with_sweep, tmp_path, capsys):
    root, _, _ = frame_with_sweep
    assert _run(root, tmp_path) == 0
    assert "1 sweeps" in capsys.readouterr().out
    sweep = next((root / "sweeps" / "LIDAR_TOP").iterdir())
    sweep.write_bytes(sweep.read_bytes()[:-1])
    assert _run(root, tmp_path) == 1
    out = capsys.readouterr().out
    assert f"{sweep}: LiDAR file size" in out and "FAILED: 1 problem(s)" in out


def test_non_finite_points_and_wrong_image_size_are_named(frame_copy, tmp_path, capsys):
    k = NuScenesIndex.build(frame_copy, "v1.0-mini", use_cache=False).keyframes[0]
    lidar = Path(k.lidar_path)
    pts = np.fromfile(lidar, dtype=np.float32).reshape(-1, 5).copy()
    pts[7, 2] = np.inf
    lidar.unlink()
    pts.tofile(lidar)
    table = frame_copy / "v1.0-mini" / "sample_data.json"
    rows = json.loads(table.read_text())
    for r in rows:
        if r["token"] == k.cameras[2].token:
            r["width"], r["height"] = 800, 450
    table.write_text(json.dumps(rows))

    assert _run(frame_copy, tmp_path) == 1
    problems = [line for line in capsys.readouterr().out.splitlines() if line.startswith("PROBLEM")]
    assert len(problems) == 2, problems
    assert any(f"{lidar}: 1 of {len(pts)} points have NaN or inf values (first at row 7)" in p for p in problems)
    assert any(f"{k.cameras[2].path}: image is 1600x900 but the tables say 800x450" in p for p in problems)


def test_bad_box_names_the_annotation_table(frame_copy, tmp_path, capsys):
    table = frame_copy / "v1.0-mini" / "sample_annotation.json"
    rows = json.loads(table.read_text())
    rows[4]["size"] = [0.0, 4.0, 1.5]
    table.write_text(json.dumps(rows))
    assert _run(frame_copy, tmp_path) == 1
    out = capsys.readouterr().out
    # the table row is blamed, before (and instead of) any sensor file
    problem = f"PROBLEM {table.resolve()}: sample_annotation {rows[4]['token']} field 'size': [0.0, 4.0, 1.5] "
    assert any(line.startswith(problem) and "non-positive size" in line for line in out.splitlines()), out
    assert "FAILED: 1 problem(s) in 1 table file(s)" in out and "key LiDAR points" not in out
