"""Plain-text summaries for the terminal: one run's (``clarify train``, ``clarify status``) and one row per
task and method over seeds (``clarify demo``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def format_summary(summary: dict, root: Path | str) -> str:
    labels, reward, policy = summary["labels"], summary["reward"], summary["policy"]

    def num(x, fmt="{:.3f}"):
        return "-" if x is None or x != x else fmt.format(x)  # None or NaN

    unit = "%" if policy["metric"] == "success_rate" else ""
    return "\n".join(
        [
            f"run        {root}",
            f"task       {summary['task']}   method {summary['method']}   seed {summary['seed']}   "
            f"skip rate {summary['skip_rate']}",
            f"labels     {labels['total']} ({labels['clear']} clear, {labels['no_cop']} no_cop; "
            f"clarity ratio {num(labels['clarity_ratio'])})",
            f"reward     pair accuracy {num(reward['pair_accuracy'])}   "
            f"return Spearman {num(reward['return_spearman'])}",
            f"policy     {policy['metric']} (mean of last 5 evaluations) {num(policy['last5_mean'], '{:.1f}')}{unit}",
            f"time       {summary['wall_time_s']:.0f} s",
            f"figures    {Path(root) / 'figures'}",
        ]
    )


def _mean_std(values: list, digits: int = 3) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    mean = f"{np.mean(values):.{digits}f}"
    return mean if len(values) == 1 else f"{mean}±{np.std(values):.{digits}f}"


def format_table(summaries: list[dict]) -> str:
    """One row per (task, method): mean ± std over seeds of clarity, reward quality, success and wall time."""
    header = (f"{'task':<18}{'method':<9}{'seeds':>6}{'clarity ratio':>17}{'pair accuracy':>17}"
              f"{'return Spearman':>19}{'success %':>15}{'wall s':>9}")
    rows = [header, "-" * len(header)]
    for task, method in dict.fromkeys((s["task"], s["method"]) for s in summaries):
        group = [s for s in summaries if s["task"] == task and s["method"] == method]
        rows.append(
            f"{task:<18}{method:<9}{len(group):>6}"
            f"{_mean_std([s['labels']['clarity_ratio'] for s in group]):>17}"
            f"{_mean_std([s['reward']['pair_accuracy'] for s in group]):>17}"
            f"{_mean_std([s['reward']['return_spearman'] for s in group]):>19}"
            f"{_mean_std([s['policy']['last5_mean'] for s in group], 1):>15}"
            f"{np.mean([s['wall_time_s'] for s in group]):>9.0f}"
        )
    return "\n".join(rows)

