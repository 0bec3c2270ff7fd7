"""The devkit's NuScenesMap under Shapely 2: the MultiLineString / GeometryCollection failures and the
workaround (same pixels as the devkit's own drawing), and the missing map expansion error."""

from __future__ import annotations

import numpy as np
import pytest
from nuscenes.map_expansion.map_api import NuScenesMap, locations
from seg_testlib import write_expansion  # noqa: I001

from unim2ae.data.errors import DataError
from unim2ae.data.segmentation import MapGroundTruth, load_map
from unim2ae.data.segmentation.devkit_map import NUSCENES_LOCATIONS
from unim2ae.data.synthetic.placement import LOCATIONS

PATCH = ((500.0, 500.0, 100.0, 100.0), 0.0)  # centre (500, 500), 100 m, north up
# a U that leaves the patch (y > 550) and comes back: its clip is a MultiLineString
U_LINE = [(470.0, 520.0), (470.0, 560.0), (480.0, 560.0), (480.0, 520.0)]
# an L whose inner arm is inside the patch and whose outer arm only touches its east edge x = 550:
# the clip is a GeometryCollection (a polygon and a line)
TOUCHING = [
    (540.0, 500.0),
    (545.0, 500.0),
    (545.0, 555.0),
    (550.0, 555.0),
    (550.0, 480.0),
    (555.0, 480.0),
    (555.0, 560.0),
    (540.0, 560.0),
]


def test_devkit_and_project_agree_on_the_map_names():
    assert tuple(locations) == NUSCENES_LOCATIONS == LOCATIONS


def test_plain_devkit_fails_where_the_workaround_draws(tmp_path):
    write_expansion(tmp_path, "boston-seaport", {"walkway": [TOUCHING]}, {"road_divider": [U_LINE]})
    plain = NuScenesMap(str(tmp_path), "boston-seaport")
    with pytest.raises(TypeError, match="not iterable"):
        plain.get_map_mask(*PATCH, ["road_divider"], (200, 200))
    with pytest.raises((AttributeError, NotImplementedError)):
        plain.get_map_mask(*PATCH, ["walkway"], (200, 200))

    fixed = load_map(tmp_path, "boston-seaport")
    lines, walk = fixed.get_map_mask(*PATCH, ["road_divider", "walkway"], (200, 200))
    # each leg of the U, drawn alone by the plain devkit (a single LineString clip), gives the same pixels
    legs = tmp_path / "legs"
    write_expansion(
        legs,
        "boston-seaport",
        {"walkway": [[(540.0, 500.0), (545.0, 500.0), (545.0, 550.0), (540.0, 550.0)]]},
        {"road_divider": [[(470.0, 520.0), (470.0, 550.0)], [(480.0, 550.0), (480.0, 520.0)]]},
    )
    plain_legs = NuScenesMap(str(legs), "boston-seaport")
    ref_lines, ref_walk = plain_legs.get_map_mask(*PATCH, ["road_divider", "walkway"], (200, 200))
    np.testing.assert_array_equal(lines, ref_lines)
    assert lines[:, 40].any() and lines[:, 60].any()  # both legs (x = 470, 480 -> columns 40, 60)
    # the polygon part is drawn, the touching line part adds nothing
    np.testing.assert_array_equal(walk, ref_walk)
    assert walk.sum() > 100


def test_missing_expansion_on_the_real_frame_names_the_file_and_the_download(real_index, real_frame):
    keyframe = real_index.keyframes[0]
    gt = MapGroundTruth(real_frame)
    assert gt.location(keyframe) == "singapore-onenorth"
    with pytest.raises(DataError) as err:
        gt.masks(keyframe)
    message = str(err.value)
    assert "maps/expansion/singapore-onenorth.json" in message
    assert "Map expansion pack" in message and "nuscenes.org/download" in message


def test_a_location_the_devkit_does_not_know_is_refused(tmp_path):
    with pytest.raises(DataError, match="synthetic-0-000.*not one of the nuScenes maps"):
        load_map(tmp_path, "synthetic-0-000")
