"""Fixtures of the segmentation ground-truth tests: a tiny synthetic dataroot, hand-made map expansions."""

from __future__ import annotations

from pathlib import Path

import pytest
from seg_testlib import seg_config

from unim2ae.data.synthetic import write_dataset


@pytest.fixture(scope="session")
def seg_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("seg") / "dataroot"
    write_dataset(root, seg_config())
    return root


@pytest.fixture(scope="session")
def seg_index(seg_root: Path):
    from unim2ae.data.nuscenes import NuScenesIndex

    return NuScenesIndex.build(seg_root, "v1.0-mini", use_cache=False)
