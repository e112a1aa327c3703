"""Frames for a stored segment, by replaying its recorded simulator states."""

from __future__ import annotations

import numpy as np

from clarify.data.dataset import OfflineDataset
from clarify.errors import ClarifyError
from clarify.tasks.render import render_states


def render_segment(dataset: OfflineDataset, start: int, length: int, size: int = 128) -> np.ndarray:
    """``(length, size, size, 3)`` uint8 frames of ``dataset[start:start + length]``."""
    if dataset.qpos is None or dataset.qvel is None:
        raise ClarifyError(
            f"dataset of task {dataset.task} (source {dataset.source}) has no recorded simulator states "
            "(infos/qpos, infos/qvel), so its segments cannot be rendered"
        )
    if not 0 <= start and start + length <= len(dataset):
        raise ClarifyError(f"segment [{start}, {start + length}) lies outside the dataset ({len(dataset)} rows)")
    rows = slice(start, start + length)
    variation = None if dataset.variation is None else int(dataset.variation[start])
    return render_states(dataset.task, dataset.qpos[rows], dataset.qvel[rows], variation, size, seed=max(dataset.seed, 0))
