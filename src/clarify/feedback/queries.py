"""A query is a pair of segment start indices; pools of them are ``(n, 2)`` int64 arrays."""

from __future__ import annotations

import numpy as np

from clarify.data.segments import SegmentIndex
from clarify.errors import ClarifyError


def sample_queries(index: SegmentIndex, rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` queries with both segments drawn uniformly and independently; never the same segment twice."""
    if len(index) < 2:
        raise ClarifyError(f"need at least 2 distinct segments to form a query, the dataset has {len(index)}")
    starts = index.sample(rng, 2 * n).reshape(n, 2)
    same = starts[:, 0] == starts[:, 1]
    while same.any():
        starts[same, 1] = index.sample(rng, int(same.sum()))
        same = starts[:, 0] == starts[:, 1]
    return starts
