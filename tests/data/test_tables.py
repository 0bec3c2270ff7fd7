"""Table validation: every problem at once, each blamed on its table row; check-data stops before the
sensor files; the index never reaches the devkit with unsound tables; subset dataroots index."""

from __future__ import annotations

import copy
import logging
from pathlib import Path

import pytest
from table_worlds import VERSION, read_world_tables, world_with_tables

from unim2ae.cli import main
from unim2ae.data.errors import DataError, TableError
from unim2ae.data.nuscenes import CAMERAS, LIDAR, NuScenesIndex
from unim2ae.data.sample_list import read_sample_list
from unim2ae.data.tables import check_tables, validate_tables


def _validate(root: Path):
    _, report = check_tables(root / VERSION, root, required_channels=(LIDAR, *CAMERAS), camera_channels=CAMERAS)
    return list(report.problems), report


def _check(root: Path, cache: Path, *extra: str) -> int:
    return main(["check-data", str(root), "--version", VERSION, "--cache-dir", str(cache), *extra])


def _lidar_rows(tables):
    lidar_cs = {c["token"] for c in tables["calibrated_sensor"]
                if next(s for s in tables["sensor"] if s["token"] == c["sensor_token"])["channel"] == LIDAR}
    return [r for r in tables["sample_data"] if r["calibrated_sensor_token"] in lidar_cs]


def test_the_synthetic_world_is_sound(tiny_world):
    problems, report = _validate(tiny_world)
    assert problems == [] and report.dangling == {}


def test_every_table_problem_at_once_each_on_its_row(tiny_world, tmp_path, capsys):
    t = read_world_tables(tiny_world)
    pose = t["ego_pose"][3]
    pose["rotation"] = [float("nan"), 0.0, 0.0, 1.0]  # a NaN ego pose: one problem, not one per sensor file
    del t["sample_data"][5]["filename"]
    t["sample_data"][6]["calibrated_sensor_token"] = "f" * 32  # dangling reference
    t["calibrated_sensor"][1]["rotation"] = [0.0, 0.0, 0.0, 0.0]  # zero quaternion
    t["sample_annotation"][2]["size"] = [1.0, float("nan"), 2.0]
    t["sample"][0]["timestamp"] = "yesterday"
    t["sample_data"][7]["width"] = None
    t["instance"].append(copy.deepcopy(t["instance"][0]))  # duplicate token
    t["visibility"] = {"rows": t["visibility"]}  # an object instead of a list
    root = world_with_tables(tiny_world, tmp_path / "root", t, raw={"attribute": b'[{"token": "a",'})

    assert _check(root, tmp_path / "cache") == 1
    out = capsys.readouterr().out
    lines = [x for x in out.splitlines() if x.startswith("PROBLEM ")]
    tables = root.resolve() / VERSION
    expected = [
        (tables / "ego_pose.json", f"ego_pose {pose['token']} field 'rotation': [nan, 0.0, 0.0, 1.0] has NaN"),
        (tables / "sample_data.json", f"sample_data {t['sample_data'][5]['token']} field 'filename': required field"),
        (tables / "sample_data.json", f"{t['sample_data'][6]['token']} field 'calibrated_sensor_token': {'f' * 32} "
                                      "is not in calibrated_sensor.json"),
        (tables / "calibrated_sensor.json", f"{t['calibrated_sensor'][1]['token']} field 'rotation': "
                                            "[0.0, 0.0, 0.0, 0.0] has norm 0"),
        (tables / "sample_annotation.json", f"{t['sample_annotation'][2]['token']} field 'size'"),
        (tables / "sample.json", f"sample {t['sample'][0]['token']} field 'timestamp': 'yesterday' is not an integer"),
        (tables / "sample_data.json", f"{t['sample_data'][7]['token']} field 'width': None is not a non-negative"),
        (tables / "instance.json", f"instance {t['instance'][0]['token']} field 'token': token is not unique"),
        (tables / "visibility.json", "visibility: the table is a JSON dict, not a list of rows"),
        (tables / "attribute.json", "attribute: invalid JSON at line 1 column"),
    ]
    for path, text in expected:
        assert any(x.startswith(f"PROBLEM {path}: ") and text in x for x in lines), (text, lines)
    assert len(lines) == len(expected), lines  # nothing blamed on the consequences
    assert "FAILED: 10 problem(s) in 8 table file(s)" in out
    assert "key LiDAR points" not in out  # the sensor files were not examined

    # the index refuses the same tables with one DataError listing them all (the devkit never sees them)
    with pytest.raises(TableError) as e:
        NuScenesIndex.from_devkit(root, VERSION)
    assert isinstance(e.value, DataError) and len(e.value.problems) == 10
    assert "10 problem(s) in the tables" in str(e.value)


def test_unreadable_table_file_is_a_problem(tiny_world, tmp_path, monkeypatch):
    root = world_with_tables(tiny_world, tmp_path / "root", read_world_tables(tiny_world))
    locked = root / VERSION / "scene.json"
    real = Path.read_bytes

    def read_bytes(self):
        if self == locked:
            raise PermissionError(13, "Permission denied", str(self))
        return real(self)

    monkeypatch.setattr(Path, "read_bytes", read_bytes)  # tests run as root, where chmod does not bite
    problems, _ = _validate(root)
    assert [str(p) for p in problems] == [f"{locked}: scene: cannot read the table file: Permission denied"]
    with pytest.raises(TableError, match="scene: cannot read the table file"):
        NuScenesIndex.from_devkit(root, VERSION)


def test_devkit_failures_are_caught_first(tiny_world, tmp_path):
    """What would be a bare KeyError / AssertionError / IndexError inside nuscenes-devkit."""
    cases = {
        "instance category": lambda t: t["instance"][0].update(category_token="nope"),
        "map without the log": lambda t: t["map"][0].update(log_tokens=[]),
        "empty map table": lambda t: t.update(map=[]),
        "map file missing": lambda t: t["map"][0].update(filename="maps/gone.png"),
        "NaN box centre": lambda t: t["sample_annotation"][0].update(translation=[0.0, float("nan"), 1.0]),
        "sample of an annotation": lambda t: t["sample_annotation"][1].update(sample_token="nope"),
        "no key-frame camera": lambda t: t["sample_data"].remove(
            next(r for r in t["sample_data"] if r["is_key_frame"] and r not in _lidar_rows(t))),
    }
    base = read_world_tables(tiny_world)
    for i, (name, mutate) in enumerate(cases.items()):
        t = copy.deepcopy(base)
        mutate(t)
        root = world_with_tables(tiny_world, tmp_path / f"r{i}", t)
        with pytest.raises(TableError) as e:
            NuScenesIndex.from_devkit(root, VERSION)
        assert len(e.value.problems) == 1, (name, e.value.problems)


def test_sweep_chains_of_a_subset_dataroot_end_at_a_dangling_prev(tiny_world, tmp_path, caplog, capsys):
    t = read_world_tables(tiny_world)
    full = NuScenesIndex.from_devkit(tiny_world, VERSION)
    sweeps = [len(k.sweeps) for k in full.keyframes]
    assert sweeps == [1, 3]
    # drop the oldest sweep rows of the chain (what a subset of a larger release looks like)
    lidar = sorted(_lidar_rows(t), key=lambda r: r["timestamp"])
    dropped = {lidar[0]["token"]}  # the one sweep before the first keyframe
    t["sample_data"] = [r for r in t["sample_data"] if r["token"] not in dropped]
    root = world_with_tables(tiny_world, tmp_path / "subset", t)
    with caplog.at_level(logging.WARNING, logger="unim2ae.data"):
        index = NuScenesIndex.build(root, VERSION, cache_dir=tmp_path / "cache")
    assert [len(k.sweeps) for k in index.keyframes] == [0, 2]  # both chains end at the dangling prev
    notes = [r for r in caplog.records if "'prev' link" in r.getMessage()]
    assert len(notes) == 1 and "1 sample_data row(s)" in notes[0].getMessage()  # counted, logged once
    assert index.notes == (notes[0].getMessage().split(": ", 1)[1],)
    # check-data says so once and is otherwise fine with it (its sensor files are there)
    assert _check(root, tmp_path / "cache") == 0
    out = capsys.readouterr().out
    assert out.count("note: 1 sample_data row(s) have a 'prev' link") == 1 and "check-data: OK" in out


def test_sweep_time_lags_are_checked(tiny_world, tmp_path, capsys):
    t = read_world_tables(tiny_world)
    lidar = sorted(_lidar_rows(t), key=lambda r: r["timestamp"])
    # a sweep stamped after the row that names it as prev: negative lag, blamed on that row's timestamp
    bad = copy.deepcopy(t)
    row = next(r for r in bad["sample_data"] if r["token"] == lidar[1]["token"])
    row["timestamp"] = lidar[0]["timestamp"] - 1
    problems, _ = _validate(world_with_tables(tiny_world, tmp_path / "neg", bad))
    assert [(p.token, p.field) for p in problems] == [(lidar[1]["token"], "timestamp")]
    assert "earlier than its prev row" in problems[0].message
    # an old sweep (3 s before its key frame): the index names the sweep row's timestamp
    old = copy.deepcopy(t)
    for r in old["sample_data"]:
        if r["token"] == lidar[0]["token"]:
            r["timestamp"] -= 3_000_000
    root = world_with_tables(tiny_world, tmp_path / "old", old)
    assert _validate(root)[0] == []
    with pytest.raises(TableError, match="time lag 3.25 s to the key frame is outside 0..2 s") as e:
        NuScenesIndex.from_devkit(root, VERSION)
    assert e.value.problems[0].token == lidar[0]["token"] and e.value.problems[0].field == "timestamp"
    assert _check(root, tmp_path / "cache") == 1
    assert f"sample_data {lidar[0]['token']} field 'timestamp'" in capsys.readouterr().out


def test_skip_bad_samples(tiny_world, tmp_path, caplog, capsys):
    index = NuScenesIndex.build(tiny_world, VERSION, cache_dir=tmp_path / "cache")
    tokens = index.keyframes.tokens
    listing = tmp_path / "bad.txt"
    listing.write_text(f"# written by hand\n{tokens[1]}  # its LiDAR file is broken\n\nnot-a-sample\n")
    assert read_sample_list(listing) == (tokens[1], "not-a-sample")
    with caplog.at_level(logging.WARNING, logger="unim2ae.data"):
        kept = index.select(skip=read_sample_list(listing))
    assert kept.tokens == [tokens[0]]
    (msg,) = [r.getMessage() for r in caplog.records]
    assert "skipping 1 of 2 keyframes" in msg and "1 listed token(s) are not among them" in msg
    (tmp_path / "empty.txt").write_text("# none\n")
    with pytest.raises(DataError, match="holds no token"):
        read_sample_list(tmp_path / "empty.txt")
    with pytest.raises(DataError, match="cannot read the sample list"):
        read_sample_list(tmp_path / "missing.txt")

    # check-data writes the list --skip-bad-samples reads
    t = read_world_tables(tiny_world)
    root = world_with_tables(tiny_world, tmp_path / "broken", t)
    (root / "samples").unlink()
    (root / "samples").symlink_to(tmp_path / "nowhere")
    out_list = tmp_path / "found.txt"
    assert _check(root, tmp_path / "cache", "--bad-samples-out", str(out_list)) == 1
    assert sorted(read_sample_list(out_list)) == sorted(tokens)
    assert "wrote 2 bad sample token(s)" in capsys.readouterr().out


def test_table_problem_positions_are_stable(tiny_world):
    """Row ids: the token, or #index for a row whose token is unusable."""
    t = read_world_tables(tiny_world)
    t["category"][2]["token"] = 17
    report = validate_tables(t, tiny_world / VERSION)
    assert [(p.table, p.token, p.field) for p in report.problems] == [("category", "#2", "token")]


def test_a_token_field_holding_a_list_is_its_own_problem(tiny_world, tmp_path):
    """Found by the fuzz test: a list in ``calibrated_sensor.sensor_token`` broke a cross-row lookup (TypeError)."""
    t = read_world_tables(tiny_world)
    row = t["calibrated_sensor"][0]
    row["sensor_token"] = []
    t["sample_data"][0]["calibrated_sensor_token"] = ["not", "a", "token"]
    problems, _ = _validate(world_with_tables(tiny_world, tmp_path / "root", t))
    fields = {(p.table, p.field) for p in problems}
    assert ("calibrated_sensor", "sensor_token") in fields and ("sample_data", "calibrated_sensor_token") in fields
