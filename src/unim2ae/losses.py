"""The one place loss terms are weighted and summed.

Each branch computes its terms as pure functions returning ``{name: scalar}`` (fp32); the model
passes them here with the weights of the terms it expects. A term without a weight, or a weight
without a term, is an error (the official code's ``.get(key, 0)`` silently dropped misspelt losses).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch


def weighted_sum(terms: Mapping[str, torch.Tensor], weights: Mapping[str, float]) -> torch.Tensor:
    """``sum_k weights[k] * terms[k]`` in fp32; the two key sets must be identical.

    Args:
        terms: named scalar tensors. weights: the same names -> float.
    Raises:
        KeyError naming the unknown / missing terms; ValueError for a non-scalar or non-finite weight.
    """
    unknown = sorted(set(terms) - set(weights))
    missing = sorted(set(weights) - set(terms))
    if unknown or missing:
        raise KeyError(f"weighted_sum: terms without a weight {unknown}, weights without a term {missing}; "
                       f"weights know {sorted(weights)}")
    if not terms:
        raise ValueError("weighted_sum: no loss terms")
    total = None
    for name in sorted(terms):
        t, w = terms[name], float(weights[name])
        if t.dim() != 0:
            raise ValueError(f"weighted_sum: term {name!r} is not a scalar (shape {tuple(t.shape)})")
        if not math.isfinite(w):
            raise ValueError(f"weighted_sum: weight of {name!r} is {w}")
        part = t.float() * w
        total = part if total is None else total + part
    return total
