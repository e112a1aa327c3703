"""The project's one state normaliser: per-dimension dataset mean and std + eps (CORL's ``compute_mean_std``)."""

from __future__ import annotations

import numpy as np


def state_normalizer(observations: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std + ``eps`` of ``observations`` [N, obs_dim] per dimension, as float32.

    Computed in float64, so the statistics do not depend on the observations' dtype or row order
    beyond float64 rounding. Normalise with ``(observations - mean) / std``.
    """
    observations = np.asarray(observations, dtype=np.float64)
    return observations.mean(0).astype(np.float32), (observations.std(0) + eps).astype(np.float32)
