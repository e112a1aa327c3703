"""One snapshot format for the transformer trainers (CLARIFY's encoder, PT, OPPO).

A trainer names its modules and optimizers in ``_stateful()``; ``TrainerSnapshot`` adds what every
one of them carries: the state normalisation, the config, the step count, and the numpy and torch
generators. Snapshots are deep copies of tensors and plain values only, so
``torch.load(..., weights_only=True)`` reads them back and later training does not change them.
"""

from __future__ import annotations

import copy
from dataclasses import asdict
from typing import Any

import numpy as np
import torch

from clarify.errors import ClarifyError


class TrainerSnapshot:
    """Mixin: ``state_dict`` / ``load_state_dict`` from ``_stateful()`` and the common trainer fields."""

    snapshot_name: str
    """Shown in errors: "encoder", "pt", "oppo"."""
    config: Any
    state_mean: np.ndarray
    state_std: np.ndarray
    steps_done: int
    np_rng: np.random.Generator
    dropout_generator: torch.Generator

    def _stateful(self) -> dict[str, Any]:
        """Name -> module or optimizer (anything with ``state_dict``/``load_state_dict``)."""
        raise NotImplementedError

    def state_dict(self) -> dict:
        """Everything needed to resume: weights, optimizers, normalisation, generators, config."""
        return {
            **{name: copy.deepcopy(part.state_dict()) for name, part in self._stateful().items()},
            "state_mean": torch.from_numpy(np.asarray(self.state_mean).copy()),
            "state_std": torch.from_numpy(np.asarray(self.state_std).copy()),
            "config": asdict(self.config),
            "steps_done": self.steps_done,
            "np_rng": self.np_rng.bit_generator.state,
            "dropout_generator": self.dropout_generator.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        name = self.snapshot_name
        if state["config"] != asdict(self.config):
            raise ClarifyError(f"{name}: checkpoint was written with a different {type(self.config).__name__}")
        mean, std = np.asarray(state["state_mean"]), np.asarray(state["state_std"])
        if not (np.allclose(mean, self.state_mean) and np.allclose(std, self.state_std)):
            raise ClarifyError(f"{name}: checkpoint's state normalisation does not match this dataset")
        for key, part in self._stateful().items():
            part.load_state_dict(state[key])
        self.steps_done = int(state["steps_done"])
        self.np_rng.bit_generator.state = state["np_rng"]
        self.dropout_generator.set_state(state["dropout_generator"])
