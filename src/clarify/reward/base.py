"""The interface every reward model implements (MLP ensemble, Preference Transformer, linear BT, true reward).

A reward model is built on one dataset view: ``Model(view, segments, config, device=..., seed=...)``.
It never sees true rewards (only the ground-truth "model" of ``iql-gt``, which the teacher provides).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np


class RewardModel(Protocol):
    @property
    def ensemble_size(self) -> int:
        """Independent members (1 for a single model): disagreement-based selectors need 2 or more."""
        ...

    @property
    def trains_every_round(self) -> bool:
        """True: ``train`` after every round (Algorithm 1); False: only after the last round, on every label."""
        ...

    def train(self, queries: np.ndarray, labels: np.ndarray) -> dict[str, float]:
        """One round's training on every labelled pair so far.

        ``queries``: ``(n, 2)`` int64 segment starts; ``labels``: ``(n,)`` int8 ``Label`` values
        (no_cop included: the model decides what it ignores). Returns scalar metrics for ``metrics.jsonl``.
        """
        ...

    def predict_segment_returns(self, starts: np.ndarray) -> np.ndarray:
        """Predicted return ``(n,)`` of the segments starting at ``starts``."""
        ...

    def disagreement(self, queries: np.ndarray) -> np.ndarray:
        """Uncertainty ``(n,)`` of each query's preference (ensemble std); ClarifyError if the model has none."""
        ...

    def relabel(self) -> np.ndarray:
        """Reward ``(N,)`` of every transition of the view the model was built on (before min-max scaling)."""
        ...

    def state_dict(self) -> dict:
        """Everything needed to resume, as plain tensors / dicts / lists (``torch.load(weights_only=True)``)."""
        ...

    def load_state_dict(self, state: dict) -> None: ...
