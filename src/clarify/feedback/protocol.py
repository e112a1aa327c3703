"""Feedback protocols: how a method turns the teacher's answers into queries and training pairs.

One round of Algorithm 1 asks for M labels. The pipeline calls ``propose`` until the round's M
labels are answered (pairwise selection proposes all M at once; LiRE's listwise insertion one at
a time, since each comparison depends on the last answer), hands every answer to ``receive``,
and at the end of the round trains the reward model on ``training_pairs()``.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np


class FeedbackProtocol(Protocol):
    def propose(self, context, rng: np.random.Generator, remaining: int, first_round: bool) -> np.ndarray:
        """``(k, 2)`` queries to ask now, ``1 <= k <= remaining``; ``context`` is a ``SelectionContext``."""
        ...

    def receive(self, queries: np.ndarray, labels: np.ndarray) -> None:
        """The teacher's answers to the last proposed queries."""
        ...

    def round_metrics(self) -> dict:
        """Diagnostics of the round so far for ``metrics.jsonl`` (e.g. the selector's accepted share, lists built)."""
        ...

    def training_pairs(self, queries: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The pairs the reward model trains on, given every asked query and its answer so far."""
        ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...
