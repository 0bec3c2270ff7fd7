"""Columnar index storage: records -> columns -> records is lossless; views, pickling, .npz round trip."""

from __future__ import annotations

import pickle
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest

from unim2ae.data.index_table import KeyframeTable, columns_from_records, load_columns, save_columns
from unim2ae.data.records import BoxRecord, CameraRecord, KeyframeRecord, SweepRecord


def _assert_same(a, b) -> None:
    """Field-by-field equality of two records (numpy arrays exactly, NaN == NaN, nested tuples)."""
    assert type(a) is type(b)
    for f in fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        elif isinstance(x, tuple):
            assert len(x) == len(y), f.name
            for u, v in zip(x, y):
                _assert_same(u, v)
        else:
            assert x == y, (f.name, x, y)


def _two_keyframes(real_index) -> list[KeyframeRecord]:
    """The real keyframe and a modified copy with one sweep and a box without class (ragged rows)."""
    k = real_index.keyframes[0]
    sweep = SweepRecord("sw", str(Path(real_index.dataroot) / "sweeps/x.pcd.bin"), 5, np.eye(4), 0.05)
    box = BoxRecord("b", "animal", None, -1, np.ones(3), np.ones(3), 0.5, np.array([np.nan, np.nan]), 0, 2)
    cam = replace(k.cameras[0], width=800, height=450)
    k2 = replace(k, token="second", scene_name="scene-x", sweeps=(sweep,), boxes=(box,), cameras=(cam,))
    return [k, k2]


def test_records_round_trip(real_index):
    records = _two_keyframes(real_index)
    table = KeyframeTable(columns_from_records(records, Path(real_index.dataroot)), real_index.dataroot)
    assert len(table) == 2
    for a, b in zip(records, table):
        _assert_same(a, b)
    _assert_same(table[-1], records[1])
    assert table[1].boxes[0].class_name is None and np.isnan(table[1].boxes[0].velocity).all()
    assert not table[0].cameras[0].lidar2cam.flags.writeable  # records stay read-only


def test_views_and_pickling(real_index, tmp_path):
    records = _two_keyframes(real_index)
    table = KeyframeTable(columns_from_records(records, Path(real_index.dataroot)), real_index.dataroot)
    view = table[1:]
    assert len(view) == 1 and view.tokens == ["second"] and view.cols is table.cols  # shares the columns
    assert table.where(np.array([True, False])).tokens == [records[0].token]
    clone = pickle.loads(pickle.dumps(view))  # what a spawned DataLoader worker receives
    _assert_same(clone[0], records[1])
    save_columns(tmp_path / "t.npz", table.cols, {"hello": 1})
    cols, meta = load_columns(tmp_path / "t.npz")
    assert meta == {"hello": 1}
    _assert_same(KeyframeTable(cols, real_index.dataroot)[1], records[1])


def test_empty_table(real_index):
    table = KeyframeTable(columns_from_records([], Path(real_index.dataroot)), real_index.dataroot)
    assert len(table) == 0 and list(table) == []


def test_index_select_is_a_view(real_index):
    view = real_index.select("mini_train")
    assert isinstance(view, KeyframeTable) and view.cols is real_index.keyframes.cols
    assert isinstance(view[0], KeyframeRecord) and isinstance(view[0].cameras[0], CameraRecord)
    assert real_index.by_token(view[0].token).token == view[0].token
    with pytest.raises(KeyError, match="no keyframe"):
        real_index.by_token("nope")
