"""Export of transferable parts: one safetensors + manifest, strict round trip into fresh modules."""

from __future__ import annotations

import json

import pytest
import torch
from toy_pretrain import ToyPretrainModel

from unim2ae.train.export import ExportError, export_parts, load_into, load_part, read_manifest

PARTS = {"points": "point_mlp", "image": "img_net"}


def test_round_trip_into_fresh_modules(tmp_path):
    torch.manual_seed(0)
    trained = ToyPretrainModel()
    out = tmp_path / "enc.safetensors"
    manifest = export_parts(trained, PARTS, out, config={"model": {"width": 32}})
    assert json.loads(out.with_suffix(".json").read_text()) == manifest == read_manifest(out)
    assert manifest["parts"]["points"]["num_params"] == sum(p.numel() for p in trained.point_mlp.parameters())
    assert manifest["config"] == {"model": {"width": 32}}

    torch.manual_seed(1)
    fresh = ToyPretrainModel()
    assert not torch.equal(fresh.point_mlp[0].weight, trained.point_mlp[0].weight)
    assert load_into(fresh, out) == ["points", "image"]
    for a, b in zip(trained.point_mlp.state_dict().values(), fresh.point_mlp.state_dict().values()):
        assert torch.equal(a, b)
    # the mask token is not a transferable part: untouched
    standalone = ToyPretrainModel().img_net
    load_part(standalone, out, "image")
    assert torch.equal(standalone[0].weight, trained.img_net[0].weight)


def test_mismatch_and_missing_parts_are_errors(tmp_path):
    out = tmp_path / "enc.safetensors"
    export_parts(ToyPretrainModel(), PARTS, out)
    with pytest.raises(ExportError, match="does not fit"):
        load_part(torch.nn.Sequential(torch.nn.Linear(5, 32)), out, "points")
    with pytest.raises(ExportError, match="no part 'mmim'"):
        load_part(torch.nn.Linear(1, 1), out, "mmim")
    with pytest.raises(ExportError, match="no sub-module"):
        export_parts(ToyPretrainModel(), {"x": "nope"}, out)
    with pytest.raises(ExportError, match="overlapping"):
        export_parts(ToyPretrainModel(), {"a": "point_mlp", "b": "point_mlp.0"}, tmp_path / "o.safetensors")
