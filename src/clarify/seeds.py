"""Every random stream of a run, derived from its one seed (``numpy.random.SeedSequence`` children by name).

Nothing in the project reads a global RNG: each part gets its own generator or integer seed from
here, so the same config and seed give the same labels, models and evaluation episodes.
"""

from __future__ import annotations

import numpy as np

STREAMS = ("selection", "teacher", "heldout", "reward", "encoder", "policy", "evaluation", "feedback")
"""The named streams; append new names at the end (a child's seed depends on its position)."""


class Seeds:
    def __init__(self, seed: int):
        self.seed = seed
        self._children = dict(zip(STREAMS, np.random.SeedSequence(seed).spawn(len(STREAMS))))

    def rng(self, name: str) -> np.random.Generator:
        """A fresh numpy Generator for stream ``name`` (the same one each call)."""
        return np.random.default_rng(self._children[name])

    def int(self, name: str) -> int:
        """A 31-bit integer seed for stream ``name`` (for torch.Generator.manual_seed and env seeds)."""
        return int(self._children[name].generate_state(1)[0] >> 1)
