"""Scripted teachers: the paper's skip teacher (Section 5.1) plus the B-Pref noise family.

Two skip rules answer no_cop (``TeacherConfig.skip_rule``), both against epsilon * H * r_avg:
``gap``, the CLARIFY paper's, skips pairs whose returns are too close to tell apart (in B-Pref's
terms its *equal* criterion answered as no_cop); ``bpref``, B-Pref's own skip, skips pairs where
neither segment shows progress, max(R0, R1) <= epsilon * H * r_avg (NOTES.md, "B-Pref's teacher").
The teacher is the only part of the learning loop that reads true rewards.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from clarify.configs import TeacherConfig
from clarify.data.dataset import OfflineDataset
from clarify.data.segments import SegmentIndex
from clarify.feedback.labels import Label


class Teacher(Protocol):
    """Anything that answers queries: ``label(queries)`` maps an ``(n, 2)`` array of starts to ``(n,)`` int8."""

    def label(self, queries: np.ndarray) -> np.ndarray: ...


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

        self._rewards = dataset.rewards.astype(np.float64)
        self._segments = segments
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self.r_avg = dataset.r_avg if r_avg is None else float(r_avg)

    @property
    def skip_threshold(self) -> float:
        """epsilon * H * r_avg: the scale both skip rules compare with (Section 5.1; B-Pref's margin)."""
        return self.config.skip_rate * self._segments.length * self.r_avg

    def transition_rewards(self) -> np.ndarray:
        """The true per-transition reward (only the upper-bound method ``iql-gt`` is handed it)."""
        return self._rewards

    def segment_returns(self, starts: np.ndarray) -> np.ndarray:
        """True return of each segment (the teacher's private knowledge)."""
        return self._segments.segment_sums(self._rewards, starts)

    def label(self, queries: np.ndarray) -> np.ndarray:
        queries = np.asarray(queries, dtype=np.int64).reshape(-1, 2)
        cfg = self.config
        h = self._segments.length
        returns = self.segment_returns(queries.ravel()).reshape(-1, 2)
        gap = np.abs(returns[:, 0] - returns[:, 1])
        if cfg.skip_rule == "gap":  # the CLARIFY paper: too close to tell apart
            skipped = gap < self.skip_threshold
        else:  # B-Pref: neither segment shows progress (B-Pref drops the query; here it is answered no_cop)
            skipped = returns.max(axis=1) <= self.skip_threshold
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

        labels = np.where(second, Label.SECOND, Label.FIRST).astype(np.int8)
        labels[equal] = Label.EQUAL
        labels[skipped] = Label.NO_COP
        return labels
