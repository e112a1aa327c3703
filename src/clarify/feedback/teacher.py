"""Scripted teachers: the paper's skip teacher (Section 5.1) plus the B-Pref noise family.

The teacher is the only part of the learning loop that reads true rewards.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from clarify.data.dataset import OfflineDataset
from clarify.data.segments import SegmentIndex
from clarify.errors import ClarifyError
from clarify.feedback.queries import FIRST, NO_COP, SECOND

EQUAL = 3
"""Label of B-Pref's "equally preferable" answer (only with ``equal_threshold > 0``); trained as 0.5/0.5."""


class Teacher(Protocol):
    """Anything that answers queries: ``label(queries)`` maps an ``(n, 2)`` array of starts to ``(n,)`` int8."""

    def label(self, queries: np.ndarray) -> np.ndarray: ...


@dataclass
class TeacherConfig:
    """Scripted teacher settings; every noise model is off by default."""

    skip_rate: float = 0.5
    """epsilon: answer no_cop when |R0 - R1| < epsilon * H * r_avg (paper Eq. in Section 5.1)."""
    rationality: float | None = None
    """Boltzmann beta: P(second) = sigmoid(beta * (R1 - R0)); None = always the better segment."""
    myopic_discount: float = 1.0
    """gamma: weight reward t steps before the segment's end by gamma**t when comparing."""
    mistake_prob: float = 0.0
    """Probability of flipping a clear answer."""
    equal_threshold: float = 0.0
    """Answer "equal" (label 3) when |R0 - R1| < equal_threshold * H * r_avg and the query was not skipped."""

    def validate(self) -> None:
        if not 0.0 <= self.skip_rate:
            raise ClarifyError(f"skip rate must be >= 0, got {self.skip_rate}")
        if self.rationality is not None and not self.rationality > 0:
            raise ClarifyError(f"rationality must be > 0, got {self.rationality}")
        if not 0.0 < self.myopic_discount <= 1.0:
            raise ClarifyError(f"myopic discount must be in (0, 1], got {self.myopic_discount}")
        if not 0.0 <= self.mistake_prob <= 1.0:
            raise ClarifyError(f"mistake probability must be in [0, 1], got {self.mistake_prob}")
        if self.equal_threshold < 0:
            raise ClarifyError(f"equal threshold must be >= 0, got {self.equal_threshold}")


class ScriptedTeacher:
    """Labels queries from the sum of true rewards over each segment."""

    def __init__(
        self,
        dataset: OfflineDataset,
        segments: SegmentIndex,
        config: TeacherConfig | None = None,
        rng: np.random.Generator | None = None,
        r_avg: float | None = None,
    ):
        self.config = config or TeacherConfig()
        self.config.validate()
        self._rewards = dataset.rewards.astype(np.float64)
        self._segments = segments
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self.r_avg = dataset.r_avg if r_avg is None else float(r_avg)

    @property
    def skip_threshold(self) -> float:
        return self.config.skip_rate * self._segments.length * self.r_avg

    def segment_returns(self, starts: np.ndarray) -> np.ndarray:
        """True return of each segment (the teacher's private knowledge)."""
        return self._segments.segment_sums(self._rewards, starts)

    def label(self, queries: np.ndarray) -> np.ndarray:
        queries = np.asarray(queries, dtype=np.int64).reshape(-1, 2)
        cfg = self.config
        h = self._segments.length
        returns = self.segment_returns(queries.ravel()).reshape(-1, 2)
        gap = np.abs(returns[:, 0] - returns[:, 1])
        skipped = gap < self.skip_threshold
        equal = ~skipped & (gap < cfg.equal_threshold * h * self.r_avg)

        if cfg.myopic_discount < 1.0:
            weights = cfg.myopic_discount ** np.arange(h - 1, -1, -1, dtype=np.float64)
            seg = self._rewards[self._segments.steps(queries)]  # (n, 2, H)
            returns = seg @ weights
        diff = returns[:, 1] - returns[:, 0]
        if cfg.rationality is None:
            second = diff > 0
        else:
            p_second = 1.0 / (1.0 + np.exp(-np.clip(cfg.rationality * diff, -500, 500)))
            second = self._rng.random(len(diff)) < p_second
        if cfg.mistake_prob > 0:
            second ^= self._rng.random(len(diff)) < cfg.mistake_prob

        labels = np.where(second, SECOND, FIRST).astype(np.int8)
        labels[equal] = EQUAL
        labels[skipped] = NO_COP
        return labels
