"""Offscreen rendering of stored segments (MuJoCo with EGL works on CPU)."""

from __future__ import annotations

from typing import Any

import numpy as np

from clarify.errors import ClarifyError
from clarify.tasks.envs import make_env
from clarify.tasks.registry import TaskSpec, get_task


class StateRenderer:
    """Frames of simulator states of one task at one size, from one offscreen env reused across calls.

    Making an env and its GL context costs seconds (a Metaworld env builds its 50 variations), so a
    caller that renders many segments keeps one of these. An OpenGL context belongs to a thread: call
    :meth:`frames` and :meth:`close` from one thread.
    """

    def __init__(self, task: str | TaskSpec, size: int = 128, seed: int = 0):
        self.spec = get_task(task) if isinstance(task, str) else task
        self.size, self.seed = size, seed
        self._env: Any = None

    def frames(self, qpos: np.ndarray, qvel: np.ndarray, variation: int | None = None) -> np.ndarray:
        """``(T, size, size, 3)`` uint8 frames, correctly oriented; ``variation`` as in :func:`render_states`."""
        qpos, qvel = np.atleast_2d(qpos), np.atleast_2d(qvel)
        if len(qpos) != len(qvel):
            raise ClarifyError(f"render: {len(qpos)} qpos rows but {len(qvel)} qvel rows")
        if self._env is None:
            self._env = make_env(self.spec, seed=self.seed, render_size=self.size)
        env = self._env
        options = None if variation is None or self.spec.suite != "metaworld" else {"variation": int(variation)}
        env.reset(seed=self.seed, options=options)
        frames = np.empty((len(qpos), self.size, self.size, 3), np.uint8)
        for t in range(len(qpos)):
            env.set_physics_state(qpos[t], qvel[t])
            frames[t] = env.render()
        return frames

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None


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
    renderer = StateRenderer(task, size, seed)
    try:
        return renderer.frames(qpos, qvel, variation)
    finally:
        renderer.close()
