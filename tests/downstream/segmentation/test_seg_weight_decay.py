"""The segmentation schedules exempt the Swin's position tables from weight decay (official paramwise_cfg)."""

import torch

from unim2ae.downstream.run_config import SEGMENTATION_NO_DECAY_KEYS, build_segmenter, segmentation_run_preset
from unim2ae.train.optim import build_adamw, param_groups


def test_seg_presets_exempt_the_position_tables():
    for name in ("tiny", "paper"):
        assert segmentation_run_preset(name, "camera").train.no_decay_keys == SEGMENTATION_NO_DECAY_KEYS
    assert segmentation_run_preset("paper", "both", "mmim").train.no_decay_keys == SEGMENTATION_NO_DECAY_KEYS


def test_seg_param_groups_split_by_name_substring():
    cfg = segmentation_run_preset("tiny", "camera")
    model = build_segmenter(cfg)
    groups = {g["weight_decay"]: g["names"] for g in param_groups(model, 0.01, no_decay_keys=cfg.train.no_decay_keys)}
    tables = [n for n, _ in model.named_parameters() if n.endswith("relative_position_bias_table")]
    assert tables and sorted(groups[0.0]) == sorted(tables)  # exactly the tables, nothing else
    assert all("relative_position_bias_table" not in n for n in groups[0.01])
    # nothing is lost or duplicated
    assert len(groups[0.0]) + len(groups[0.01]) == sum(1 for p in model.parameters() if p.requires_grad)


def test_seg_no_decay_group_is_not_decayed_by_adamw():
    cfg = segmentation_run_preset("tiny", "camera")
    model = build_segmenter(cfg)
    opt = build_adamw(model, lr=1e-2, weight_decay=0.5, no_decay_keys=cfg.train.no_decay_keys)
    name = next(n for n, _ in model.named_parameters() if n.endswith("relative_position_bias_table"))
    params = dict(model.named_parameters())
    table, qkv = params[name], params[name.replace("relative_position_bias_table", "qkv.weight")]
    before, qkv_before = table.detach().clone(), qkv.detach().clone()
    for p in model.parameters():  # zero gradients: only weight decay could move a parameter
        p.grad = torch.zeros_like(p)
    opt.step()
    assert torch.equal(table.detach(), before)
    torch.testing.assert_close(qkv.detach(), qkv_before * (1 - 1e-2 * 0.5))  # decoupled decay: p -= lr * wd * p
