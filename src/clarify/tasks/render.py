"""Offscreen rendering of stored segments (MuJoCo with EGL works on CPU)."""

from __future__ import annotations

import numpy as np

from clarify.errors import ClarifyError
from clarify.tasks.envs import make_env
from clarify.tasks.registry import TaskSpec, get_task


def render_states(
    task: str | TaskSpec,
    qpos: np.ndarray,
    qvel: np.ndarray,
    variation: int | None = None,
    size: int = 128,
    seed: int = 0,
) -> np.ndarray:
    """Frames ``(T, size, size, 3)`` uint8, correctly oriented, for a sequence of simulator states.

    ``variation`` indexes the Metaworld task variations of ``make_env(task, seed)``: pass the seed
    the data was recorded with, since the set of 50 variations depends on it.
    """
    spec = get_task(task) if isinstance(task, str) else task
    qpos, qvel = np.atleast_2d(qpos), np.atleast_2d(qvel)
    if len(qpos) != len(qvel):
        raise ClarifyError(f"render: {len(qpos)} qpos rows but {len(qvel)} qvel rows")
    env = make_env(spec, seed=seed, render_size=size)
    try:
        options = {"variation": int(variation)} if variation is not None and spec.suite == "metaworld" else None
        env.reset(seed=seed, options=options)
        frames = np.empty((len(qpos), size, size, 3), np.uint8)
        for t in range(len(qpos)):
            env.set_physics_state(qpos[t], qvel[t])
            frames[t] = env.render()
        return frames
    finally:
        env.close()

