"""TransFusion head: local max vs brute force (border ring, ped/cone), proposals, a planted peak end to end,
predict, official parameter count, gradients, init, autocast, eval determinism."""

from __future__ import annotations

import dataclasses
import itertools
import math

import pytest
import torch
from torch import nn

from unim2ae.downstream.detection.box_coder import BoxCoder
from unim2ae.downstream.detection.classes import DETECTION_CLASSES, NUM_CLASSES
from unim2ae.downstream.detection.head import (
    TransFusionHead,
    TransFusionHeadConfig,
    bev_cell_centers,
    local_max_filter,
    predict,
    top_proposals,
)
from unim2ae.geometry.voxel_grid import VoxelGrid

PED, CONE = DETECTION_CLASSES.index("pedestrian"), DETECTION_CLASSES.index("traffic_cone")
# 12.8 m x 9.6 m at 0.2 m voxels -> 64 x 48 -> a non-square 16 x 12 head map of 0.8 m cells
GRID = VoxelGrid((-6.4, -4.8, -5.0, 6.4, 4.8, 3.0), (0.2, 0.2, 8.0))
FACTOR = 4
CELL = 0.8


def _coder(post_center_range=(-10.0, -10.0, -10.0, 10.0, 10.0, 10.0)) -> BoxCoder:
    return BoxCoder(GRID, FACTOR, post_center_range)


def _n_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


# ---- pure functions ------------------------------------------------------------------------------------
def test_bev_cell_centers_ij_order():
    pos = bev_cell_centers((4, 3))
    for ix, iy in itertools.product(range(4), range(3)):
        assert pos[ix * 3 + iy].tolist() == [ix + 0.5, iy + 0.5]


def _local_max_brute(prob: torch.Tensor, keep: tuple[int, ...]) -> torch.Tensor:
    B, K, X, Y = prob.shape
    out = torch.zeros_like(prob)
    for b, c, i, j in itertools.product(range(B), range(K), range(X), range(Y)):
        v = float(prob[b, c, i, j])
        if c in keep:
            out[b, c, i, j] = v
        elif 0 < i < X - 1 and 0 < j < Y - 1 and v == float(prob[b, c, i - 1 : i + 2, j - 1 : j + 2].max()):
            out[b, c, i, j] = v  # the outermost ring stays 0 for the suppressed classes
    return out


def test_local_max_matches_brute_force_with_ties():
    g = torch.Generator().manual_seed(3)
    prob = torch.randint(0, 6, (2, NUM_CLASSES, 6, 5), generator=g).float() / 5  # coarse levels: many ties
    keep = TransFusionHeadConfig().unsuppressed_class_ids
    assert keep == (PED, CONE)
    got = local_max_filter(prob, 3, keep)
    assert torch.equal(got, _local_max_brute(prob, keep))
    assert torch.equal(got[:, PED], prob[:, PED]) and torch.equal(got[:, CONE], prob[:, CONE])
    assert float(got[:, 0, 0].abs().sum()) == 0.0 and float(got[:, 0, :, -1].abs().sum()) == 0.0


def test_border_maximum_is_a_proposal_only_for_pedestrian_and_cone():
    prob = torch.full((1, NUM_CLASSES, 6, 5), 0.1)
    prob[0, 0, 0, 2] = 0.9  # row 0 maximum for car: suppressed
    prob[0, PED, 0, 3] = 0.8  # row 0 maximum for pedestrian: kept
    filt = local_max_filter(prob, 3, (PED, CONE))
    labels, cells = top_proposals(filt, 1)
    assert (int(labels[0, 0]), int(cells[0, 0])) == (PED, 0 * 5 + 3)


def test_top_proposals_decode_to_class_and_cell():
    B, K, X, Y = 2, NUM_CLASSES, 4, 3
    prob = torch.randperm(B * K * X * Y).float().view(B, K, X, Y)  # distinct values
    labels, cells = top_proposals(prob, 7)
    for b in range(B):
        ranked = sorted(itertools.product(range(K), range(X), range(Y)), key=lambda t: -float(prob[b][t]))[:7]
        assert [(int(c), int(p) // Y, int(p) % Y) for c, p in zip(labels[b], cells[b])] == ranked
    with pytest.raises(ValueError):
        top_proposals(prob, K * X * Y + 1)


# ---- the head --------------------------------------------------------------------------------------------
class _PlantedHeatmap(nn.Module):
    def __init__(self, logits: torch.Tensor):
        super().__init__()
        self.register_buffer("logits", logits)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.logits.expand(x.shape[0], -1, -1, -1)


def _planted_head(coder=None) -> tuple[TransFusionHead, torch.Tensor]:
    coder = coder or _coder()
    head = TransFusionHead(TransFusionHeadConfig.tiny(), in_channels=24, coder=coder).eval()
    X, Y = coder.feature_size
    logits = torch.full((1, NUM_CLASSES, X, Y), -5.0)
    logits[0, 0, 0, 4] = 5.0  # strongest, but car on the border ring: never a proposal
    logits[0, 3, 5, 7] = 4.0  # bus peak -> proposal 0
    logits[0, PED, 0, 2] = 3.0  # pedestrian on the border -> proposal 1
    head.heatmap_head = _PlantedHeatmap(logits)
    center = head.prediction_heads[0].heads["center"][-1]
    with torch.no_grad():
        center.weight.zero_()
        center.bias.copy_(torch.tensor([0.25, -0.5]))
    return head, torch.randn(2, 24, X, Y)


def test_planted_peak_becomes_proposal_zero():
    head, feats = _planted_head()
    Y = head.feature_size[1]
    seen = {}
    head.decoder[0].register_forward_pre_hook(lambda m, args: seen.update(query=args[0], bev=args[1]))
    with torch.no_grad():
        out = head(feats)
        lidar = head.shared_conv(feats)
    assert out.query_labels[:, :2].tolist() == [[3, PED], [3, PED]]
    assert out.query_pos[:, 0].tolist() == [[5.5, 7.5]] * 2 and out.query_pos[:, 1].tolist() == [[0.5, 2.5]] * 2
    torch.testing.assert_close(out.center[:, :, 0], torch.tensor([[5.75, 7.0]] * 2))
    torch.testing.assert_close(out.center, out.query_pos.transpose(1, 2) + torch.tensor([0.25, -0.5]).view(1, 2, 1))
    torch.testing.assert_close(out.query_heatmap_score[:, 3, 0], torch.sigmoid(torch.tensor([4.0, 4.0])))
    # other classes at that cell lie on a flat plateau: ties are local maxima, so they keep their value
    torch.testing.assert_close(out.query_heatmap_score[:, 2, 0], torch.sigmoid(torch.tensor([-5.0, -5.0])))
    # the bus peak's neighbours are not bus maxima: no other bus proposal
    assert int((out.query_labels == 3).sum()) == 2
    # the query starts as the shared-conv feature of cell (5, 7) (x-major flat index 5 * Y + 7) + class code
    torch.testing.assert_close(seen["bev"][:, :, 5 * Y + 7], lidar[:, :, 5, 7])
    code = head.class_encoding.weight[:, 3, 0] + head.class_encoding.bias
    torch.testing.assert_close(seen["query"][:, :, 0], lidar[:, :, 5, 7] + code)
    assert out.dense_heatmap.shape == (2, NUM_CLASSES, *head.feature_size)
    assert out.heatmap.shape == (2, NUM_CLASSES, 20) and out.box_code().shape == (2, 20, 10)


def test_predict_decodes_filters_and_scores_the_own_class():
    coder = _coder(post_center_range=(-5.0, -10.0, -10.0, 10.0, 10.0, 10.0))  # x >= -5 m drops border row 0
    head, feats = _planted_head(coder)
    with torch.no_grad():
        out = head(feats)
        dets = head.predict(out)
    assert len(dets) == 2
    for b, det in enumerate(dets):
        x_all = GRID.min_xyz[0] + out.center[b, 0] * CELL
        keep = x_all >= -5.0
        assert det.boxes.shape == (int(keep.sum()), 9) and det.boxes.dtype == torch.float32
        assert not bool(keep[1])  # the pedestrian at ix = 0 (x = -5.8 m) is outside the post-centre range
        torch.testing.assert_close(det.boxes[:, 0], x_all[keep])
        torch.testing.assert_close(det.boxes[:, 2], out.height[b, 0][keep])  # z centre, metres
        torch.testing.assert_close(det.boxes[:, 3:6], out.dim[b].T[keep].exp())
        torch.testing.assert_close(det.boxes[0, 0], torch.tensor(-6.4 + 5.75 * CELL))
        torch.testing.assert_close(det.boxes[0, 1], torch.tensor(-4.8 + 7.0 * CELL))
        assert torch.equal(det.labels, out.query_labels[b][keep])
        own = out.heatmap[b].sigmoid() * out.query_heatmap_score[b]
        torch.testing.assert_close(det.scores, own[out.query_labels[b], torch.arange(20)][keep])
        torch.testing.assert_close(
            det.scores[0], torch.sigmoid(out.heatmap[b, 3, 0]) * torch.sigmoid(torch.tensor(4.0))
        )
    assert predict(out, coder)[0].boxes.shape == dets[0].boxes.shape


def test_paper_head_official_parameter_count():
    d, K, cin, ffn, hc = 128, NUM_CLASSES, 384, 256, 64
    shared = cin * d * 9 + d
    heatmap = d * d * 9 + 2 * d + d * K * 9 + K
    class_encoding = K * d + d
    attn = 4 * d * d + 4 * d  # in_proj (3d x d + 3d) and out_proj (d x d + d)
    posembed = (2 * d + d) + 2 * d + (d * d + d)  # Conv1d(2, d), BN1d, Conv1d(d, d)
    decoder = 2 * attn + (d * ffn + ffn + ffn * d + d) + 3 * 2 * d + 2 * posembed
    pred = sum(d * hc + 2 * hc + hc * n + n for n in (2, 1, 3, 2, 2, K))
    paper_grid = VoxelGrid((-54.0, -54.0, -5.0, 54.0, 54.0, 3.0), (0.15, 0.15, 8.0))
    head = TransFusionHead(TransFusionHeadConfig.paper(), 384, BoxCoder(paper_grid, 4, (-61.2,) * 3 + (61.2,) * 3))
    assert head.feature_size == (180, 180) and head.bev_pos.shape == (180 * 180, 2)
    assert _n_params(head.decoder) == decoder
    assert _n_params(head.prediction_heads) == pred
    assert _n_params(head) == shared + heatmap + class_encoding + decoder + pred == 887_454


def test_every_parameter_gets_a_gradient_and_selection_is_outside_the_graph():
    coder = _coder()
    head = TransFusionHead(TransFusionHeadConfig.tiny(), 24, coder)
    feats = torch.randn(2, 24, *coder.feature_size)
    out = head(feats)
    terms = [out.center, out.height, out.dim, out.rot, out.vel, out.heatmap]
    (sum((t * torch.randn_like(t)).sum() for t in terms) + out.dense_heatmap.sum()).backward()
    missing = [n for n, p in head.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert missing == []
    assert not out.query_heatmap_score.requires_grad and not out.query_pos.requires_grad
    # without the dense-heatmap loss the heatmap branch gets nothing: proposal selection is not differentiated
    head.zero_grad(set_to_none=True)
    out = head(feats)
    sum(t.sum() for t in (out.center, out.heatmap)).backward()
    assert all(p.grad is None for p in head.heatmap_head.parameters())
    assert head.shared_conv.weight.grad is not None


def test_init_bn_momentum_and_xavier_on_the_decoder():
    head = TransFusionHead(TransFusionHeadConfig.tiny(), 24, _coder())
    bns = [m for m in head.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    assert len(bns) == 1 + 2 + 6 and all(m.momentum == 0.1 for m in bns)
    d = head.cfg.hidden_channel
    w = head.decoder[0].self_posembed.position_embedding_head[0].weight.detach()  # (d, 2, 1)
    assert float(w.abs().max()) <= math.sqrt(6 / (2 + d))  # xavier; PyTorch's default would reach 1/sqrt(2)
    assert float(w.abs().max()) > 0.5 * math.sqrt(6 / (2 + d))
    w1 = head.decoder[0].linear1.weight.detach()
    assert float(w1.abs().max()) <= math.sqrt(6 / (d + head.cfg.ffn_channel))
    hc = head.heatmap_head[0].weight.detach()  # Kaiming normal, fan_out = d * 9
    assert abs(float(hc.std()) / math.sqrt(2 / (d * 9)) - 1) < 0.1


def test_heatmap_init_bias_is_the_focal_prior_only_when_asked():
    coder = _coder()
    feats = torch.randn(2, 24, *coder.feature_size)
    torch.manual_seed(0)
    official = TransFusionHead(TransFusionHeadConfig.tiny(), 24, coder).eval()
    torch.manual_seed(0)
    cfg = dataclasses.replace(TransFusionHeadConfig.tiny(), heatmap_init_bias=-2.19)
    prior = TransFusionHead(cfg, 24, coder).eval()
    # the official init leaves PyTorch's uniform bias: the dense heatmap starts near probability 0.5
    assert float(official.heatmap_head[-1].bias.detach().abs().max()) < 0.2
    with torch.no_grad():
        out = prior(feats)
    assert torch.equal(prior.heatmap_head[-1].bias, torch.full((NUM_CLASSES,), -2.19))
    assert torch.equal(prior.prediction_heads[0].heads["heatmap"][-1].bias, torch.full((NUM_CLASSES,), -2.19))
    # only those two biases differ from the official init (the same seed draws every other tensor)
    differ = [k for k, v in official.state_dict().items() if not torch.equal(v, prior.state_dict()[k])]
    assert sorted(differ) == ["heatmap_head.3.bias", "prediction_heads.0.heads.heatmap.3.bias"]
    # so every cell starts at sigmoid(-2.19 + conv(x)): the mean probability falls from ~0.5 to ~0.1
    assert abs(float(out.dense_heatmap.sigmoid().mean()) - 0.1) < 0.05


def test_eval_is_deterministic_and_batch_independent():
    coder = _coder()
    head = TransFusionHead(TransFusionHeadConfig.tiny(), 24, coder).eval()
    feats = torch.randn(3, 24, *coder.feature_size)
    with torch.no_grad():
        a, b, single = head(feats), head(feats), head(feats[1:2])
    for name in ("center", "heatmap", "query_labels", "query_heatmap_score", "dense_heatmap"):
        assert torch.equal(getattr(a, name), getattr(b, name))
        torch.testing.assert_close(getattr(a, name)[1:2], getattr(single, name), atol=1e-5, rtol=1e-5)


def test_autocast_bf16_keeps_positions_and_boxes_fp32():
    coder = _coder()
    head = TransFusionHead(TransFusionHeadConfig.tiny(), 24, coder).eval()
    feats = torch.randn(1, 24, *coder.feature_size)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = head(feats)
        dets = predict(out, coder)
    assert out.center.dtype == torch.float32 and out.query_pos.dtype == torch.float32
    assert torch.equal(out.query_pos, out.query_pos.floor() + 0.5)  # exact cell centres
    assert dets[0].boxes.dtype == torch.float32 and dets[0].scores.dtype == torch.float32


def test_bad_inputs_raise():
    coder = _coder()
    head = TransFusionHead(TransFusionHeadConfig.tiny(), 24, coder)
    with pytest.raises(ValueError, match="feature_size"):
        head(torch.randn(1, 24, 12, 16))
    with pytest.raises(ValueError, match="expected"):
        head(torch.randn(1, 23, 16, 12))
    with pytest.raises(ValueError, match="not detection classes"):
        TransFusionHeadConfig(unsuppressed_classes=("person",))
    with pytest.raises(ValueError, match="divisible"):
        TransFusionHeadConfig(hidden_channel=30, num_heads=4)
    with pytest.raises(ValueError, match="proposals"):
        TransFusionHead(TransFusionHeadConfig(num_proposals=16 * 12 * NUM_CLASSES + 1), 24, coder)


def test_decoder_and_head_train_together():
    from unim2ae.downstream.bev import BEVDecoder, BEVDecoderConfig

    cfg = BEVDecoderConfig.tiny()
    coder = _coder()
    X, Y = coder.feature_size
    model = nn.ModuleDict(
        {"bev": BEVDecoder(cfg), "head": TransFusionHead(TransFusionHeadConfig.tiny(), cfg.out_channels_total, coder)}
    )
    g = torch.Generator().manual_seed(0)
    bev = torch.randn(2, cfg.in_channels, X * cfg.out_size_factor, Y * cfg.out_size_factor, generator=g)
    target = torch.zeros(2, NUM_CLASSES, X, Y)
    target[:, 3, 5, 7] = 1.0
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(12):
        out = model["head"](model["bev"](bev))
        heat = nn.functional.binary_cross_entropy_with_logits(out.dense_heatmap, target)
        reg = (out.center - out.query_pos.transpose(1, 2) - 0.3).abs().mean() + out.dim.abs().mean()
        loss = heat + reg
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert all(math.isfinite(v) for v in losses)
    assert losses[-1] < 0.5 * losses[0]
