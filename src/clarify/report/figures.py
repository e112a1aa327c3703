"""Figures over many runs, from each run's ``metrics.jsonl`` and ``summary.json``: learning curves and clarity
per round for ``clarify report``, the bar chart of ``clarify demo``; and the plotting helpers every figure
shares (``run_figures`` draws one run's)."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np

from clarify.errors import ClarifyError
from clarify.report.records import RunRecord, asks_queries, method_order, row_label, table_budget, task_order
from clarify.runs import RunDir, atomic_write


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path, plt) -> Path:
    try:
        # "tight" keeps a legend placed beside the axes inside the image
        atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, bbox_inches="tight"))
    finally:
        plt.close(fig)
    return path


def has_fields(record: dict, *keys: str) -> bool:
    return all(record.get(key) is not None for key in keys)


def plot_comparison(summaries: list[dict], path: Path, title: str = "") -> Path:
    """Bars (mean ± std over seeds) of clarity ratio, pair accuracy and success rate per method."""
    plt = pyplot()
    methods = list(dict.fromkeys(s["method"] for s in summaries))
    panels = [
        ("clarity ratio", lambda s: s["labels"]["clarity_ratio"]),
        ("held-out pair accuracy", lambda s: s["reward"]["pair_accuracy"]),
        ("success rate (%)", lambda s: s["policy"]["last5_mean"]),
    ]
    fig, axes = plt.subplots(1, len(panels), figsize=(11, 3.2))
    for ax, (name, get) in zip(axes, panels):
        values = [[get(s) for s in summaries if s["method"] == m and get(s) is not None] for m in methods]
        ax.bar(methods, [np.mean(v) if v else 0 for v in values],
               yerr=[np.std(v) if len(v) > 1 else 0 for v in values], capsize=4,
               color=[f"C{i}" for i in range(len(methods))])
        ax.set_title(name)
    fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, Path(path), plt)


def _curves(records: list[RunRecord]) -> dict[str, list[tuple[list, list]]]:
    """Per run: the policy's evaluation curve and the per-round batch clarity, from metrics.jsonl."""
    out: dict[str, list[tuple[list, list]]] = {"policy": [], "clarity": []}
    for record in records:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                events = RunDir(record.path).read_metrics()
            except ClarifyError:
                continue
        evals = [e for e in events if e.get("event") == "eval" and has_fields(e, "step", "score")]
        rounds = [e for e in events
                  if e.get("event") == "round" and has_fields(e, "labels_total", "batch_clarity_ratio")]
        out["policy"].append(([e["step"] for e in evals], [e["score"] for e in evals]))
        out["clarity"].append(([e["labels_total"] for e in rounds], [e["batch_clarity_ratio"] for e in rounds]))
    return out


def line_colours(runs: list[RunRecord]) -> dict[tuple[str, str], str]:
    """One colour per (method, variant) over every task, so a method keeps its colour from panel to panel
    whichever methods a task lacks."""
    lines = sorted({(r.method, r.variant) for r in runs}, key=lambda mv: (method_order(mv[0]), mv[1]))
    return {mv: f"C{i % 10}" for i, mv in enumerate(lines)}


def plot_sweep(records: list[RunRecord], folder: Path) -> list[Path]:
    """Learning curves and clarity per round: one figure per skip rate, a panel per task, a line per method
    (mean over finished seeds, shaded ± std), at the budget Table 1 shows."""
    finished = [r for r in records if r.status == "finished"]
    if not finished:
        return []
    plt = pyplot()
    written = []
    tasks = [t for _, t in sorted({task_order(r.task) for r in finished})]
    budgets = {t: table_budget(finished, t) for t in tasks}
    for skip in sorted({r.skip_rate for r in finished if not math.isnan(r.skip_rate)}):
        runs = [r for r in finished if r.budget == budgets[r.task]
                and (r.skip_rate == skip or not asks_queries(r.method, records))]
        colours = line_colours(runs)
        groups: dict[tuple[str, tuple[str, str]], list[RunRecord]] = {}
        for r in runs:
            groups.setdefault((r.task, (r.method, r.variant)), []).append(r)
        curves_of = {key: _curves(group) for key, group in groups.items()}  # each metrics.jsonl read once
        figures = (("policy", "score", "learning_curves"), ("clarity", "batch clarity ratio", "clarity_per_round"))
        for kind, ylabel, name in figures:
            fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.2), squeeze=False)
            drawn = False
            for ax, task in zip(axes[0], tasks):
                for mv in colours:
                    if (task, mv) not in curves_of:
                        continue
                    points: dict[float, list[float]] = {}
                    for xs, ys in curves_of[task, mv][kind]:
                        for x, y in zip(xs, ys):
                            points.setdefault(x, []).append(y)
                    if not points:
                        continue
                    x = np.array(sorted(points))
                    mean = np.array([np.mean(points[v]) for v in x])
                    std = np.array([np.std(points[v]) for v in x])
                    ax.plot(x, mean, "o-", ms=3, color=colours[mv], label=row_label(*mv))
                    ax.fill_between(x, mean - std, mean + std, color=colours[mv], alpha=0.2)
                    drawn = True
                ax.set(title=task, xlabel="IQL updates" if kind == "policy" else "labels", ylabel=ylabel)
                if kind == "clarity":
                    ax.set_ylim(0, 1.02)
            fig.suptitle(f"skip rate {skip:g}")
            fig.tight_layout()
            # one legend beside the panels: inside an axes, a variant's long label covers the curves
            labels: dict[str, object] = {}
            for ax in axes[0]:
                for handle, label in zip(*ax.get_legend_handles_labels()):
                    labels.setdefault(label, handle)
            if labels:
                fig.legend(list(labels.values()), list(labels), loc="upper left", bbox_to_anchor=(1.0, 0.92),
                           fontsize=7, frameon=False)
            if drawn:
                written.append(save_figure(fig, folder / f"{name}_eps{skip:g}.png", plt))
            else:
                plt.close(fig)
    return written

