"""The interface every policy learner implements (IQL on a relabelled reward, OPPO on the labels)."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

ActFn = Callable[[np.ndarray], np.ndarray]
"""Maps a batch of observations ``(n, obs_dim)`` to actions ``(n, act_dim)``; no memory of earlier steps."""


class ContextPolicy(ABC):
    """A policy whose actions depend on the episode so far (OPPO keeps each env's last K steps).

    An evaluator calls ``act(observations, env_ids, episode_start)`` once a step: ``env_ids`` (n,)
    names the env of each row and ``episode_start`` (n,) marks the rows whose observation is the
    first of an episode (the env was just reset). A plain ``ActFn`` is called with observations only.
    """

    @abstractmethod
    def act(self, observations: np.ndarray, env_ids: np.ndarray, episode_start: np.ndarray) -> np.ndarray: ...


Evaluate = Callable[[ActFn | ContextPolicy], float]
"""Plays the evaluation episodes with a policy and returns the task metric (percent success or return)."""


class Policy(Protocol):
    """A learnt policy: the pipeline saves its ``state_dict``; it is played as an ``ActFn`` or a ``ContextPolicy``."""

    def state_dict(self) -> dict: ...


@dataclass
class PolicyResult:
    policy: Policy
    curve: list[tuple[int, float]] = field(default_factory=list)
    """``(update, score)`` after every evaluation."""
    compile_s: float = 0.0
    """Seconds ``learn`` spent on one-off compilation (``torch.compile``'s first call); 0 when nothing compiled."""


class PolicyLearner(Protocol):
    def learn(
        self,
        rewards: np.ndarray | None,
        queries: np.ndarray,
        labels: np.ndarray,
        evaluate: Evaluate,
        on_eval: Callable[[int, float, dict], None],
        resume: dict | None = None,
        on_checkpoint: Callable[[dict], None] | None = None,
        progress: bool = False,
    ) -> PolicyResult:
        """Learn a policy from the view the learner was built on.

        ``rewards``: the relabelled per-transition reward in [0, 1] (None for learners that use the
        labels directly, such as OPPO); ``queries``/``labels``: the run's labelled pairs.
        ``evaluate`` plays the evaluation episodes; ``on_eval(step, score, losses)`` is called after
        each. ``on_checkpoint(state)`` is called after each evaluation with a resumable state (plain
        tensors / dicts / lists) whose ``"step"`` is the number of updates done; passing that state
        back as ``resume`` continues from it, so a resumed run's curve equals an uninterrupted one's.
        """
        ...
