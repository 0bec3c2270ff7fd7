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
