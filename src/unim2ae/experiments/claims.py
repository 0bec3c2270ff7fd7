"""Whether a claim's direction holds, computed from the rows of ``results.csv``.

A claim says ``better`` > ``worse`` on one metric at one label fraction. The two variants are paired by
fine-tuning seed (the same seed gives both the same data order and head initialisation), so the evidence
is the per-seed difference ``d_s = better_s - worse_s``:

- fewer than :data:`MIN_SEEDS` paired seeds: ``not enough seeds`` (one difference cannot tell a gain from noise);
- mean(d) > 0 and mean(d) > :data:`NOISE_SE` x standard error: ``holds``;
- otherwise ``does not hold at this scale`` (reversed, or within seed noise), with the numbers.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from unim2ae.experiments.tables import Claim

MIN_SEEDS = 2
NOISE_SE = 2.0  # the mean difference must exceed this many standard errors of the mean


@dataclass(frozen=True)
class Verdict:
    """Attributes:
        status: ``holds`` | ``does not hold`` | ``not enough seeds`` | ``not run``.
        diffs: the per-seed differences (seed order), in the metric's units.
        mean / std: of ``diffs`` (std with ddof 1; NaN below two seeds).
    """

    claim: Claim
    status: str
    diffs: tuple[float, ...]
    mean: float
    std: float
    detail: str

    @property
    def line(self) -> str:
        return f"{self.claim.text}: {self.detail}"


def _value(row: Mapping[str, object], metric: str) -> float:
    try:
        return float(row[metric])
    except (KeyError, TypeError, ValueError):
        return math.nan


def paired_differences(claim: Claim, rows: Iterable[Mapping[str, object]], task: str) -> tuple[float, ...]:
    """``better - worse`` on ``claim.metric`` for every seed that both variants have (finite), by seed."""
    by: dict[tuple[str, int], float] = {}
    for r in rows:
        if r.get("task") != task or abs(float(r.get("fraction", "nan")) - claim.fraction) > 1e-9:
            continue
        by[(str(r["variant"]), int(r["seed"]))] = _value(r, claim.metric)
    seeds = sorted({s for v, s in by if v == claim.better} & {s for v, s in by if v == claim.worse})
    diffs = [by[(claim.better, s)] - by[(claim.worse, s)] for s in seeds]
    return tuple(d for d in diffs if math.isfinite(d))


def judge(claim: Claim, rows: Iterable[Mapping[str, object]], task: str) -> Verdict:
    """The verdict on ``claim`` from ``results.csv`` rows (dicts with task, variant, fraction, seed, metrics)."""
    return judge_differences(claim, paired_differences(claim, list(rows), task), claim.metric)


def judge_differences(claim, diffs: tuple[float, ...], unit: str) -> Verdict:
    """The rule of this module on per-seed differences ``diffs`` (``unit`` names them in the text)."""
    n = len(diffs)
    if n == 0:
        return Verdict(claim, "not run", (), math.nan, math.nan, "not run (no paired results)")
    mean = sum(diffs) / n
    if n < MIN_SEEDS:
        return Verdict(claim, "not enough seeds", diffs, mean, math.nan,
                       f"not enough seeds ({mean:+.1f} {unit} over 1 seed; need >= {MIN_SEEDS})")
    std = math.sqrt(sum((d - mean) ** 2 for d in diffs) / (n - 1))
    se = std / math.sqrt(n)
    numbers = f"{mean:+.1f} \u00b1 {std:.1f} {unit} over {n} seeds"
    if mean > 0 and mean > NOISE_SE * se:
        return Verdict(claim, "holds", diffs, mean, std, f"holds, {numbers}")
    why = "reversed" if mean < 0 and -mean > NOISE_SE * se else "within seed noise"
    return Verdict(claim, "does not hold", diffs, mean, std, f"does not hold at this scale ({why}), {numbers}")
