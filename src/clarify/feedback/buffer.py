"""The preference buffer D_p: labelled queries in the order they were asked, saved as ``labels.npz``."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from clarify.errors import ClarifyError
from clarify.feedback.queries import NO_COP


class PreferenceBuffer:
    """Growing arrays ``start0, start1, label, round`` (DESIGN.md's ``labels.npz`` contract)."""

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

    @property
    def n_rounds(self) -> int:
        return int(self.round.max()) + 1 if len(self) else 0

    def counts(self) -> dict:
        clear = int((self.label != NO_COP).sum())
        total = len(self)
        return {
            "total": total,
            "clear": clear,
            "no_cop": total - clear,
            "clarity_ratio": clear / total if total else float("nan"),
        }

    def save(self, path: str | os.PathLike) -> None:
        """Write atomically, so an interrupted run never leaves a half-written file."""
        path = Path(path)
        tmp = path.with_name(path.stem + ".tmp.npz")
        np.savez(tmp, start0=self.start0, start1=self.start1, label=self.label, round=self.round)
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "PreferenceBuffer":
        buffer = cls()
        try:
            with np.load(path) as f:
                buffer.start0 = f["start0"].astype(np.int64)
                buffer.start1 = f["start1"].astype(np.int64)
                buffer.label = f["label"].astype(np.int8)
                buffer.round = f["round"].astype(np.int32)
        except (OSError, KeyError, ValueError) as exc:
            raise ClarifyError(f"{path}: not a readable labels file ({exc})") from None
        return buffer
