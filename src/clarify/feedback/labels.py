"""The answers a teacher can give (DESIGN.md's ``labels.npz`` contract: ``label`` int8)."""

from __future__ import annotations

from enum import IntEnum

import numpy as np


class Label(IntEnum):
    """One answer to a query ``(start0, start1)``."""

    FIRST = 0
    """The first segment (``start0``) is preferred."""
    SECOND = 1
    """The second segment (``start1``) is preferred."""
    NO_COP = 2
    """The teacher cannot compare the two ("can't tell"): a skip, excluded from reward learning."""
    EQUAL = 3
    """B-Pref's "equally preferable" answer: an answer (clear for clarity counts), a 0.5/0.5 target."""


def is_answered(labels: np.ndarray) -> np.ndarray:
    """True where the teacher gave an answer (everything but no_cop): what the clarity ratio counts."""
    return np.asarray(labels) != Label.NO_COP


def is_strict(labels: np.ndarray) -> np.ndarray:
    """True where one segment was preferred (FIRST or SECOND)."""
    labels = np.asarray(labels)
    return (labels == Label.FIRST) | (labels == Label.SECOND)
