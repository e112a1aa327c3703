"""Seeded environment construction for Metaworld v3 and DMControl tasks.

Every env returned here is a ``gymnasium.Env`` with float32 observations, actions in [-1, 1],
the task's horizon as a time limit, and ``info["success"]`` (Metaworld only). Metaworld envs have
the goal observable (as in LiRE's data). Where a reset's goal and object positions come from is
the env's ``goals`` setting:

- ``"fixed"``: one of MT1's 50 task variations (a set drawn once from the construction seed),
  chosen by the env's seeded RNG on each reset;
- ``"fresh"``: a new draw on every reset by Metaworld's own sampler (uniform over the task's reset
  space, resampled until valid, as with Metaworld's unfrozen ``_freeze_rand_vec``), fed from the
  env's seeded RNG, so goals are continuous and not limited to 50. This is how the authors'
  environments (LiRE's ``make_metaworld_env``) reset.

``reset(options={"variation": k})`` picks variation k in either setting; ``reset(seed=s)`` makes
the reset's draw a function of ``s`` alone.
"""

from __future__ import annotations

import os
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from clarify.tasks.registry import N_VARIATIONS, TaskSpec, check_seed, get_task

os.environ.setdefault("MUJOCO_GL", "egl")

__all__ = ["N_VARIATIONS", "DMCEnv", "Goals", "MetaworldEnv", "make_env"]

Goals = Literal["fixed", "fresh"]
"""Where a Metaworld reset's goal comes from (module docstring)."""


SHADOW_MAP_SIZE = 1024
"""Pixels a side of the shadow map of a rendering Metaworld env (the model asks 4096)."""


class MetaworldEnv(gym.Env):
    """One Metaworld v3 task with explicit, seeded choice of the task variation."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(
        self, spec: TaskSpec, seed: int, render_size: int | None = None, camera: str = "corner", goals: Goals = "fixed"
    ):
        import metaworld

        benchmark = metaworld.MT1(spec.env_id, seed=seed)
        kwargs: dict[str, Any] = {}
        if render_size is not None:
            kwargs = {"render_mode": "rgb_array", "camera_name": camera, "width": render_size, "height": render_size}
        self._env = benchmark.train_classes[spec.env_id](**kwargs)
        if render_size is not None:
            # Metaworld's 4096-px shadow map was 40 % of a frame rendered on a CPU (0.30 s against 0.17 s at
            # 1024 px, any frame size); at frames up to 480 px the two differ by 0.07 of 255 per pixel.
            self._env.model.vis.quality.shadowsize = SHADOW_MAP_SIZE
        self._env.seed(seed)
        self._camera = camera
        self._variations = benchmark.train_tasks
        self._env.set_task(self._variations[0])  # the goal-observable MT1 settings; each reset sets the goal
        if goals not in ("fixed", "fresh"):
            raise ValueError(f"goals must be 'fixed' or 'fresh', got {goals!r}")
        self.goals = goals
        self.task = spec
        self.variation = -1
        """The MT1 variation of the current episode; -1 for a fresh goal."""
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (spec.obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (spec.act_dim,), np.float32)
        self.np_random = np.random.default_rng(seed)
        self._steps = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.np_random = np.random.default_rng(seed)
        options = options or {}
        if "variation" in options or self.goals == "fixed":
            self.variation = int(options.get("variation", self.np_random.integers(len(self._variations))))
            self._env.set_task(self._variations[self.variation])  # freezes the env's goal to the variation's
        else:
            self.variation = -1
            # Metaworld's own sampler (SawyerXYZEnv._get_state_rand_vec, unfrozen and seeded) with our generator.
            self._env._freeze_rand_vec = False
            self._env.seeded_rand_vec = True
            self._env.np_random = self.np_random
        obs, _ = self._env.reset()
        self._steps = 0
        return obs.astype(np.float32), {"variation": self.variation, "goal": self.goal}

    @property
    def goal(self) -> np.ndarray:
        """The current episode's task vector (Metaworld's ``rand_vec``: goal and object positions)."""
        return np.array(self._env._last_rand_vec, dtype=np.float64)

    def step(self, action):
        obs, reward, _, truncated, info = self._env.step(np.clip(action, -1.0, 1.0))
        self._steps += 1
        truncated = truncated or self._steps >= self.task.horizon
        return obs.astype(np.float32), float(reward), False, truncated, {"success": bool(info["success"])}

    def physics_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(qpos, qvel) of the simulator, enough to redraw this moment."""
        return self._env.data.qpos.copy(), self._env.data.qvel.copy()

    def set_physics_state(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        self._env.set_state(qpos, qvel)

    def mujoco(self):
        """Raw ``(mujoco.MjModel, mujoco.MjData)`` and the render camera's id."""
        import mujoco

        model = self._env.model
        return model, self._env.data, mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, self._camera)

    def render(self) -> np.ndarray:
        # Metaworld's corner cameras look at the scene upside down (NOTES.md): flip rows.
        return np.ascontiguousarray(self._env.render()[::-1])

    def close(self) -> None:
        self._env.close()


class DMCEnv(gym.Env):
    """A DMControl suite task with flattened observations (keys in the suite's order)."""

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, spec: TaskSpec, seed: int, render_size: int | None = None, camera: int = 0):
        from dm_control import suite

        domain, task = spec.env_id.split("-", 1)
        self._env = suite.load(domain, task, task_kwargs={"random": int(seed)})
        self.task = spec
        self._render_size = render_size or 128
        self._camera = camera
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (spec.obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (spec.act_dim,), np.float32)

    @staticmethod
    def _flat(obs: dict) -> np.ndarray:
        return np.concatenate([np.asarray(v, np.float32).ravel() for v in obs.values()])

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._env.task._random = np.random.RandomState(seed)
        ts = self._env.reset()
        return self._flat(ts.observation), {}

    def step(self, action):
        ts = self._env.step(np.clip(action, -1.0, 1.0))
        return self._flat(ts.observation), float(ts.reward or 0.0), False, ts.last(), {}

    def physics_state(self) -> tuple[np.ndarray, np.ndarray]:
        data = self._env.physics.data
        return data.qpos.copy(), data.qvel.copy()

    def set_physics_state(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        physics = self._env.physics
        with physics.reset_context():
            physics.data.qpos[:] = qpos
            physics.data.qvel[:] = qvel

    def mujoco(self):
        """Raw ``(mujoco.MjModel, mujoco.MjData)`` and the render camera's id."""
        physics = self._env.physics
        return physics.model.ptr, physics.data.ptr, self._camera

    def render(self) -> np.ndarray:
        return self._env.physics.render(self._render_size, self._render_size, camera_id=self._camera)

    def close(self) -> None:
        self._env.close()


def make_env(
    task: str | TaskSpec, seed: int, render_size: int | None = None, goals: Goals = "fixed"
) -> MetaworldEnv | DMCEnv:
    """Build a seeded env for ``task``; pass ``render_size`` to enable ``render()``. ``goals`` is the
    Metaworld goal setting (module docstring); DMControl tasks ignore it."""
    spec = get_task(task) if isinstance(task, str) else task
    seed = check_seed(seed)
    if spec.suite == "metaworld":
        return MetaworldEnv(spec, seed, render_size, goals=goals)
    return DMCEnv(spec, seed, render_size)
