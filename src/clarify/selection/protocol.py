"""Pairwise feedback (Algorithm 1): each round, a selector picks M queries at once; the first round is uniform."""

from __future__ import annotations

import numpy as np

from clarify.selection.base import UniformSelector
from clarify.selection.types import SelectionContext, Selector


class PairwiseSelection:
    """The ``FeedbackProtocol`` of every pairwise method: the selector proposes the whole round."""

    def __init__(self, selector: Selector, uniform: UniformSelector):
        self.selector = selector
        self.uniform = uniform
        self._metrics: dict = {}

    def propose(
        self, context: SelectionContext, rng: np.random.Generator, remaining: int, first_round: bool
    ) -> np.ndarray:
        chooser = self.uniform if first_round else self.selector
        result = chooser.select(context, rng, remaining)
        self._metrics = {"selector": chooser.name, "selection": result.metrics}
        return result.queries

    def receive(self, queries: np.ndarray, labels: np.ndarray) -> None:
        pass

    def round_metrics(self) -> dict:
        return self._metrics

    def training_pairs(self, queries: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return queries, labels

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass
