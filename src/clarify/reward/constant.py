"""The trivial reward: every transition gets the same reward (LiRE's zero-reward check).

Trained on it, an offline learner can only imitate the data, so its score says how much of a
dataset's success needs no reward at all (``clarify data probe``; issue 18's headroom).
"""

from __future__ import annotations

import numpy as np

from clarify.data.dataset import TransitionView
from clarify.errors import ClarifyError


class ConstantReward:
    ensemble_size = 1
    trains_every_round = True

    def __init__(self, view: TransitionView):
        self._transitions = len(view)

    def train(self, queries: np.ndarray, labels: np.ndarray) -> dict[str, float]:
        return {}

    def predict_segment_returns(self, starts: np.ndarray) -> np.ndarray:
        return np.zeros(len(starts), np.float32)

    def disagreement(self, queries: np.ndarray) -> np.ndarray:
        raise ClarifyError("a constant reward has no ensemble disagreement")

    def relabel(self) -> np.ndarray:
        return np.zeros(self._transitions, np.float32)

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass
