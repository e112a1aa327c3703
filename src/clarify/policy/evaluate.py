"""Evaluation rollouts: several environments stepped in lockstep with one batched policy call.

Episode ``j`` of an evaluation always starts from ``reset(seed=episode_seeds[j])`` in an env built
with the evaluation seed, whatever env runs it. Results are therefore exactly reproducible for a
given (seed, num_envs), and independent of ``num_envs`` up to the floating-point rounding of
``act_fn`` on batches of different sizes. Metaworld scores the percentage of episodes with any
success step (the paper's criterion); DMControl the mean episodic return. ``PolicyEvaluator``
builds its environments once, for repeated evaluation during training.

Metaworld goals (``goals``): ``"fresh"`` (the default) draws a new goal for every episode with
Metaworld's own sampler, continuous and not limited to MT1's 50 variations, as the authors'
environments do (``clarify.tasks.envs``); the draw is a function of the episode's reset seed, so
every evaluation of a run plays the same goals. ``"fixed"`` draws each episode's goal from the 50
MT1 variations of the evaluation seed.

A policy with a context (``clarify.policy.base.ContextPolicy``, OPPO) is told every step which env
each row is and which rows start an episode; a plain ``ActFn`` (IQL) gets the observations only.
"""

from __future__ import annotations

from typing import Self

import numpy as np

from clarify.errors import ClarifyError
from clarify.policy.base import ActFn, ContextPolicy
from clarify.tasks import TaskSpec, check_seed, get_task
from clarify.tasks.envs import Goals, make_env

Playable = ActFn | ContextPolicy
"""A deterministic policy on a batch of raw observations [n, obs_dim] -> actions [n, act_dim]: a plain
function of the observations, or a ``ContextPolicy`` also told each row's env and episode starts."""


def episode_seeds(seed: int, episodes: int) -> np.ndarray:
    """The reset seed of every evaluation episode, drawn from ``seed``."""
    return np.random.default_rng(seed).integers(0, 2**31 - 1, size=episodes)


class PolicyEvaluator:
    """Evaluation on a fixed set of episodes, with the environments built once and reused.

    Calling it as ``evaluator(act_fn, step)`` returns the score, so an instance can be passed
    directly as ``train_iql(..., evaluate=evaluator)``; ``run(act_fn)`` returns the full result
    of ``evaluate_policy``. Every run plays the same episodes (the same reset seeds).
    """

    def __init__(
        self,
        task: str | TaskSpec,
        episodes: int = 20,
        seed: int = 0,
        num_envs: int | None = None,
        stop_on_success: bool = False,
        goals: Goals = "fresh",
    ):
        self.spec = get_task(task) if isinstance(task, str) else task
        if episodes < 1:
            raise ClarifyError(f"evaluate_policy: episodes must be >= 1, got {episodes}")
        if goals not in ("fresh", "fixed"):
            raise ClarifyError(f"evaluate_policy: goals must be 'fresh' or 'fixed', got {goals!r}")
        self.episodes, self.seed, self.stop_on_success = episodes, check_seed(seed, "evaluation seed"), stop_on_success
        self.goals = goals
        self.num_envs = max(1, min(episodes, num_envs or 10))
        self.seeds = episode_seeds(seed, episodes)
        self.envs = [make_env(self.spec, seed, goals=goals) for _ in range(self.num_envs)]
        self.last_result: dict | None = None

    def __call__(self, act_fn: Playable, step: int | None = None) -> float:
        return self.run(act_fn)["score"]

    def run(self, act_fn: Playable) -> dict:
        spec, envs, episodes = self.spec, self.envs, self.episodes
        returns = np.zeros(episodes)
        lengths = np.zeros(episodes, dtype=np.int64)
        successes = np.zeros(episodes, dtype=bool)
        goals: list[list[float]] = [[] for _ in range(episodes)]
        observations = np.zeros((len(envs), spec.obs_dim), np.float32)
        running = [-1] * len(envs)  # the episode each env plays (-1: none left)
        episode_start = np.zeros(len(envs), bool)  # the env's observation is its episode's first
        next_episode = 0

        def start(k: int) -> None:
            nonlocal next_episode
            if next_episode < episodes:
                running[k] = next_episode
                observations[k], info = envs[k].reset(seed=int(self.seeds[next_episode]))
                episode_start[k] = True
                if "goal" in info:
                    goals[next_episode] = info["goal"].tolist()
                next_episode += 1
            else:
                running[k] = -1

        for k in range(len(envs)):
            start(k)
        while True:
            active = [k for k, j in enumerate(running) if j >= 0]
            if not active:
                break
            if isinstance(act_fn, ContextPolicy):
                played = act_fn.act(observations[active], np.asarray(active), episode_start[active])
            else:
                played = act_fn(observations[active])
            episode_start[active] = False
            actions = np.asarray(played, dtype=np.float32)
            if actions.shape != (len(active), spec.act_dim):
                raise ClarifyError(
                    f"evaluate_policy: act_fn returned shape {actions.shape}, expected {(len(active), spec.act_dim)}"
                )
            for row, k in enumerate(active):
                j = running[k]
                obs, reward, terminated, truncated, info = envs[k].step(actions[row])
                returns[j] += reward
                lengths[j] += 1
                successes[j] |= bool(info.get("success", False))
                observations[k] = obs
                if terminated or truncated or (self.stop_on_success and successes[j]):
                    start(k)

        result = {
            "task": spec.name,
            "metric": spec.metric,
            "episodes": episodes,
            "returns": returns.tolist(),
            "lengths": lengths.tolist(),
        }
        if spec.suite == "metaworld":
            result["goals"] = goals
        if spec.metric == "success_rate":
            result["success_rate"] = 100.0 * float(successes.mean())
            result["successes"] = successes.tolist()
            result["score"] = result["success_rate"]
        else:
            result["mean_return"] = float(returns.mean())
            result["score"] = result["mean_return"]
        self.last_result = result
        return result

    def close(self) -> None:
        for env in self.envs:
            env.close()
        self.envs = []

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def evaluate_policy(
    task: str | TaskSpec,
    act_fn: Playable,
    episodes: int = 20,
    seed: int = 0,
    num_envs: int | None = None,
    stop_on_success: bool = False,
    goals: Goals = "fresh",
) -> dict:
    """Run ``episodes`` full episodes of ``act_fn`` on ``task``, ``num_envs`` (default up to 10)
    environments at a time, with one batched ``act_fn`` call per step.

    Returns ``{"task", "metric", "score", "episodes", "returns", "lengths"}`` plus
    ``"success_rate"`` (percent), ``"successes"`` and ``"goals"`` (each episode's task vector) on
    Metaworld, or ``"mean_return"`` on DMControl; ``score`` is the task's metric. ``goals`` picks
    fresh or MT1's fixed Metaworld goals (module docstring). ``stop_on_success`` ends a Metaworld episode at its
    first success step (the success rate is unchanged; returns then cover only the steps run).
    To evaluate repeatedly (e.g. during training) build a ``PolicyEvaluator`` once instead.
    """
    with PolicyEvaluator(task, episodes, seed, num_envs, stop_on_success, goals) as evaluator:
        return evaluator.run(act_fn)
