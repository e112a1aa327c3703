"""The ``iql-gt`` upper bound's "reward model": the true reward, handed over by the scripted teacher.

It lives beside the teacher because it is the teacher's private knowledge; no other method's
learner ever sees it.
"""

from __future__ import annotations

import numpy as np

from clarify.errors import ClarifyError
from clarify.feedback.teacher import ScriptedTeacher


class GroundTruthReward:
    ensemble_size = 1
    trains_every_round = True

    def __init__(self, teacher: ScriptedTeacher):
        self._teacher = teacher

    def train(self, queries: np.ndarray, labels: np.ndarray) -> dict[str, float]:
        return {}

    def predict_segment_returns(self, starts: np.ndarray) -> np.ndarray:
        return self._teacher.segment_returns(starts)

    def disagreement(self, queries: np.ndarray) -> np.ndarray:
        raise ClarifyError("the true reward has no ensemble disagreement")

    def relabel(self) -> np.ndarray:
        return self._teacher.transition_rewards().astype(np.float32)

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass
