"""AdamW with explicit parameter groups.

The official config applies weight decay to *every* parameter (its ``_delete_=True`` drops the base
config's ``paramwise_cfg``), so that is the default here; ``exempt_norm_bias_embed=True`` gives the
usual MAE/timm grouping: no decay for biases, normalisation weights, embeddings, tokens and
relative-position tables. ``no_decay_keys`` exempts parameters by substring of their full name, as
mmcv's ``paramwise_cfg.custom_keys`` with ``decay_mult 0`` (the official segmentation configs:
``absolute_pos_embed``, ``relative_position_bias_table``).
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn

_NORMS = (nn.LayerNorm, nn.GroupNorm, nn.modules.batchnorm._BatchNorm, nn.modules.instancenorm._InstanceNorm)
# parameter-name endings that hold embeddings / learned tokens rather than weights of a map
_EMBED_SUFFIXES = ("token", "embed", "embedding", "pos_embed", "bias_table", "level_embed", "query_embed")


def is_no_decay(name: str, param: nn.Parameter, module: nn.Module) -> bool:
    """True for biases, norm weights, embeddings and learned tokens.

    Args:
        name: the parameter's name inside ``module`` (e.g. ``"bias"``, ``"mask_token"``).
        param: the parameter.
        module: the module that directly owns it.
    """
    if param.ndim <= 1 or name.endswith("bias"):
        return True
    if isinstance(module, (*_NORMS, nn.Embedding)):
        return True
    return any(name.endswith(s) for s in _EMBED_SUFFIXES)


def param_groups(
    model: nn.Module, weight_decay: float, exempt_norm_bias_embed: bool = False, no_decay_keys: Iterable[str] = ()
) -> list[dict]:
    """Split trainable parameters into a decay and (optionally) a no-decay group.

    A parameter goes to the no-decay group when ``exempt_norm_bias_embed`` and :func:`is_no_decay` say so, or
    when its full name (``"camera.layers.0.blocks.1.attn.relative_position_bias_table"``) contains one of
    ``no_decay_keys``.

    Returns a list of dicts for ``torch.optim.AdamW``; each group carries ``"names"`` (for logs and
    tests). Shared parameters appear once. Groups without parameters are left out.
    """
    keys = tuple(no_decay_keys)
    decay, no_decay, decay_names, no_decay_names = [], [], [], []
    seen: set[int] = set()
    for mod_name, module in model.named_modules():
        for p_name, p in module.named_parameters(recurse=False):
            if not p.requires_grad or id(p) in seen:
                continue
            seen.add(id(p))
            full = f"{mod_name}.{p_name}" if mod_name else p_name
            if (exempt_norm_bias_embed and is_no_decay(p_name, p, module)) or any(k in full for k in keys):
                no_decay.append(p)
                no_decay_names.append(full)
            else:
                decay.append(p)
                decay_names.append(full)
    groups = [
        {"params": decay, "weight_decay": weight_decay, "names": decay_names},
        {"params": no_decay, "weight_decay": 0.0, "names": no_decay_names},
    ]
    return [g for g in groups if g["params"]]


def build_adamw(
    model: nn.Module,
    lr: float,
    weight_decay: float = 1e-3,
    betas: Iterable[float] = (0.95, 0.99),
    eps: float = 1e-8,
    exempt_norm_bias_embed: bool = False,
    no_decay_keys: Iterable[str] = (),
) -> torch.optim.AdamW:
    """AdamW over :func:`param_groups` (official: lr 2.5e-4, betas (0.95, 0.99), wd 1e-3)."""
    groups = param_groups(model, weight_decay, exempt_norm_bias_embed, no_decay_keys)
    if not groups:
        raise ValueError("build_adamw: the model has no trainable parameters")
    b1, b2 = tuple(betas)
    return torch.optim.AdamW(groups, lr=lr, betas=(b1, b2), eps=eps, weight_decay=weight_decay)
