"""``PolicyLearner`` parts: IQL on the relabelled reward (every two-stage method)."""

from __future__ import annotations

from typing import Callable

import numpy as np

from clarify.configs import IQLConfig
from clarify.data.dataset import TransitionView
from clarify.policy.base import Evaluate, PolicyResult
from clarify.policy.iql import train_iql


class IQLLearner:
    """IQL (CORL's, fast path) on a fixed view: a ``PolicyLearner[np.ndarray]`` whose input is the relabelled
    per-transition reward, min-max scaled to [0, 1] (``methods.relabelled_reward``)."""

    def __init__(self, view: TransitionView, config: IQLConfig, device: str = "cpu", seed: int = 0):
        self.view, self.config, self.device, self.seed = view, config, device, seed
        self.matmul_dtype: str | None = None

    def learn(
        self,
        rewards: np.ndarray,
        /,
        evaluate: Evaluate,
        on_eval: Callable[[int, float, dict], None],
        resume: dict | None = None,
        on_checkpoint: Callable[[dict], None] | None = None,
        progress: bool = False,
    ) -> PolicyResult:
        view = self.view
        result = train_iql(
            view.observations, view.actions, rewards, view.next_observations, view.terminals, self.config,
            device=self.device, seed=self.seed, evaluate=lambda act, step: evaluate(act), on_eval=on_eval,
            progress=progress, resume=resume, on_checkpoint=on_checkpoint,
        )
        self.matmul_dtype = getattr(result, "matmul_dtype", None)
        return PolicyResult(result.policy, [(int(s), float(v)) for s, v in result.curve], result.compile_time_s)
