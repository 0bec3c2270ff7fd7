"""Official BEVFusion-SST / UniM²AE w/MMIM checkpoints -> the fusion :class:`Detector`: the camera neck, the
DepthLSS transform, the ConvFuser, the MMIM deblocks / layers / level encoding and the Conv3d attached convs all
land, a strict load succeeds, and the mapped modules compute what the official ones compute.

The official-layout state dicts come from ``interop_mirror`` (``OfficialBEVFusionSST``, ``OfficialUniM2AEMMIM``);
the paper-size names and shapes are committed as ``official_{bevfusion_sst,unim2ae_mmim}_paper.json``.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import pytest
import torch
from interop_mirror import (
    MANIFESTS,
    OfficialBEVFusionSST,
    OfficialUniM2AEMMIM,
    manifest_config,
    paper_manifest,
    randomized,
)

from unim2ae.downstream.detection.model import Detector, DetectorConfig, with_camera
from unim2ae.downstream.interop import official_detector_state_dict_to_ours
from unim2ae.downstream.interop.transforms import unfold_merge_to_ours

OFFICIAL = {"conv": OfficialBEVFusionSST, "mmim": OfficialUniM2AEMMIM}


@pytest.fixture(scope="module", params=("conv", "mmim"))
def mapped_pair(request):
    torch.manual_seed(0)
    cfg = with_camera(DetectorConfig.tiny(), request.param)
    official = OFFICIAL[request.param](cfg).eval()
    sd = randomized(official.state_dict(), seed=7)
    official.load_state_dict(sd)
    model = Detector(cfg).eval()
    mapped, report = official_detector_state_dict_to_ours(sd, model)
    model.load_state_dict(mapped, strict=True)
    return request.param, cfg, official, sd, model, report


def test_every_tensor_lands_and_only_derived_buffers_are_ignored(mapped_pair):
    fuser, cfg, _, sd, model, report = mapped_pair
    assert report.unmapped == () and report.missing == ()
    ignored = {k for k, _ in report.ignored}
    assert ignored == {k for k in sd if k.endswith("relative_position_index")} | {"encoders.camera.vtransform.frustum"}
    assert sorted(o for o, _ in report.mapped) == sorted(set(sd) - ignored)
    own, transformed = model.state_dict(), dict(report.transformed)
    merges = {k for k in transformed if ".downsample." in k}
    assert len(merges) == 3 * (cfg.camera.num_stages - 1)
    assert set(transformed) - merges == {f"head.prediction_heads.0.heads.{h}.3.{t}" for h in ("dim", "rot")
                                         for t in ("weight", "bias")}  # the box code (test_interop_detector)
    for off, ours in report.mapped:
        if ours in transformed and ours not in merges:
            continue
        want = unfold_merge_to_ours(off.rsplit(".", 1)[1], sd[off]) if ours in merges else sd[off]
        assert torch.equal(own[ours], want), (off, ours)


SPOT = {
    "conv": [
        ("encoders.camera.neck.lateral_convs.0.conv.weight", "camera_neck.lateral.0.0.weight"),
        ("encoders.camera.neck.fpn_convs.1.bn.running_var", "camera_neck.fpn.1.1.running_var"),
        ("encoders.camera.vtransform.dtransform.3.bias", "vtransform.dtransform.3.bias"),
        ("encoders.camera.vtransform.dtransform.7.running_mean", "vtransform.dtransform.7.running_mean"),
        ("encoders.camera.vtransform.depthnet.6.weight", "vtransform.depthnet.6.weight"),
        ("fuser.0.weight", "fuser.fuse.0.weight"),
        ("fuser.1.num_batches_tracked", "fuser.fuse.1.num_batches_tracked"),
    ],
    "mmim": [
        ("encoders.lidar.backbone.conv_layer.2.0.weight", "attached.convs.2.0.weight"),  # Conv3d [C, C, 3, 3, 3]
        ("deblock_lidar.0.weight", "deblock_lidar.0.weight"),
        ("deblock_camera.1.bias", "deblock_camera.1.bias"),  # GroupNorm
        ("deblock_fusion.3.weight", "deblock_fusion.layers.3.weight"),  # the transposed conv
        ("deblock_fusion.7.running_var", "deblock_fusion.layers.7.running_var"),
        ("level_encoding.weight", "mmim.level_encoding.weight"),
        ("fuser.layers.0.attentions.0.sampling_offsets.weight", "mmim.layers.0.self_attn.sampling_offsets.weight"),
        ("fuser.layers.0.ffns.0.layers.1.bias", "mmim.layers.0.ffn.3.bias"),
        ("encoders.camera.neck.lateral_convs.1.bn.weight", "camera_neck.lateral.1.1.weight"),
    ],
}


def test_spot_checks(mapped_pair):
    fuser, _, _, sd, model, report = mapped_pair
    pairs, own = dict(report.mapped), model.state_dict()
    for off, ours in SPOT[fuser]:
        assert pairs[off] == ours and torch.equal(own[ours], sd[off])
    if fuser == "mmim":
        assert own["attached.convs.0.0.weight"].dim() == 5


def test_the_mapped_modules_compute_what_the_official_ones_compute(mapped_pair):
    fuser, cfg, official, _, model, _ = mapped_pair
    cam = cfg.camera
    feats = [torch.randn(2, cam.stage_dim(s), 16 // 2 ** i, 24 // 2 ** i) for i, s in enumerate(cam.out_stages)]
    torch.testing.assert_close(model.camera_neck(feats), official.encoders["camera"]["neck"](feats))
    vt_off, vt = official.encoders["camera"]["vtransform"], model.vtransform
    d = torch.randn(3, 1, 32, 48)
    torch.testing.assert_close(vt.dtransform(d), vt_off.dtransform(d))
    x = torch.randn(3, vt.depthnet[0].in_channels, 8, 12)
    torch.testing.assert_close(vt.depthnet(x), vt_off.depthnet(x))
    X = Y = 8
    if fuser == "conv":
        camera, lidar = torch.randn(2, cfg.vtransform.out_channels, X, Y), torch.randn(2, cfg.lidar.d_model, X, Y)
        torch.testing.assert_close(model.fuse(lidar, camera), official.fuser(torch.cat([camera, lidar], 1)))
        return
    Z = cfg.lidar.grid.grid_size[2]
    v = torch.randn(2, cfg.lidar.d_model, X, Y, Z)
    torch.testing.assert_close(model.deblock_lidar(v), official.deblock_lidar(v))
    # float64: the randomised BN statistics (small running variances) amplify fp32 rounding through three
    # conv-BN layers beyond the fp32 tolerance, whatever order a convolution sums in
    ours64, official64 = copy.deepcopy(model.attached).double(), copy.deepcopy(official).double()
    torch.testing.assert_close(ours64(v.double()), _official_attached(official64, v.double()))
    fl, fc = torch.randn(2, 2, cfg.fusion.volume_dim, X, Y, 1).unbind(0)
    want = official.deblock_fusion(torch.cat(torch.cat([fl, fc], 1).unbind(-1), 1))
    torch.testing.assert_close(model.deblock_fusion(fl, fc), want)


def _official_attached(official, v):
    for layer in official.encoders["lidar"]["backbone"].conv_layer:
        v = layer(v)
    return v


@pytest.mark.parametrize("name", [n for n, (_, f) in MANIFESTS.items() if f is not None])
def test_the_paper_manifests_match_the_mirror_and_map_completely(name):
    """Committed names + shapes (regenerate with ``python tests/downstream/interop/interop_mirror.py``) = the
    mirror's, and map onto the paper fusion Detector with nothing unmapped or missing."""
    official, fuser = MANIFESTS[name]
    cfg = manifest_config(fuser)
    manifest = json.loads(Path(__file__).with_name(name).read_text())
    assert paper_manifest(official, cfg) == manifest
    model = Detector(cfg)
    sd = {k: torch.empty(s, device="meta") for k, s in manifest.items()}
    _, report = official_detector_state_dict_to_ours(sd, model)
    assert report.unmapped == () and report.missing == ()
    assert {k for k, _ in report.ignored} == {k for k in manifest if k.endswith(("relative_position_index",
                                                                                   ".frustum"))}
    stats = ("running_mean", "running_var", "num_batches_tracked", "relative_position_index", "frustum")
    assert sum(math.prod(s) for k, s in manifest.items() if not k.endswith(stats)) == sum(
        p.numel() for p in model.parameters())
    assert manifest["encoders.camera.vtransform.depthnet.6.weight"][0] == 118 + 80  # D + C at the paper size
