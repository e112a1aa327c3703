"""The nine tasks of the paper (Section 5.1), with the appendix tables' dataset quality and budget."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

from clarify.errors import ClarifyError

Suite = Literal["metaworld", "dmc"]
Metric = Literal["success_rate", "return"]


@dataclass(frozen=True)
class TaskSpec:
    """Static facts about one task."""

    name: str
    """Short name used everywhere in this project, e.g. ``dial-turn``."""
    suite: Suite
    """``metaworld`` (v3) or ``dmc`` (DeepMind Control Suite)."""
    env_id: str
    """The simulator's own id: Metaworld env name or ``domain-task`` for DMControl."""
    obs_dim: int
    act_dim: int
    horizon: int
    """Episode length in steps (truncation only)."""
    metric: Metric
    """``success_rate`` (percent of episodes with any success) or mean episodic ``return``."""
    paper_quality: float
    """Dataset quality of the paper's Table 7: replay buffer size = quality x 100,000 per seed."""
    paper_feedback: int
    """Total feedback N_total of the paper's Table 8."""
    nq: int
    """Width of the simulator's ``qpos`` (MuJoCo ``model.nq``; measured once from the env)."""
    nv: int
    """Width of the simulator's ``qvel`` (MuJoCo ``model.nv``)."""

    def to_dict(self) -> dict:
        return asdict(self)


SEED_LIMIT = 2**32
"""Seeds lie in [0, SEED_LIMIT): numpy's legacy seeding, used by Metaworld's MT1 and DMControl, takes 32-bit seeds."""


def check_seed(seed: int, what: str = "seed") -> int:
    """``seed`` as an int, or a one-line ``ClarifyError`` when it is outside [0, 2**32)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < SEED_LIMIT:
        raise ClarifyError(f"{what} must be an integer in [0, 2**32), got {seed!r}")
    return int(seed)


N_VARIATIONS = 50
"""Metaworld's MT1 benchmark provides 50 goal/object variations per task."""


def _mw(name: str, quality: float, nq: int, nv: int) -> TaskSpec:
    return TaskSpec(name, "metaworld", f"{name}-v3", 39, 4, 500, "success_rate", quality, 1000, nq, nv)


TASKS: dict[str, TaskSpec] = {
    t.name: t
    for t in [
        # nq, nv as the envs report them (tests/test_tasks.py checks them against the simulator).
        _mw("box-close", 9.0, 16, 15),
        _mw("dial-turn", 3.5, 10, 10),
        _mw("drawer-open", 1.0, 10, 10),
        _mw("handle-pull-side", 2.5, 10, 10),
        _mw("hammer", 5.0, 17, 16),
        _mw("peg-insert-side", 5.0, 16, 15),
        _mw("sweep-into", 1.5, 16, 15),
        TaskSpec("cheetah-run", "dmc", "cheetah-run", 17, 6, 1000, "return", 6.0, 500, 9, 9),
        TaskSpec("walker-walk", "dmc", "walker-walk", 24, 6, 1000, "return", 1.0, 200, 9, 9),
    ]
}


def task_names() -> list[str]:
    return list(TASKS)


def get_task(name: str) -> TaskSpec:
    """Look a task up by its short name (a trailing ``-v3`` is accepted)."""
    key = name.removesuffix("-v3")
    if key not in TASKS:
        raise ClarifyError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}")
    return TASKS[key]


def feedback_budget(task: str, feedback: int) -> int:
    """N_total of a run: ``feedback`` (``RunConfig.feedback``), where 0 means the task's budget in the paper's
    Table 8."""
    return feedback or get_task(task).paper_feedback
