"""Fixed-length segments inside episodes, addressed by their start index in the dataset."""

from __future__ import annotations

import numpy as np

from clarify.errors import ClarifyError

DEFAULT_SEGMENT_LENGTH = 50
"""Segment length H of the paper's Table 9."""


class SegmentIndex:
    """All start indices ``t`` whose segment ``[t, t + H)`` lies inside one episode."""

    def __init__(self, episode_starts: np.ndarray, episode_lengths: np.ndarray, length: int = DEFAULT_SEGMENT_LENGTH):
        if length < 1:
            raise ClarifyError(f"segment length must be >= 1, got {length}")
        self.length = int(length)
        counts = np.maximum(episode_lengths - length + 1, 0)
        if counts.sum() == 0:
            raise ClarifyError(
                f"no episode is long enough for segments of length {length} "
                f"(longest episode: {int(episode_lengths.max())} steps)"
            )
        first = np.repeat(episode_starts, counts)
        offset = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        self.starts = (first + offset).astype(np.int64)

    @classmethod
    def of(cls, data, length: int = DEFAULT_SEGMENT_LENGTH) -> SegmentIndex:
        """Index for an ``OfflineDataset`` or ``TransitionView``."""
        return cls(data.episode_starts, data.episode_lengths, length)

    def __len__(self) -> int:
        return len(self.starts)

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` segment starts drawn uniformly (with replacement) from all valid starts."""
        return self.starts[rng.integers(len(self.starts), size=n)]

    def steps(self, starts: np.ndarray) -> np.ndarray:
        """Dataset row indices of each segment: shape ``starts.shape + (H,)``."""
        return np.asarray(starts)[..., None] + np.arange(self.length)

    def gather(self, array: np.ndarray, starts: np.ndarray) -> np.ndarray:
        """``array`` rows of each segment: shape ``starts.shape + (H,) + array.shape[1:]``."""
        return array[self.steps(starts)]

    def segment_sums(self, values: np.ndarray, starts: np.ndarray) -> np.ndarray:
        """Sum of per-step ``values`` over each segment, via a cumulative sum (no Python loop)."""
        csum = np.concatenate([[0.0], np.cumsum(values, dtype=np.float64)])
        starts = np.asarray(starts)
        return csum[starts + self.length] - csum[starts]
