"""``OUT/results.csv`` (one row per fine-tuning run) and ``OUT/report.md`` (the paper's tables beside this run's,
one line per claim, the data-efficiency curve and the training curves as PNGs)."""

from __future__ import annotations

import csv
import dataclasses
import math
from collections.abc import Iterable, Sequence
from pathlib import Path

from unim2ae.experiments.budgets import Budget
from unim2ae.experiments.claims import judge, judge_differences
from unim2ae.experiments.tables import Claim, Row, Table
from unim2ae.experiments.variants import random_twin, variant

ID_COLUMNS = ("run", "task", "variant", "fraction", "seed", "pretrain_seed", "pretrain_steps", "finetune_steps",
              "finetune_s", "final_loss")


# ------------------------------------------------------------------------------------------- results.csv
def _number(text: str):
    try:
        v = float(text)
    except (TypeError, ValueError):
        return text
    return int(v) if v.is_integer() and "." not in text and "e" not in text.lower() else v


def read_results(path: Path) -> list[dict]:
    """Rows of ``results.csv`` with numbers parsed (``[]`` when the file does not exist)."""
    if not Path(path).is_file():
        return []
    with open(path, newline="") as f:
        return [{k: _number(v) for k, v in r.items()} for r in csv.DictReader(f)]


def write_results(path: Path, rows: Iterable[dict]) -> list[dict]:
    """Merge ``rows`` into ``results.csv`` (by ``run``; the new row wins) and write it; the merged rows. A row of a
    file written before ``pretrain_seed`` existed started from the variant's first pre-training (0)."""
    merged = {r["run"]: r for r in read_results(path)}
    merged.update({r["run"]: r for r in rows})
    merged = {k: {**r, "pretrain_seed": 0} if r.get("pretrain_seed", "") == "" else r for k, r in merged.items()}
    out = [merged[k] for k in sorted(merged)]
    metrics = sorted({k for r in out for k in r} - set(ID_COLUMNS), key=lambda k: (k.startswith("AP_"), k))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=[*ID_COLUMNS, *metrics], restval="")
        w.writeheader()
        w.writerows(out)
    return out


# ------------------------------------------------------------------------------------------- aggregation
def values(rows: Sequence[dict], task: str, variant_name: str, fraction: float, metric: str) -> list[float]:
    """The metric over seeds for one (task, variant, fraction), seed order; NaN-free."""
    sel = [r for r in rows if r["task"] == task and r["variant"] == variant_name
           and abs(float(r["fraction"]) - fraction) < 1e-9]
    vals = [float(r.get(metric, math.nan)) for r in sorted(sel, key=lambda r: int(r["seed"]))]
    return [v for v in vals if math.isfinite(v)]


def mean_std(vals: Sequence[float]) -> tuple[float, float]:
    if not vals:
        return math.nan, math.nan
    m = sum(vals) / len(vals)
    s = math.sqrt(sum((v - m) ** 2 for v in vals) / (len(vals) - 1)) if len(vals) > 1 else math.nan
    return m, s


def _cell(vals: Sequence[float]) -> str:
    m, s = mean_std(vals)
    if not vals:
        return "\u2014"
    return f"{m:.1f}" if len(vals) == 1 else f"{m:.1f} \u00b1 {s:.1f}"


def _metric_header(m: str) -> str:
    for prefix in ("AP_", "IoU_"):
        if m.startswith(prefix):
            return m[len(prefix):].replace("_", " ")
    return m


def render_table(table: Table, rows: Sequence[dict], budget: Budget) -> str:
    """One table in the paper's layout: the layout cells, then per metric ``ours / paper``, then seeds."""
    head = [*table.layout, *(f"{_metric_header(m)} (ours / paper)" for m in table.metrics), "seeds"]
    lines = [f"### {table.title}", "", table.note, "", "| " + " | ".join(head) + " |",
             "|" + "---|" * len(head)]
    for row in table.rows:
        lines.append("| " + " | ".join([*row.marks, *_row_cells(table, row, rows, budget)]) + " |")
    return "\n".join(lines)


def _row_cells(table: Table, row: Row, rows: Sequence[dict], budget: Budget) -> list[str]:
    paper = [f"{row.paper[m]:.1f}" if m in row.paper else "\u2014" for m in table.metrics]
    if row.not_applicable:
        return [f"n/a / {p}" for p in paper] + [f"n/a: {row.not_applicable}"]
    if not any(abs(row.fraction - f) < 1e-9 for f in budget.fractions):
        return [f"\u2014 / {p}" for p in paper] + ["not run at this budget"]
    ours = [values(rows, table.row_task(row), row.variant, row.fraction, m) for m in table.metrics]
    n = max((len(v) for v in ours), default=0)
    return [f"{_cell(v)} / {p}" for v, p in zip(ours, paper)] + [str(n)]


def claim_verdict(table: Table, claim: Claim, rows: Sequence[dict]):
    """The verdict on ``claim``; a claim across two tasks pairs the rows of ``better_task`` and ``worse_task`` by
    seed (each row keyed ``task/variant`` under one pseudo-task)."""
    better_task, worse_task = table.claim_tasks(claim)
    if better_task == worse_task:
        return judge(claim, rows, better_task)
    keyed = [{**r, "task": "*", "variant": f"{r['task']}/{r['variant']}"} for r in rows
             if r.get("task") in (better_task, worse_task)]
    paired = dataclasses.replace(claim, better=f"{better_task}/{claim.better}", worse=f"{worse_task}/{claim.worse}")
    return dataclasses.replace(judge(paired, keyed, "*"), claim=claim)


def claim_lines(table: Table, rows: Sequence[dict]) -> list[str]:
    return [f"- {claim_verdict(table, c, rows).line}" for c in table.claims]


def render_probes(probes: Sequence, budget: Budget) -> str:
    """The frozen-probe tables, one per target: held-out IoU per encoder and probe (mean ± std over probe seeds;
    the map target's is the mean over classes, with each class's IoU in a second table), and a claim line per
    pre-trained encoder and probe against the random encoder."""
    from unim2ae.experiments.probe import TARGETS

    parts = []
    for target in TARGETS:
        sel = [p for p in probes if getattr(p, "target", "objects") == target]
        if sel:
            parts.append(_render_probe_target(sel, budget, target))
    return "\n\n".join(parts)


_PROBE_TEXT = {
    "objects": ("BEV object occupancy", "which BEV cells lie inside a GT box (any class); IoU (%) of the cells"),
    "map": ("BEV map layers", "the six map-segmentation classes of each BEV cell (the rasters the segmentation "
            "runs learn, on the LiDAR grid; one output and class-balanced BCE per class); mean over the classes of "
            "the IoU (%) of the cells"),
    "camera_map": ("BEV map layers", "the six map-segmentation classes of each BEV cell (the rasters of the map "
                   "probe above, on the LiDAR grid); mean over the classes of the IoU (%) of the cells"),
}
_PROBE_ENCODER = {
    "objects": ("LiDAR", "The detector's LiDAR encoder, frozen; its BEV features"),
    "map": ("LiDAR", "The detector's LiDAR encoder, frozen; its BEV features"),
    "camera_map": ("camera", "The camera-only segmentation model's Swin, frozen; its out-stage image features "
                   "sampled on the ground (ego z = 0) under the centre of each LiDAR BEV cell and averaged over "
                   "the cameras that see it (zeros where none does; no learned view transform),"),
}


def _render_probe_target(probes: Sequence, budget: Budget, target: str) -> str:
    from unim2ae.data.segmentation.rasters import SEG_CLASSES
    from unim2ae.experiments.probe import PROBES

    names = list(dict.fromkeys(p.variant for p in probes))
    cfg = budget.probe
    what, scored = _PROBE_TEXT[target]
    encoder, described = _PROBE_ENCODER[target]
    lines = [f"### Frozen probe: {what} from the frozen {encoder} encoder", "",
             f"{described} standardised per channel (training-set "
             f"statistics); a probe trained for {cfg.steps} Adam steps (lr {cfg.lr}) on the "
             f"training keyframes predicts {scored} with "
             f"probability > {cfg.threshold} on the held-out keyframes (training-set IoU in brackets). Seeds are the "
             "probe's initialisation; the random encoder is the model's initialisation at seed 0. Feature rank: "
             "the effective rank of the raw held-out features (exp of the entropy of their normalised squared "
             "singular values; out of the encoder's channels).", "",
             "| encoder | " + " | ".join(f"{k} probe" for k in PROBES) + " | feature rank | seeds |",
             "|---|" + "---|" * len(PROBES) + "---|---|"]
    for name in names:
        cells = []
        for k in PROBES:
            sel = [p for p in probes if p.variant == name and p.probe == k]
            cells.append(f"{_cell([p.val_iou for p in sel])} ({mean_std([p.train_iou for p in sel])[0]:.1f})")
        seeds = len({p.seed for p in probes if p.variant == name})
        rank = next((p.feature_rank for p in probes if p.variant == name), math.nan)
        rank_cell = "—" if math.isnan(rank) else f"{rank:.2f}"
        lines.append(f"| {variant(name).label} | " + " | ".join(cells) + f" | {rank_cell} | {seeds} |")
    if target != "objects":
        lines += ["", "Held-out IoU (%) per class (mean over probe seeds; — where the held-out keyframes have none "
                  "and the probe predicts none):", "",
                  "| encoder | probe | " + " | ".join(SEG_CLASSES) + " |",
                  "|---|---|" + "---|" * len(SEG_CLASSES)]
        for name in names:
            for k in PROBES:
                sel = [p for p in probes if p.variant == name and p.probe == k and p.class_iou]
                cols = [mean_std([p.class_iou[c] for p in sel if not math.isnan(p.class_iou[c])])[0]
                        for c in range(len(SEG_CLASSES))]
                lines.append(f"| {variant(name).label} | {k} | "
                             + " | ".join("—" if math.isnan(v) else f"{v:.1f}" for v in cols) + " |")
    lines.append("")
    for name in (n for n in names if variant(n).pretrained and random_twin(variant(n)) in names):
        rand_name = random_twin(variant(name))  # the random encoder of the same shape
        for k in PROBES:
            ours = {p.seed: p.val_iou for p in probes if p.variant == name and p.probe == k}
            rand = {p.seed: p.val_iou for p in probes if p.variant == rand_name and p.probe == k}
            diffs = tuple(ours[s] - rand[s] for s in sorted(set(ours) & set(rand)))
            score = "IoU" if target == "objects" else "mIoU"
            what = "random encoder" if rand_name == "scratch" else "random encoder of its shape"
            text = f"{variant(name).label} > {what} ({k} probe, held-out {score})"
            lines.append(f"- {text}: {judge_differences(None, diffs, 'IoU').detail}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------- plots
def plot_data_efficiency(table: Table, rows: Sequence[dict], budget: Budget, path: Path) -> bool:
    """mAP and NDS against the label fraction, per variant (mean ± std over seeds), the paper's dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    drawn = False
    for ax, metric in zip(axes, ("mAP", "NDS")):
        for k, name in enumerate(dict.fromkeys(r.variant for r in table.rows)):
            rs = sorted((r for r in table.rows if r.variant == name), key=lambda r: r.fraction)
            xs, ms, ss = [], [], []
            for r in rs:
                m, s = mean_std(values(rows, table.task, name, r.fraction, metric))
                if math.isfinite(m):
                    xs.append(100 * r.fraction)
                    ms.append(m)
                    ss.append(0.0 if math.isnan(s) else s)
            color = f"C{k}"
            if xs:
                ax.errorbar(xs, ms, yerr=ss, marker="o", capsize=3, color=color, label=f"{variant(name).label}")
                drawn = True
            ax.plot([100 * r.fraction for r in rs], [r.paper.get(metric, math.nan) for r in rs], "--",
                    color=color, alpha=0.5, label=f"paper: {rs[0].marks[-1]}")
        ax.set_xlabel("labelled keyframes (%)")
        ax.set_ylabel(metric)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"data efficiency ({budget.name} budget, preset {budget.preset}); dashed: the paper")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return drawn


def plot_curves(runs: dict[str, list[dict]], path: Path, title: str) -> bool:
    """The training loss of each run (one line per run) against the step."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    for name, recs in runs.items():
        if recs:
            ax.plot([r["step"] for r in recs], [r["loss"] for r in recs], lw=1, marker="." if len(recs) < 5 else None,
                    label=name)
    ax.set_xlabel("step")
    ax.set_ylabel("training loss")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    if runs:
        ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return any(runs.values())


# ------------------------------------------------------------------------------------------- report.md
def write_report(out: Path, budget: Budget, tables: Sequence[Table], rows: Sequence[dict], *, data: str,
                 seeds: int, wall_s: float, curves: dict[str, dict[str, list[dict]]],
                 pending: Sequence[str] = (), probes: Sequence = (), pretrain_seeds: int = 1) -> Path:
    """``OUT/report.md`` with its PNGs; ``curves``: table or ``pretrain`` -> run -> step records."""
    out = Path(out)
    train_s = sum(float(r.get("finetune_s", 0) or 0) for r in rows)
    lines = [
        "# unim2ae reproduce: does pre-training help?", "",
        f"- budget: **{budget.name}** ({'; '.join(budget.notes)})",
        f"- preset: {budget.preset} (real preset {budget.base_preset}"
        + (f"; pre-training overrides {', '.join(budget.pretrain_overrides)}" if budget.pretrain_overrides else "")
        + (f"; fine-tuning overrides {', '.join(budget.finetune_overrides)}" if budget.finetune_overrides else "")
        + ")",
        *([f"- detection evaluated with the devkit's detection_cvpr_2019 config, every class range capped at "
           f"{budget.eval_class_range:g} m"] if budget.eval_class_range > 0 else []),
        f"- run lengths: pre-training {budget.pretrain_steps or 'preset'} steps; fine-tuning "
        + (f"{budget.finetune_steps} steps" if budget.finetune_steps else f"{budget.finetune_epochs or 'preset'} "
           "epochs over the kept keyframes")
        + "".join(f" ({task}: {steps} steps)" for task, steps in budget.task_finetune_steps)
        + f"; batch {budget.batch_size or 'preset'}",
        f"- data: {data}",
        f"- seeds: {seeds} fine-tuning seeds (0..{seeds - 1}, none selected); "
        + ("one pre-training per variant (the spread is the fine-tuning's only)" if pretrain_seeds == 1 else
           f"{pretrain_seeds} pre-trainings per variant (train.seed 0..{pretrain_seeds - 1}; fine-tuning seed k "
           f"starts from pre-training k mod {pretrain_seeds}, so the spread includes the pre-training's)"),
        f"- wall time of this invocation: {wall_s:.0f} s (runs found complete cost nothing here); fine-tuning "
        f"compute in results.csv: {train_s:.0f} s",
        "- numbers: percent (mAP, NDS, AP, TP errors, IoU x 100) on the held-out scenes, mean \u00b1 std over seeds; "
        "paper numbers are nuScenes val at the paper's scale, so only the directions compare.", "",
    ]
    if pending:
        lines += ["**Not complete yet** (run these, then rerun this command to report them):", "", "```",
                  *pending, "```", ""]
    for t in tables:
        lines += [render_table(t, rows, budget), "", "Claims (direction at this scale):", "", *claim_lines(t, rows), ""]
        if t.name == "data_efficiency":
            png = out / "data_efficiency.png"
            if plot_data_efficiency(t, rows, budget, png):
                lines += [f"![data efficiency]({png.name})", ""]
        png = out / f"curves_{t.name}.png"
        if plot_curves(curves.get(t.name, {}), png, f"fine-tuning loss, {t.name}"):
            lines += [f"![training curves, {t.name}]({png.name})", ""]
    if probes:
        lines += [render_probes(probes, budget), ""]
    png = out / "curves_pretrain.png"
    if plot_curves(curves.get("pretrain", {}), png, "pre-training loss"):
        lines += ["### Pre-training", "", f"![pre-training curves]({png.name})", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
