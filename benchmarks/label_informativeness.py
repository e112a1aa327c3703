"""Where in the dataset's return distribution each run's answered (clear) labels lie: the measurement
behind docs/clarity.md section 5 ("clear is not informative").

    python benchmarks/label_informativeness.py results/table-cpu/dial-turn --dataset DATA.h5 [--json]

For every run directory below ROOT (a folder with ``config.json`` and ``labels.npz``) whose task is
the dataset's, it prints, over the labels the teacher answered FIRST or SECOND:

- ``gap_sd``: the median |true return difference| of the pair, in standard deviations of the
  dataset's segment returns (small = a fine distinction, near the teacher's skip threshold);
- ``better_pct`` / ``worse_pct``: the median percentile of the better / worse segment's true return
  among all of the dataset's segments (a worse segment in the upper half = a comparison among good
  behaviour, the part of the reward that ranks near-successful policies).

True returns are read here only, for evaluation; nothing goes back to a run.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from clarify.data import load_dataset
from clarify.data.segments import SegmentIndex
from clarify.feedback.buffer import load_labels
from clarify.feedback.labels import Label
from clarify.runs import read_json


def label_positions(labels: dict[str, np.ndarray], segments: SegmentIndex, rewards: np.ndarray,
                    sorted_returns: np.ndarray) -> dict | None:
    """The three medians above for one run's ``labels.npz`` arrays (None when nothing was answered).
    ``sorted_returns``: every segment's true return, sorted."""
    clear = np.isin(labels["label"], (Label.FIRST, Label.SECOND))
    if not clear.any():
        return None  # iql-gt asks nothing
    first = segments.segment_sums(rewards, labels["start0"][clear])
    second = segments.segment_sums(rewards, labels["start1"][clear])
    better, worse = np.maximum(first, second), np.minimum(first, second)

    def percentile(values: np.ndarray) -> np.ndarray:
        return np.searchsorted(sorted_returns, values) / len(sorted_returns)

    return {
        "clear": int(clear.sum()),
        "gap_sd": float(np.median(better - worse) / sorted_returns.std()),
        "better_pct": float(np.median(percentile(better))),
        "worse_pct": float(np.median(percentile(worse))),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("root", help="a folder holding run directories (a sweep, results/...)")
    parser.add_argument("--dataset", required=True, help="the dataset the runs labelled")
    parser.add_argument("--json", action="store_true", help="one JSON object per run")
    args = parser.parse_args()

    dataset = load_dataset(args.dataset)
    rewards = dataset.rewards.astype(np.float64)
    by_length: dict[int, tuple[SegmentIndex, np.ndarray]] = {}  # segments and their sorted returns, once a length
    rows = []
    for labels_file in sorted(Path(args.root).rglob("labels.npz")):
        run = labels_file.parent
        config = read_json(run / "config.json")
        if config.get("task") != dataset.task:
            continue
        length = int(config.get("segment_length", 50))
        if length not in by_length:
            segments = SegmentIndex.of(dataset, length)
            by_length[length] = segments, np.sort(segments.segment_sums(rewards, segments.starts))
        labels = load_labels(labels_file)
        segments, sorted_returns = by_length[length]
        positions = label_positions(labels, segments, rewards, sorted_returns)
        if positions is not None:
            rows.append({"run": str(run), "method": config.get("method"), "seed": config.get("seed"), **positions})
    for row in rows:
        if args.json:
            print(json.dumps(row))
        else:
            print(f"{row['method']:>8} seed {row['seed']}: {row['clear']:3d} clear, gap {row['gap_sd']:.2f} sd, "
                  f"better segment at {row['better_pct']:.2f}, worse at {row['worse_pct']:.2f}  ({row['run']})")
    if not rows:
        raise SystemExit(f"no run of task {dataset.task} with labels.npz under {args.root}")


if __name__ == "__main__":
    main()
