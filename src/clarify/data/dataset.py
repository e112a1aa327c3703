"""The in-memory offline dataset and its reward-free view for learners."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from clarify.errors import ClarifyError
from clarify.tasks import TaskSpec, get_task

RUNS_PER_FILE = 3
"""LiRE's data (and ours) concatenates three SAC runs' buffers, each in step order."""

ACTION_LIMIT = 1.0
"""Every task's actions lie in [-1, 1] (``clarify.tasks.envs``)."""
ACTION_TOLERANCE = 1e-4
"""Slack on ACTION_LIMIT for stored actions: float32 rounding of clipped or rescaled actions stays far
below it, while any real unit or scaling mistake (x1.01 and up) exceeds it."""


@dataclass(frozen=True)
class TransitionView:
    """What learners may see of a dataset: everything except rewards and success flags.

    Reward models, encoders and selectors receive this view, so the true reward cannot leak into
    learning (DESIGN.md: only the teacher and the evaluator see it).
    """

    task: str
    observations: np.ndarray
    actions: np.ndarray
    next_observations: np.ndarray
    """s' of each transition: the env's true next state wherever the file records it (also at an
    episode's last step); the shifted fallback only for files without ``next_observations``."""
    timeouts: np.ndarray
    terminals: np.ndarray
    episode_starts: np.ndarray
    episode_lengths: np.ndarray

    def __len__(self) -> int:
        return len(self.observations)

    @property
    def timesteps(self) -> np.ndarray:
        """Time index of every transition inside its episode (0-based)."""
        return _timesteps(self.episode_starts, self.episode_lengths, len(self))


@dataclass
class OfflineDataset:
    """A D4RL-style transition dataset; episodes are contiguous and end at a timeout or terminal."""

    task: str
    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    terminals: np.ndarray
    timeouts: np.ndarray
    success: np.ndarray | None = None
    next_observations: np.ndarray | None = None
    """s' of each transition as the env returned it (D4RL's ``next_observations``), also at an
    episode's last step. Given as None (files written before the key existed), it is filled in
    with the next row's observation, repeating s_T at an episode's last step."""
    source: str = "unknown"
    quality: float = float("nan")
    seed: int = -1
    qpos: np.ndarray | None = None
    """Optional simulator positions per transition (D4RL's ``infos/qpos``), for rendering."""
    qvel: np.ndarray | None = None
    variation: np.ndarray | None = None
    """Optional Metaworld task variation per transition, for rendering."""
    episode_starts: np.ndarray = field(init=False, repr=False)
    episode_lengths: np.ndarray = field(init=False, repr=False)
    next_observations_recorded: bool = field(init=False)
    """Whether ``next_observations`` holds the env's true s' (False: the shifted fallback)."""

    def __post_init__(self) -> None:
        ends = np.flatnonzero(self.timeouts | self.terminals)
        n = len(self.observations)
        if n == 0 or len(ends) == 0 or ends[-1] != n - 1:
            raise ClarifyError("dataset: the last transition must end an episode (timeouts or terminals)")
        self.episode_starts = np.concatenate([[0], ends[:-1] + 1]).astype(np.int64)
        self.episode_lengths = (ends + 1 - self.episode_starts).astype(np.int64)
        self.next_observations_recorded = self.next_observations is not None
        if self.next_observations is None:
            self.next_observations = _shifted_next_observations(self.observations, ends)
        elif self.next_observations.shape != self.observations.shape:
            raise ClarifyError(
                f"dataset: next_observations {self.next_observations.shape} != observations {self.observations.shape}"
            )

    @property
    def spec(self) -> TaskSpec:
        return get_task(self.task)

    def __len__(self) -> int:
        return len(self.observations)

    @property
    def n_episodes(self) -> int:
        return len(self.episode_starts)

    @property
    def r_avg(self) -> float:
        """Mean per-step true reward over the dataset (the skip threshold's scale, Section 5.1)."""
        return float(self.rewards.mean())

    def episode_returns(self) -> np.ndarray:
        return np.add.reduceat(self.rewards.astype(np.float64), self.episode_starts)

    def episode_success(self) -> np.ndarray | None:
        """Whether each episode had any success step (the paper's success criterion)."""
        if self.success is None:
            return None
        return np.maximum.reduceat(self.success.astype(np.int8), self.episode_starts).astype(bool)

    def view(self) -> TransitionView:
        """The reward-free view handed to learners."""
        return TransitionView(
            task=self.task,
            observations=self.observations,
            actions=self.actions,
            next_observations=self.next_observations,  # type: ignore[arg-type]  # never None after __post_init__
            timeouts=self.timeouts,
            terminals=self.terminals,
            episode_starts=self.episode_starts,
            episode_lengths=self.episode_lengths,
        )

    def return_trend(self) -> dict:
        """Mean return of the first and last quarter of each run's episodes (the file is taken as
        ``RUNS_PER_FILE`` equal consecutive runs when its episodes divide so, else as one run): a
        replay buffer of a learning agent returns more in its later episodes."""
        returns = self.episode_returns()
        runs = RUNS_PER_FILE if len(returns) % RUNS_PER_FILE == 0 and len(returns) >= 4 * RUNS_PER_FILE else 1
        per_run = returns.reshape(runs, -1)
        quarter = max(1, per_run.shape[1] // 4)
        return {
            "runs": runs,
            "first_quarter": float(per_run[:, :quarter].mean()),
            "last_quarter": float(per_run[:, -quarter:].mean()),
        }

    def info(self) -> dict:
        """Summary statistics, as printed by ``clarify data info``."""
        spec = self.spec
        returns = self.episode_returns()
        success = self.episode_success()
        return {
            "task": self.task,
            "source": self.source,
            "quality": None if np.isnan(self.quality) else self.quality,
            "seed": self.seed,
            "transitions": len(self),
            "episodes": self.n_episodes,
            "obs_dim": int(self.observations.shape[1]),
            "act_dim": int(self.actions.shape[1]),
            "metric": spec.metric,
            "r_avg": self.r_avg,
            "episode_length": {"min": int(self.episode_lengths.min()), "max": int(self.episode_lengths.max())},
            "episode_return": {
                "mean": float(returns.mean()),
                "min": float(returns.min()),
                "max": float(returns.max()),
                "std": float(returns.std()),
            },
            "return_trend": self.return_trend(),
            "episode_success_rate": None if success is None else float(success.mean()),
            "has_physics_state": self.qpos is not None,
            "has_true_next_observations": self.next_observations_recorded,
        }


def _shifted_next_observations(observations: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """The next row's observation; an episode's last step repeats its own state (the fallback for
    files without ``next_observations``)."""
    nxt = np.empty_like(observations)
    nxt[:-1] = observations[1:]
    nxt[ends] = observations[ends]
    return nxt


def action_range_problem(actions: np.ndarray) -> str | None:
    """What is wrong with ``actions`` outside every task's action space [-1, 1] (+- ACTION_TOLERANCE), or None."""
    outside = np.abs(actions) > ACTION_LIMIT + ACTION_TOLERANCE
    if not outside.any():
        return None
    row = int(np.argwhere(outside)[0][0])
    return (
        f"{int(outside.sum())} value(s) outside the action space [-{ACTION_LIMIT:g}, {ACTION_LIMIT:g}] "
        f"(largest |a| = {float(np.abs(actions).max()):.4g}), first at row {row}"
    )


def _timesteps(starts: np.ndarray, lengths: np.ndarray, n: int) -> np.ndarray:
    return np.arange(n, dtype=np.int64) - np.repeat(starts, lengths)
