"""Dataset statistics about feedback (evaluation side: reads true rewards through the scripted teacher)."""

from __future__ import annotations

import numpy as np

from clarify.configs import TeacherConfig
from clarify.data.dataset import OfflineDataset
from clarify.data.segments import SegmentIndex
from clarify.feedback.labels import Label
from clarify.feedback.queries import sample_queries
from clarify.feedback.teacher import ScriptedTeacher


def no_cop_share(dataset: OfflineDataset, skip_rate: float = 0.5, pairs: int = 2000, seed: int = 0) -> float:
    """Share of uniformly drawn pairs that the skip teacher at ``skip_rate`` answers no_cop."""
    index = SegmentIndex.of(dataset)
    rng = np.random.default_rng(seed)
    teacher = ScriptedTeacher(dataset, index, TeacherConfig(skip_rate=skip_rate), rng)
    return float((teacher.label(sample_queries(index, rng, pairs)) == Label.NO_COP).mean())
