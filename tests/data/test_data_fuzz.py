"""Property-based tests of the data boundary: whatever the bytes or the table JSON, the result is a
valid cloud / image / index, or the project's own DataError naming the source, never another exception."""

from __future__ import annotations

import copy
import io
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from table_worlds import VERSION, read_world_tables, world_with_tables

from unim2ae.data.errors import DataError, TableError
from unim2ae.data.loading import decode, load_points, open_image
from unim2ae.data.nuscenes import CAMERAS, LIDAR, NuScenesIndex
from unim2ae.data.plausibility import INTENSITY_RANGE, MAX_ABS_COORD_M
from unim2ae.data.table_schema import REFS, SCHEMA
from unim2ae.data.tables import check_tables

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _plausible(pts: np.ndarray) -> bool:
    """Brute-force oracle of the documented ranges (docs/data.md)."""
    lo, hi = INTENSITY_RANGE
    return all(
        all(math.isfinite(float(v)) for v in row)
        and all(abs(float(v)) <= MAX_ABS_COORD_M for v in row[:3])
        and lo <= float(row[3]) <= hi
        for row in pts
    )


# ---- point files ---------------------------------------------------------------------------------
@FAST
@given(data=st.binary(max_size=300))
def test_any_bytes_as_a_point_file(tmp_path, data):
    f = tmp_path / "any.pcd.bin"
    f.write_bytes(data)
    try:
        pts = load_points(f)
    except DataError as e:
        assert e.path == str(f)
        return
    assert pts.dtype == np.float32 and pts.shape == (len(data) // 20, 5) and _plausible(pts)


@FAST
@given(pts=arrays(np.float32, st.tuples(st.integers(1, 6), st.just(5)),
                  elements=st.floats(width=32, allow_nan=True, allow_infinity=True)))
def test_point_values_outside_the_documented_ranges_are_refused(tmp_path, pts):
    f = tmp_path / "values.pcd.bin"
    pts.tofile(f)
    try:
        got = load_points(f)
    except DataError as e:
        assert e.path == str(f) and not _plausible(pts)
        return
    assert _plausible(pts)
    np.testing.assert_array_equal(got, pts)


# ---- images ---------------------------------------------------------------------------------------
def _jpeg() -> bytes:
    from PIL import Image

    rgb = (np.arange(16 * 32 * 3, dtype=np.uint32).reshape(16, 32, 3) * 7 % 251).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=80)
    return buf.getvalue()


JPEG = _jpeg()
mutated_jpeg = st.one_of(
    st.integers(0, len(JPEG)).map(lambda n: JPEG[:n]),  # truncated
    st.lists(st.tuples(st.integers(0, len(JPEG) - 1), st.integers(0, 255)), min_size=1, max_size=8).map(
        lambda edits: bytes(b if all(i != j for j, _ in edits) else dict(edits)[i] for i, b in enumerate(JPEG))
    ),  # bytes overwritten (headers included)
    st.binary(max_size=200),  # anything
)


@FAST
@given(data=mutated_jpeg, draft=st.booleans())
def test_any_bytes_as_a_camera_image(tmp_path, data, draft):
    """What the dataset and check-data do with an image: open (header), draft, decode, convert to RGB."""
    f = tmp_path / "cam.jpg"
    f.write_bytes(data)
    try:
        img = open_image(f, (32, 16))
        if draft and img.format == "JPEG":
            img.draft("RGB", (8, 4))
        decode(img, f)
        rgb = img.convert("RGB")
    except DataError as e:
        assert e.path == str(f)
        return
    assert rgb.mode == "RGB" and rgb.size[0] > 0


def test_a_garbage_lidar_file_is_blamed_on_itself(tiny_world, tmp_path, capsys):
    """Not 'calibration projects none of the points' against the six images."""
    from unim2ae.cli import main

    t = read_world_tables(tiny_world)
    root = world_with_tables(tiny_world, tmp_path / "root", t)
    index = NuScenesIndex.build(root, VERSION, cache_dir=tmp_path / "cache")
    k = index.keyframes[0]
    (root / "samples").unlink()
    for p in (tiny_world / "samples").rglob("*"):
        if p.is_file():
            (root / p.relative_to(tiny_world)).parent.mkdir(parents=True, exist_ok=True)
            (root / p.relative_to(tiny_world)).symlink_to(p)
    lidar = Path(k.lidar_path)
    lidar.unlink()
    lidar.write_bytes(np.random.default_rng(0).bytes(20 * 500))
    assert main(["check-data", str(root), "--version", VERSION, "--cache-dir", str(tmp_path / "cache")]) == 1
    problems = [x for x in capsys.readouterr().out.splitlines() if x.startswith("PROBLEM")]
    # one per keyframe that reads it (the key frame of sample 0 is a sweep of sample 1), none elsewhere
    assert len(problems) == 2 and all(f"{lidar}: " in x and "NaN or inf" in x for x in problems), problems
    # an intensity of 3e38 (the cloud is otherwise the real one) is refused in training too
    pts = np.fromfile(tiny_world / Path(k.lidar_path).relative_to(root), dtype=np.float32).reshape(-1, 5).copy()
    pts[3, 3] = 3e38
    lidar.unlink()
    pts.tofile(lidar)
    with pytest.raises(DataError, match="intensity outside 0..255 .first at row 3") as e:
        load_points(lidar)
    assert e.value.path == str(lidar)


# ---- tables ---------------------------------------------------------------------------------------
WRONG = {"null": None, "string": "x", "float": 1.5, "bool": True, "object": {"a": 1}, "empty_list": [],
         "nan_list": [float("nan")] * 3, "zero_quat": [0.0, 0.0, 0.0, 0.0], "int": 7}


@st.composite
def table_mutation(draw, base):
    kind = draw(st.sampled_from(["field", "field", "field", "delete", "dangle", "duplicate", "whole"]))
    name = draw(st.sampled_from([n for n in SCHEMA if base.get(n)]))
    i = draw(st.integers(0, len(base[name]) - 1))
    key = draw(st.sampled_from(sorted(SCHEMA[name])))
    value = draw(st.sampled_from(sorted(WRONG)))
    whole = draw(st.sampled_from(["object", "truncated", "row_not_object"]))
    return kind, name, i, key, value, whole


def _apply(base, mutation):
    kind, name, i, key, value, whole = mutation
    t = copy.deepcopy(base)
    raw = {}
    row = t[name][i]
    if kind == "field":
        row[key] = copy.deepcopy(WRONG[value])
    elif kind == "delete":
        del row[key]
    elif kind == "dangle":
        row[key] = "d" * 32
    elif kind == "duplicate":
        t[name].append(copy.deepcopy(row))
    elif whole == "object":
        t[name] = {"rows": t[name]}
    elif whole == "truncated":
        import json

        raw[name] = json.dumps(t[name]).encode()[: -7]
    else:
        t[name][i] = [row]
    return t, raw


def _expected_blame(base, mutation) -> tuple[str, str, str] | None:
    """(table, row id, field) a problem must name, when the mutation breaks the field's own rule."""
    kind, name, i, key, value, _ = mutation
    token = base[name][i]["token"]
    if kind == "delete":
        return (name, token if key != "token" else f"#{i}", key)
    if kind == "field" and SCHEMA[name][key](WRONG[value]) is not None:
        return (name, token if key != "token" else f"#{i}", key)
    if kind == "dangle" and (name, key) in REFS:
        return (name, token, key)
    return None


@pytest.fixture(scope="module")
def world_tables(tiny_world):
    return read_world_tables(tiny_world)


@settings(max_examples=45, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_mutated_tables_give_a_data_error_naming_the_source_or_an_index(tiny_world, world_tables, data):
    mutation = data.draw(table_mutation(world_tables))
    tables, raw = _apply(world_tables, mutation)
    kind, name, _, key, _, _ = mutation
    with tempfile.TemporaryDirectory() as tmp:
        root = world_with_tables(tiny_world, Path(tmp) / "root", tables, raw)
        problems = list(check_tables(root / VERSION, root, (LIDAR, *CAMERAS), CAMERAS)[1].problems)
        try:
            index = NuScenesIndex.from_devkit(root, VERSION)
        except TableError as e:
            assert problems, "the index found a problem the table validation did not"
            assert [str(p) for p in e.problems[: len(problems)]] == [str(p) for p in problems]
        except DataError as e:
            raise AssertionError(f"a DataError the table validation should have caught: {e}") from e
        else:
            assert not problems
            for k in index.keyframes:
                assert np.isfinite(k.ego2global).all() and all(np.isfinite(c.lidar2cam).all() for c in k.cameras)

    if (blame := _expected_blame(world_tables, mutation)) is not None:
        assert blame in [(p.table, p.token, p.field) for p in problems], (mutation, problems)
    renamed = kind in ("field", "dangle") and key == "token"  # a renamed row: its referrers dangle
    if problems and not renamed:
        assert {Path(p.path).name for p in problems} == {f"{name}.json"}, (mutation, problems)
