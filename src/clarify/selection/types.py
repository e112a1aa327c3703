"""What every selector shares: the context it may read, its result, and the ``Selector`` interface."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from clarify.data.segments import SegmentIndex
from clarify.feedback.buffer import PreferenceBuffer


@dataclass
class SelectionContext:
    """What a selector may use: the segment index, the labels so far, and the current models."""

    segments: SegmentIndex
    buffer: PreferenceBuffer
    disagreement: Callable[[np.ndarray], np.ndarray] | None = None
    """Maps ``(n, 2)`` queries to the reward model's disagreement on each (None: the model has none)."""
    embed: Callable[[np.ndarray], np.ndarray] | None = None
    """Maps ``(n,)`` segment starts to embeddings ``(n, d)`` (CLARIFY's encoder; None without one)."""


@dataclass
class SelectionResult:
    queries: np.ndarray
    """``(M, 2)`` segment starts to ask about."""
    metrics: dict = field(default_factory=dict)
    """Per-round diagnostics written to ``metrics.jsonl``."""


class Selector(Protocol):
    name: str
    needs_disagreement: bool
    """The selector ranks candidates by the reward model's disagreement."""
    needs_embedding: bool
    """The selector reads the trajectory encoder's embeddings."""

    def select(self, context: SelectionContext, rng: np.random.Generator, m: int) -> SelectionResult: ...
