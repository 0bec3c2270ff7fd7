"""Key-mapping tables for foreign (official) checkpoints: module-prefix rules, the mapping engine and its report.

A :class:`KeyRule` pairs one official module prefix with one of ours, e.g.
``encoders.lidar.voxel_encoder.vfe_layers.{i}.linear`` -> ``lidar.vfe.vfe_layers.{i}.0``, and names the tensors that
module holds (``weight``; a BatchNorm's five). ``{name}`` fields match a non-negative integer and are carried over to
our side, optionally through ``fields`` (index arithmetic, e.g. a flat ``nn.Sequential`` index ``n`` becomes our
``(n // 3, n % 3)``). An official key matches a rule when its prefix matches the template exactly and the rest of the
key is one of the rule's tensor names; a key that matches no rule, or two, is never guessed at.

Axis names in value transforms: ``O`` output rows of a layer, ``I`` its inputs.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import torch

# the tensors a module of each kind holds (state_dict names relative to the module)
LINEAR = ("weight", "bias")
WEIGHT_ONLY = ("weight",)
NORM = ("weight", "bias")  # LayerNorm / GroupNorm
BATCHNORM = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
MULTIHEAD_ATTENTION = ("in_proj_weight", "in_proj_bias", "out_proj.weight", "out_proj.bias")

_FIELD = re.compile(r"\{([a-z_][a-z0-9_]*)\}")

Transform = Callable[[str, torch.Tensor], torch.Tensor]


class InteropError(ValueError):
    """A foreign checkpoint does not fit: a shape mismatch (naming both keys), an ambiguous key, a bad file."""


@dataclass(frozen=True)
class KeyRule:
    """One official module -> one of ours.

    Attributes:
        official: official module prefix, ``{field}`` = an integer (e.g. ``decoder.backbone.blocks.{i}.{n}``).
        ours: our module prefix with the same (or ``fields``-derived) fields; None = the tensors are deliberately
            not transferred (``note`` says why; they are reported as ignored).
        tensors: the tensor names inside the module that this rule maps.
        fields: official fields -> our fields, or None when this rule does not apply to those indices.
        transform: ``(tensor name, official value) -> our value`` (None: copied as is).
        note: what ``transform`` does, or why the tensors are ignored; shown in the report.
    """

    official: str
    ours: str | None
    tensors: tuple[str, ...]
    fields: Callable[[dict[str, int]], dict[str, int] | None] | None = None
    transform: Transform | None = None
    note: str = ""

    def __post_init__(self) -> None:
        if self.ours is None and not self.note:
            raise ValueError(f"KeyRule {self.official}: an ignore rule needs a note saying why")
        if self.transform is not None and not self.note:
            raise ValueError(f"KeyRule {self.official}: a transform needs a note saying what it does")
        pattern = "".join(
            f"(?P<{part}>\\d+)" if i % 2 else re.escape(part) for i, part in enumerate(_FIELD.split(self.official))
        )
        object.__setattr__(self, "_regex", re.compile(pattern))

    def match(self, key: str) -> tuple[str | None, str] | None:
        """``key`` -> (our key or None for an ignore rule, tensor name), or None when the rule does not apply."""
        for tensor in self.tensors:
            if not key.endswith("." + tensor):
                continue
            m = self._regex.fullmatch(key[: -len(tensor) - 1])  # type: ignore[attr-defined]
            if m is None:
                continue
            fields = {k: int(v) for k, v in m.groupdict().items()}
            if self.fields is not None:
                derived = self.fields(fields)
                if derived is None:
                    continue
                fields = derived
            return (None if self.ours is None else f"{self.ours.format(**fields)}.{tensor}"), tensor
        return None


@dataclass(frozen=True)
class InteropReport:
    """What a mapping did. Every official key is in exactly one of ``mapped``, ``ignored``, ``unmapped``.

    Attributes:
        source: the file (or ``<state_dict>``); layout: which official layout was read.
        mapped: ``(official key, our key)`` pairs, sorted by our key.
        transformed: ``(our key, what was done to the value)`` for every value that is not a plain copy.
        ignored: ``(official key, why)`` for tensors deliberately not transferred (e.g. derived index buffers).
        unmapped: official keys with no place in our model (no rule, or the rule's target is not in the model).
        missing: our keys that no official tensor fills (they keep their initialisation).
    """

    source: str
    layout: str
    mapped: tuple[tuple[str, str], ...]
    transformed: tuple[tuple[str, str], ...] = ()
    ignored: tuple[tuple[str, str], ...] = ()
    unmapped: tuple[str, ...] = ()
    missing: tuple[str, ...] = ()

    def summary(self) -> str:
        def head(keys) -> str:
            keys = list(keys)
            return ", ".join(keys[:6]) + (", …" if len(keys) > 6 else "") if keys else "-"

        lines = [f"{self.layout} {self.source}: {len(self.mapped)} tensors mapped"]
        lines += [f"  transformed {k}: {why}" for k, why in self.transformed]
        lines.append(f"  ignored ({len(self.ignored)}): {head(k for k, _ in self.ignored)}")
        lines.append(f"  unmapped official keys ({len(self.unmapped)}): {head(self.unmapped)}")
        lines.append(f"  missing in the source ({len(self.missing)}): {head(self.missing)}")
        return "\n".join(lines)

    def to_json(self) -> str:
        return json.dumps({
            "source": self.source, "layout": self.layout, "mapped": [list(p) for p in self.mapped],
            "transformed": [list(p) for p in self.transformed], "ignored": [list(p) for p in self.ignored],
            "unmapped": list(self.unmapped), "missing": list(self.missing),
        }, indent=1)


@dataclass(frozen=True)
class RuleMapping:
    """Result of :func:`apply_rules` (before the comparison with a model)."""

    tensors: dict[str, torch.Tensor]
    sources: dict[str, str]  # our key -> official key
    transformed: dict[str, str]  # our key -> note
    ignored: dict[str, str]  # official key -> note
    unmatched: tuple[str, ...]  # official keys no rule matched


def apply_rules(state_dict: Mapping[str, torch.Tensor], rules: tuple[KeyRule, ...]) -> RuleMapping:
    """Map every official key through exactly one rule.

    Raises:
        InteropError: a key matches two rules, or two official keys land on one of ours.
    """
    tensors: dict[str, torch.Tensor] = {}
    sources: dict[str, str] = {}
    transformed: dict[str, str] = {}
    ignored: dict[str, str] = {}
    unmatched: list[str] = []
    for key, value in state_dict.items():
        hits = [(rule, hit) for rule in rules if (hit := rule.match(key)) is not None]
        if len(hits) > 1:
            raise InteropError(f"official key {key} matches {len(hits)} rules: {[r.official for r, _ in hits]}")
        if not hits:
            unmatched.append(key)
            continue
        rule, (ours, tensor) = hits[0]
        if ours is None:
            ignored[key] = rule.note
            continue
        if ours in sources:
            raise InteropError(f"official keys {sources[ours]} and {key} both map to {ours}")
        if rule.transform is not None:
            value = rule.transform(tensor, value)
            transformed[ours] = rule.note
        tensors[ours], sources[ours] = value, key
    return RuleMapping(tensors, sources, transformed, ignored, tuple(unmatched))


def check_shapes(mapping: RuleMapping, own: Mapping[str, torch.Tensor], source: str) -> None:
    """Raise :class:`InteropError` naming both keys when a mapped tensor's shape differs from ours."""
    bad = [
        f"official {mapping.sources[k]} {tuple(v.shape)} -> ours {k} {tuple(own[k].shape)}"
        for k, v in mapping.tensors.items()
        if k in own and tuple(v.shape) != tuple(own[k].shape)
    ]
    if bad:
        raise InteropError(f"{source}: {len(bad)} tensors do not fit the model (another config or model?): "
                           + "; ".join(bad[:5]))


def report_against(mapping: RuleMapping, own: Mapping[str, torch.Tensor] | None, source: str, layout: str,
                   expected_missing: tuple[str, ...] = ()) -> tuple[dict[str, torch.Tensor], InteropReport]:
    """Keep the mapped tensors our model has (all of them when ``own`` is None) and build the report.

    ``missing`` = our keys without a source (with a model), else ``expected_missing`` (what the layout never has).
    """
    if own is None:
        kept = dict(mapping.tensors)
        unmapped = mapping.unmatched
        missing = expected_missing
    else:
        check_shapes(mapping, own, source)
        kept = {k: v for k, v in mapping.tensors.items() if k in own}
        unmapped = tuple(list(mapping.unmatched) + [mapping.sources[k] for k in mapping.tensors if k not in own])
        missing = tuple(k for k in own if k not in kept)
    report = InteropReport(
        source=source,
        layout=layout,
        mapped=tuple(sorted(((mapping.sources[k], k) for k in kept), key=lambda pair: pair[1])),
        transformed=tuple(sorted((k, n) for k, n in mapping.transformed.items() if k in kept)),
        ignored=tuple(sorted(mapping.ignored.items())),
        unmapped=tuple(sorted(unmapped)),
        missing=tuple(sorted(missing)),
    )
    return kept, report
