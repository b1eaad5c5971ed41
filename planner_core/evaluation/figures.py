"""Pictures of an evaluation's results folder: which failures end each model's scenes, and how
long a scene takes each model. `write_figures(out_dir, models, rows)` writes `failures.png` and
`wall_times.png` beside report.md, which shows them."""

from __future__ import annotations

import collections
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

FAILURES_PNG = "failures.png"
WALL_TIMES_PNG = "wall_times.png"
VARIANT_TITLES = {"nominal": "from the logged start", "ood": "out of distribution (perturbed start)"}


class ResultRow(Protocol):  # planner_core.evaluation.evaluate.Row
    model: str
    variant: str
    evaluated: bool
    passed: bool
    fail_reasons: str
    wall_s: float


def first_failure_counts(rows: Sequence[ResultRow], model: str, variant: str) -> collections.Counter[str]:
    """How many of `model`'s failed scenes in `variant` each reason ended first (a scene counts
    once, by the first failure it had: the reason that decided it)."""
    return collections.Counter(r.fail_reasons.split(";")[0] for r in rows
                               if r.model == model and r.variant == variant and r.evaluated and not r.passed)


def _failures_figure(models: Sequence[str], rows: Sequence[ResultRow], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    variants = [v for v in VARIANT_TITLES if any(r.variant == v for r in rows)]
    reasons = sorted({reason for v in variants for m in models for reason in first_failure_counts(rows, m, v)})
    colours = {reason: plt.get_cmap("tab10")(i % 10) for i, reason in enumerate(reasons)}
    fig, axes = plt.subplots(1, len(variants), figsize=(5.5 * len(variants), 0.5 * len(models) + 2.2), squeeze=False,
                             sharey=True)
    for ax, variant in zip(axes[0], variants):
        for y, model in enumerate(models):
            counts = first_failure_counts(rows, model, variant)
            evaluated = sum(r.model == model and r.variant == variant and r.evaluated for r in rows)
            left = 0
            for reason in reasons:
                n = counts.get(reason, 0)
                if n:
                    ax.barh(y, n, left=left, color=colours[reason], label=reason)
                    left += n
            ax.text(left, y, f" {left}/{evaluated}", va="center", fontsize=8)
        ax.set_yticks(range(len(models)), models)
        ax.invert_yaxis()
        ax.set_xlabel("failed scenes, by the failure that came first")
        ax.set_title(VARIANT_TITLES[variant], fontsize=10)
        ax.margins(x=0.15)
    handles = {label: h for ax in axes[0] for h, label in zip(*ax.get_legend_handles_labels())}
    if handles:
        fig.legend(handles.values(), handles.keys(), loc="lower center", ncol=min(len(handles), 4), fontsize=8,
                   frameon=False)
    fig.tight_layout(rect=(0, 0.12 if handles else 0, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _wall_times_figure(models: Sequence[str], rows: Sequence[ResultRow], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    times = [[r.wall_s for r in rows if r.model == m and r.evaluated] for m in models]
    shown = [(m, t) for m, t in zip(models, times) if t]
    fig, ax = plt.subplots(figsize=(1.1 * len(shown) + 2.5, 3.2))
    if shown:
        ax.boxplot([t for _, t in shown], showfliers=True, flierprops={"markersize": 2})
        ax.set_xticks(range(1, len(shown) + 1), [m for m, _ in shown])
    ax.set_ylabel("wall time per scene, s")
    ax.set_title("one scene, one model (every variant)", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_figures(out_dir: Path, models: Sequence[str], rows: Sequence[ResultRow]) -> tuple[Path, Path]:
    """failures.png and wall_times.png in out_dir (replaced through a temporary file each)."""
    paths = (out_dir / FAILURES_PNG, out_dir / WALL_TIMES_PNG)
    for draw, path in zip((_failures_figure, _wall_times_figure), paths):
        partial = path.with_name(path.stem + ".partial.png")
        draw(models, rows, partial)
        partial.replace(path)
    return paths
