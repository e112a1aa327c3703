"""The selector interface and the two baseline selectors: uniform (MR) and disagreement (OPRL)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from clarify.data.segments import SegmentIndex
from clarify.errors import ClarifyError
from clarify.feedback.buffer import PreferenceBuffer
from clarify.feedback.queries import sample_queries


@dataclass
class SelectionConfig:
    """Query-selection settings."""

    selector: str = ""
    """Override the method's selector: uniform, disagreement, rejection, density ("" = the method's own)."""
    candidates_per_query: int = 20
    """Candidate pool size as a multiple of the query batch M (pool = M x this)."""
    n_bins: int = 32
    """n_bin: histogram bins over embedding distance for CLARIFY's rejection sampling (Section 4.3)."""


@dataclass
class SelectionContext:
    """What a selector may use: the segment index, the labels so far, and the current models."""

    segments: SegmentIndex
    buffer: PreferenceBuffer
    disagreement: Callable[[np.ndarray], np.ndarray] | None = None
    """Maps ``(n, 2)`` queries to the reward ensemble's disagreement on each."""
    embed: Callable[[np.ndarray], np.ndarray] | None = None
    """Maps ``(n,)`` segment starts to embeddings ``(n, d)`` (CLARIFY's encoder)."""


@dataclass
class SelectionResult:
    queries: np.ndarray
    """``(M, 2)`` segment starts to ask about."""
    metrics: dict = field(default_factory=dict)
    """Per-round diagnostics written to ``metrics.jsonl``."""


class Selector(Protocol):
    name: str

    def select(self, context: SelectionContext, rng: np.random.Generator, m: int) -> SelectionResult: ...


class UniformSelector:
    """MR: M queries drawn uniformly."""

    name = "uniform"

    def __init__(self, config: SelectionConfig):
        self.config = config

    def select(self, context: SelectionContext, rng: np.random.Generator, m: int) -> SelectionResult:
        return SelectionResult(sample_queries(context.segments, rng, m))


def top_by_disagreement(context: SelectionContext, pool: np.ndarray, m: int) -> np.ndarray:
    """Indices of the ``m`` pool queries with the largest ensemble disagreement."""
    if context.disagreement is None:
        raise ValueError("disagreement-based selection needs a reward ensemble")
    score = context.disagreement(pool)
    return np.argsort(-score, kind="stable")[:m]


class DisagreementSelector:
    """OPRL: the M queries of a uniform candidate pool with the largest std of P[sigma_1 > sigma_0]."""

    name = "disagreement"

    def __init__(self, config: SelectionConfig):
        self.config = config

    def select(self, context: SelectionContext, rng: np.random.Generator, m: int) -> SelectionResult:
        pool = sample_queries(context.segments, rng, m * self.config.candidates_per_query)
        return SelectionResult(pool[top_by_disagreement(context, pool, m)])


def make_selector(name: str, config: SelectionConfig) -> Selector:
    from clarify.selection.rejection import DensitySelector, RejectionSelector

    selectors = {
        UniformSelector.name: UniformSelector,
        DisagreementSelector.name: DisagreementSelector,
        RejectionSelector.name: RejectionSelector,
        DensitySelector.name: DensitySelector,
    }
    if name not in selectors:
        raise ClarifyError(f"unknown selector {name!r}; known: {', '.join(selectors)}")
    return selectors[name](config)
