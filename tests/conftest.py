"""Shared fixtures. The real nuScenes frame is read from ../shared (never copied into the project).

``UNIM2AE_REAL_FRAME`` overrides its location; ``UNIM2AE_REQUIRE_REAL_FRAME=1`` (set by ``.ci/run``)
turns a missing fixture into a failure instead of a skip.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
DEFAULT_REAL_FRAME = REPO.parent / "shared" / "data" / "nuscenes-real-frame"

# Tiny tensors: one intra-op thread is faster than two and immune to oversubscription on a shared machine.
torch.set_num_threads(int(os.environ.get("UNIM2AE_TEST_THREADS", "1")))


def _real_frame_dir() -> Path:
    return Path(os.environ.get("UNIM2AE_REAL_FRAME", DEFAULT_REAL_FRAME))


@pytest.fixture(scope="session")
def real_frame() -> Path:
    """Path of the real-frame dataroot (v1.0-mini layout)."""
    root = _real_frame_dir()
    if not (root / "v1.0-mini").is_dir():
        msg = f"real nuScenes frame not found at {root} (set UNIM2AE_REAL_FRAME)"
        if os.environ.get("UNIM2AE_REQUIRE_REAL_FRAME") == "1":
            pytest.fail(msg)
        pytest.skip(msg)
    return root


@pytest.fixture(scope="session")
def real_expected(real_frame: Path) -> dict:
    """The facts in expected.json."""
    return json.loads((real_frame / "expected.json").read_text())


@pytest.fixture(autouse=True)
def _deterministic():
    torch.manual_seed(0)
    yield


@pytest.fixture(autouse=True, scope="session")
def _index_cache_in_tmp(tmp_path_factory):
    """Index caches that no test points elsewhere go to a temporary folder, never ``~/.cache/unim2ae``
    (``UNIM2AE_CACHE_DIR``; subprocesses such as torchrun workers inherit it)."""
    old = os.environ.get("UNIM2AE_CACHE_DIR")
    os.environ["UNIM2AE_CACHE_DIR"] = str(tmp_path_factory.mktemp("unim2ae_cache"))
    yield
    if old is None:
        os.environ.pop("UNIM2AE_CACHE_DIR", None)
    else:
        os.environ["UNIM2AE_CACHE_DIR"] = old


@pytest.fixture(autouse=True, scope="session")
def _fused_kernel_built_once():
    """Build (or load from PyTorch's extension cache) the fused deformable-attention kernel before any test, so
    that a subprocess test (torchrun ranks with short timeouts) loads it in milliseconds instead of compiling it
    in the middle of a collective. Where it cannot build, the op's gather fallback runs (and the fused tests
    say why they skip)."""
    from unim2ae.ops import deform_attn_fused

    deform_attn_fused.available()
    yield
