"""The interface every policy learner implements: ``PolicyLearner[Data]`` learns from its own input.

Each learner names the one input it reads: IQL the relabelled per-transition reward (an array),
OPPO the run's labelled pairs (``LabelledPairs``). ``methods.py`` pairs each learner with the
function that builds its input from what the label rounds left, so the pipeline hands every
learner its input without knowing which one it is.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Callable, Protocol, TypeVar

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


@dataclass(frozen=True)
class LabelledPairs:
    """The run's answered queries, the input of a learner that learns from the labels directly (OPPO)."""

    queries: np.ndarray
    """``(n, 2)`` segment starts of each asked pair."""
    labels: np.ndarray
    """``(n,)`` the answers (``feedback.labels.Label`` values, no_cop and EQUAL included)."""


Data = TypeVar("Data", contravariant=True)
"""What a learner learns from: the relabelled reward ``np.ndarray`` (IQL), ``LabelledPairs`` (OPPO)."""


class PolicyLearner(Protocol[Data]):
    def learn(
        self,
        data: Data,
        /,
        evaluate: Evaluate,
        on_eval: Callable[[int, float, dict], None],
        resume: dict | None = None,
        on_checkpoint: Callable[[dict], None] | None = None,
        progress: bool = False,
    ) -> PolicyResult:
        """Learn a policy from ``data`` on the view the learner was built on.

        ``data`` is the learner's own input (``Data``: IQL's relabelled per-transition reward in
        [0, 1], OPPO's ``LabelledPairs``). ``evaluate`` plays the evaluation episodes;
        ``on_eval(step, score, losses)`` is called after each. ``on_checkpoint(state)`` is called
        after each evaluation with a resumable state (plain tensors / dicts / lists) whose ``"step"``
        is the number of updates done; passing that state back as ``resume`` continues from it, so a
        resumed run's curve equals an uninterrupted one's.
        """
        ...
