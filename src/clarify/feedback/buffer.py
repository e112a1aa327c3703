"""The preference buffer D_p: labelled queries in the order they were asked (DESIGN.md's ``labels.npz``)."""

from __future__ import annotations

import numpy as np

from clarify.errors import ClarifyError
from clarify.feedback.labels import is_answered

FIELDS = {"start0": np.int64, "start1": np.int64, "label": np.int8, "round": np.int32}
"""The arrays of ``labels.npz`` and their dtypes."""


class PreferenceBuffer:
    """Growing arrays ``start0, start1, label, round``."""

    def __init__(self) -> None:
        self.start0 = np.zeros(0, np.int64)
        self.start1 = np.zeros(0, np.int64)
        self.label = np.zeros(0, np.int8)
        self.round = np.zeros(0, np.int32)

    def __len__(self) -> int:
        return len(self.label)

    def add(self, queries: np.ndarray, labels: np.ndarray, round_index: int) -> None:
        queries = np.asarray(queries, np.int64).reshape(-1, 2)
        labels = np.asarray(labels, np.int8)
        if len(queries) != len(labels):
            raise ValueError("queries and labels differ in length")
        self.start0 = np.concatenate([self.start0, queries[:, 0]])
        self.start1 = np.concatenate([self.start1, queries[:, 1]])
        self.label = np.concatenate([self.label, labels])
        self.round = np.concatenate([self.round, np.full(len(labels), round_index, np.int32)])

    @property
    def queries(self) -> np.ndarray:
        return np.stack([self.start0, self.start1], axis=1)

    def counts(self) -> dict:
        clear = int(is_answered(self.label).sum())
        total = len(self)
        return {
            "total": total,
            "clear": clear,
            "no_cop": total - clear,
            "clarity_ratio": clear / total if total else float("nan"),
        }

    def state_dict(self) -> dict[str, np.ndarray]:
        """The four arrays (copies), exactly the ``labels.npz`` contract."""
        return {name: getattr(self, name).copy() for name in FIELDS}

    def load_state_dict(self, state: dict) -> None:
        try:
            # An empty list (the checkpoint of a run with a pending batch and no label yet) reads back as float64.
            arrays = {name: np.asarray(state[name]).astype(dtype, casting="same_kind" if len(state[name]) else "unsafe")
                      for name, dtype in FIELDS.items()}
        except (KeyError, TypeError, ValueError) as exc:
            raise ClarifyError(f"not a preference buffer state ({exc})") from None
        if len({len(a) for a in arrays.values()}) != 1 or any(a.ndim != 1 for a in arrays.values()):
            raise ClarifyError("not a preference buffer state (arrays of different lengths)")
        for name, array in arrays.items():
            setattr(self, name, array)
