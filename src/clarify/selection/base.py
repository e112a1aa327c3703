"""The two baseline selectors: uniform (MR) and maximal disagreement (OPRL)."""

from __future__ import annotations

import numpy as np

from clarify.configs import SelectionConfig
from clarify.feedback.queries import sample_queries
from clarify.selection.types import SelectionContext, SelectionResult


class UniformSelector:
    """MR: M queries drawn uniformly."""

    name = "uniform"
    needs_disagreement = False
    needs_embedding = False

    def __init__(self, config: SelectionConfig):
        self.config = config

    def select(self, context: SelectionContext, rng: np.random.Generator, m: int) -> SelectionResult:
        return SelectionResult(sample_queries(context.segments, rng, m))


def top_by_disagreement(context: SelectionContext, pool: np.ndarray, m: int) -> np.ndarray:
    """Indices of the ``m`` pool queries with the largest reward-model disagreement."""
    assert context.disagreement is not None, "methods.build_parts pairs this selector with an ensemble"
    score = context.disagreement(pool)
    return np.argsort(-score, kind="stable")[:m]


class DisagreementSelector:
    """OPRL: the M queries of a uniform candidate pool with the largest std of P[sigma_1 > sigma_0]."""

    name = "disagreement"
    needs_disagreement = True
    needs_embedding = False

    def __init__(self, config: SelectionConfig):
        self.config = config

    def select(self, context: SelectionContext, rng: np.random.Generator, m: int) -> SelectionResult:
        pool = sample_queries(context.segments, rng, m * self.config.candidates_per_query)
        return SelectionResult(pool[top_by_disagreement(context, pool, m)])
