"""AdamW parameter groups: official (decay everywhere) and the exempt-norm/bias/embedding option."""

from __future__ import annotations

import torch
from torch import nn

from unim2ae.train.optim import build_adamw, param_groups


class _Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(4, 4)
        self.norm = nn.LayerNorm(4)
        self.gn = nn.GroupNorm(2, 4)
        self.emb = nn.Embedding(3, 4)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, 4))
        self.pos_embed = nn.Parameter(torch.zeros(1, 5, 4))
        self.conv = nn.Conv3d(4, 4, 3)
        self.frozen = nn.Linear(2, 2)
        self.frozen.requires_grad_(False)
        self.shared = self.lin  # the same parameters twice


def test_official_decays_everything_once():
    groups = param_groups(_Net(), 1e-3, exempt_norm_bias_embed=False)
    assert len(groups) == 1 and groups[0]["weight_decay"] == 1e-3
    names = groups[0]["names"]
    assert len(names) == len(set(names)) and not any(n.startswith("frozen") for n in names)
    assert len(groups[0]["params"]) == 11


def test_exempt_option_splits_as_documented():
    g = {x["weight_decay"]: set(x["names"]) for x in param_groups(_Net(), 1e-3, exempt_norm_bias_embed=True)}
    assert g[1e-3] == {"lin.weight", "conv.weight"}
    assert g[0.0] == {"lin.bias", "norm.weight", "norm.bias", "gn.weight", "gn.bias", "emb.weight", "mask_token",
                      "pos_embed", "conv.bias"}


def test_build_adamw_official_hyper_parameters():
    opt = build_adamw(_Net(), lr=2.5e-4)
    g = opt.param_groups[0]
    assert g["betas"] == (0.95, 0.99) and g["weight_decay"] == 1e-3 and g["lr"] == 2.5e-4
    assert isinstance(opt, torch.optim.AdamW)


def test_paper_train_preset_holds_the_official_numbers():
    from unim2ae.train.config import train_preset

    c = train_preset("paper")  # reference §7
    assert (c.lr, c.betas, c.weight_decay, c.exempt_norm_bias_embed) == (2.5e-4, (0.95, 0.99), 1e-3, False)
    assert (c.warmup_steps, c.warmup_ratio, c.min_lr_ratio, c.clip_grad_norm) == (1000, 0.1, 1e-7, 35.0)
    assert (c.epochs, c.batch_size, c.keep_last, c.log_interval, c.loss_scale_init) == (200, 2, 5, 50, 32.0)
