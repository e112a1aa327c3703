"""Metaworld datasets from the scripted expert, shaped like the replay buffer of a learning SAC agent.

Four sources share this module (``SCRIPTED_SOURCES``): ``scripted`` spoils the expert with zero-mean
noise, ``coherent`` gives the unskilled agent coherent bad behaviour (below), ``subskill`` makes
every unskilled episode also stop after a sub-skill (below), and ``wrong-goal`` is ``subskill`` whose
unskilled agent knows where the objects are but not where the goal is (below); all follow the same
learning curve over the same notional runs.

LiRE's datasets (NOTES.md) are the first ``quality x 100,000`` steps of each of three 1M-step SAC
runs, concatenated: 5,000 uniformly random warm-up steps, then an agent that gets better episode by
episode. This module imitates that without training SAC. A *notional* run is described by its
progress (env steps since the run began); at each progress the agent has a ``skill`` in [0, 1] that
follows a learning curve, and one episode's behaviour is the clipped scripted expert action, spoiled
in three ways that fade as skill grows:

- a constant per-episode action offset (a systematic error: the arm settles next to the target,
  the grasp misses). This is what makes poor episodes fail; Gaussian noise alone barely does
  (NOTES.md: even sigma = 1.0 leaves 30-100 % success);
- per-step Gaussian action noise (the policy's entropy);
- a per-step share of uniformly random actions.

Zero-mean spoilers leave the expert's action as the mean action in every state, so behaviour
cloning recovers the expert and the reward hardly matters (issue 18). The ``coherent`` source
models what an early SAC agent does instead: it has not yet learnt to read where the objects are,
so it acts on a wrong belief. Each episode completes the task with probability ``skill`` (the
spoiled expert, as above); otherwise the expert is shown the object and goal positions of another
task variation (a *decoy*), blended with the true ones by a per-episode belief weight, and so
reaches, grasps and pushes coherently at the wrong place. Some of these episodes also stall once
their per-step true reward reaches a plateau level (the hand then holds still, keeping its grip).
Averaged over episodes, the decoys sit at the typical object placement, not at this episode's:
a policy that imitates the data goes there, while the true reward still tells the completing
transitions apart.

On tasks whose goal no variation moves (hammer, sweep-into: the expert carries the object to the same
place in every episode, and hammer's expert does not even read it), a decoy spoils only the reach:
once the hand is over the object, by chance or noise, the rest of the episode is the expert's, and
cloning learns it. The ``subskill`` source is ``coherent`` with every unskilled episode stalling at its
reward plateau (a sub-skill done: reached, grasped or pushed part-way, then stopped), not 30 % of
them: in the states where the plateau lies, most of the data then holds still, so imitation stops
there too, while the true reward still marks the transitions that go on. Its episodes draw the same
numbers as ``coherent``'s, so the two files differ only where an unskilled episode stalls.

The ``wrong-goal`` source is ``subskill`` whose unskilled agent sees the objects where they are but
believes the goal is elsewhere (``CoherentSchedule.decoy_slots = "goal"``): another variation's goal
where goals vary, and where no variation moves the goal (hammer, sweep-into), the true goal moved by a
fixed offset (``CoherentSchedule.fixed_goal_shift``, 0.15 m along -x, chosen from the geometry before
any run: 2.5 x the object's x spread, 3 x the 0.05 m success radius). So it reaches and grasps the
object and pushes or carries it, coherently, towards a wrong place, until its plateau stops it: the
early SAC agent that has learnt the object before the goal. The offset is one-sided on purpose: a
zero-mean one would average back to the true goal under imitation. It draws the same numbers as
``subskill``.

Episodes run from poor to good within each notional run, as in a replay buffer. ``quality`` sets
how far into the run the dataset reaches, so a higher quality holds more skilled episodes.

The Metaworld variation of an episode indexes the variations of ``make_env(task, dataset.seed)``.
"""

from __future__ import annotations

import multiprocessing
import os
import warnings
from collections.abc import Iterable
from contextlib import ExitStack
from dataclasses import dataclass
from typing import Literal

import numpy as np
from tqdm.auto import tqdm

from clarify.configs import SCRIPTED_SOURCES
from clarify.data.dataset import RUNS_PER_FILE, OfflineDataset
from clarify.errors import ClarifyError
from clarify.runs import RunLock
from clarify.tasks import TaskSpec, check_seed, get_task
from clarify.tasks.envs import N_VARIATIONS, make_env

RUN_STEPS = 1_000_000
"""Length of the SAC runs whose buffers LiRE saved; quality 10 is a whole run."""
STEPS_PER_QUALITY = 100_000
"""Quality q keeps the first q x 100,000 steps of each run."""


@dataclass(frozen=True)
class Schedule:
    """How the notional agent's behaviour depends on its skill (shared by all tasks).

    Each spoiler is interpolated linearly from its value at skill 0 to its value at skill 1.
    """

    warmup_steps: int = 5_000
    """SAC's uniformly random warm-up at the start of every run."""
    curve_steepness: float = 2.0
    """Exponent k of the learning curve skill(s) = 1 / (1 + (s_half / s)^k); larger = sharper rise."""
    offset_at_zero_skill: float = 1.0
    """Half-width of the per-episode uniform action offset of an unskilled agent."""
    noise_std_at_zero_skill: float = 0.6
    noise_std_at_full_skill: float = 0.1
    random_share_at_zero_skill: float = 0.3
    """Share of steps whose action is replaced by a uniformly random one."""
    random_share_at_full_skill: float = 0.0


@dataclass(frozen=True)
class TaskCalibration:
    """Per-task knobs, calibrated so that paper-quality data is mixed (docs/datasets.md)."""

    half_skill_steps: float
    """Progress (env steps into the notional run) at which skill reaches 0.5: how fast SAC learns."""
    offset_scale: float = 1.0
    """Multiplies the offset: tasks that forgive small offsets need larger ones to fail."""


@dataclass(frozen=True)
class CoherentSchedule:
    """The ``coherent`` source's failures (shared by all tasks; docs/datasets.md)."""

    belief_low: float = 0.5
    """Lowest weight of the decoy in an unskilled episode's belief of the positions (1 = the decoy alone)."""
    belief_high: float = 1.0
    stall_share: float = 0.3
    """Share of unskilled episodes that also stall at a reward plateau."""
    stall_low: float = 0.1
    """Plateau levels are drawn uniformly between these shares of Metaworld's maximal per-step reward (10)."""
    stall_high: float = 0.6
    hold_noise_std: float = 0.3
    """Gaussian jitter of a stalled hand's motion (the gripper action is kept)."""
    decoy_slots: Literal["positions", "goal"] = "positions"
    """What the wrong belief replaces: the object and goal positions, or the goal's only."""
    fixed_goal_shift: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Where no task variation moves the goal, the decoys' goal is the true one moved by this (m)."""


POSITION_SLOTS = np.r_[4:7, 11:14, 36:39]
"""Metaworld v3 observation entries the experts read object and goal positions from: the first and
second object's position (4:7, 11:14) and the goal (36:39)."""


@dataclass(frozen=True)
class Habit:
    """How one unskilled episode of the ``coherent`` source goes wrong."""

    decoy_variation: int
    belief_weight: float
    stall_level: float
    """Per-step true reward at which the hand stops (inf: it never stalls)."""


SCHEDULE = Schedule()
COHERENT = CoherentSchedule()
SUBSKILL = CoherentSchedule(stall_share=1.0)
"""The ``subskill`` source: every unskilled episode stops at its reward plateau."""
WRONG_GOAL = CoherentSchedule(stall_share=1.0, decoy_slots="goal", fixed_goal_shift=(-0.15, 0.0, 0.0))
"""The ``wrong-goal`` source: ``subskill`` with the objects seen right and only the goal believed wrong."""
SOURCE_SCHEDULES: dict[str, CoherentSchedule] = {"coherent": COHERENT, "subskill": SUBSKILL, "wrong-goal": WRONG_GOAL}
GOAL_SLOTS = np.r_[36:39]
"""The goal's entries of a Metaworld v3 observation (the last three of ``POSITION_SLOTS``)."""
BELIEF_SLOTS = {"positions": POSITION_SLOTS, "goal": GOAL_SLOTS}
METAWORLD_MAX_REWARD = 10.0


TASK_CALIBRATION: dict[str, TaskCalibration] = {
    # paper quality in the comment; s_half is in env steps of the notional 1M-step run.
    "box-close": TaskCalibration(half_skill_steps=330_000),  # q 9.0
    "dial-turn": TaskCalibration(half_skill_steps=150_000),  # q 3.5
    "drawer-open": TaskCalibration(half_skill_steps=45_000),  # q 1.0
    "handle-pull-side": TaskCalibration(half_skill_steps=110_000),  # q 2.5
    "hammer": TaskCalibration(half_skill_steps=220_000),  # q 5.0
    "peg-insert-side": TaskCalibration(half_skill_steps=170_000),  # q 5.0
    "sweep-into": TaskCalibration(half_skill_steps=70_000, offset_scale=1.5),  # q 1.5
}


@dataclass(frozen=True)
class EpisodePlan:
    """Where one episode sits in the notional runs."""

    run: int
    index: int
    """Position of the episode within its run (0 = earliest)."""
    progress: float
    """Env steps since the run began when the episode starts."""


@dataclass(frozen=True)
class Behaviour:
    """How one episode's actions are spoiled (all zero for the clean expert)."""

    random_only: bool
    offset_halfwidth: float
    noise_std: float
    random_share: float
    skill: float = 1.0
    """The agent's skill; the ``coherent`` source completes the task with this probability."""


def skill_at(progress: float, calibration: TaskCalibration, schedule: Schedule = SCHEDULE) -> float:
    """Learning curve: 0 during warm-up, 0.5 at ``half_skill_steps``, approaching 1 later."""
    if progress < schedule.warmup_steps:
        return 0.0
    return 1.0 / (1.0 + (calibration.half_skill_steps / progress) ** schedule.curve_steepness)


def behaviour_at(progress: float, task: str, schedule: Schedule = SCHEDULE) -> Behaviour:
    calibration = TASK_CALIBRATION[task]
    unskill = 1.0 - skill_at(progress, calibration, schedule)
    s = schedule
    return Behaviour(
        random_only=progress < s.warmup_steps,
        offset_halfwidth=calibration.offset_scale * s.offset_at_zero_skill * unskill,
        noise_std=s.noise_std_at_full_skill + (s.noise_std_at_zero_skill - s.noise_std_at_full_skill) * unskill,
        random_share=s.random_share_at_full_skill
        + (s.random_share_at_zero_skill - s.random_share_at_full_skill) * unskill,
        skill=1.0 - unskill,
    )


def draw_habit(
    behaviour: Behaviour, variation: int, rng: np.random.Generator, schedule: CoherentSchedule = COHERENT
) -> Habit | None:
    """None if the episode's agent has the skill this time, else its wrong belief (and maybe a stall)."""
    completes = rng.random() < behaviour.skill
    decoy = (variation + 1 + int(rng.integers(N_VARIATIONS - 1))) % N_VARIATIONS  # any variation but this one
    weight = rng.uniform(schedule.belief_low, schedule.belief_high)
    stalls = rng.random() < schedule.stall_share
    level = METAWORLD_MAX_REWARD * rng.uniform(schedule.stall_low, schedule.stall_high)
    if completes or behaviour.random_only:
        return None
    return Habit(decoy, float(weight), level if stalls else float("inf"))


def full_size_episodes(quality: float, horizon: int) -> int:
    """Episodes per run in a full-size dataset: quality x 100,000 steps of ``horizon``-step episodes."""
    return max(1, round(quality * STEPS_PER_QUALITY / horizon))


def plan_episodes(quality: float, horizon: int, episodes: int | None = None) -> list[EpisodePlan]:
    """Episodes of all runs in dataset order (run 0 poor to good, then run 1, then run 2).

    Each run's episodes sit at the midpoints of evenly spaced quantiles of its first
    ``quality x 100,000`` steps, so a smaller ``episodes`` draws the same mix of skill levels.
    """
    if episodes is None:
        per_run = [full_size_episodes(quality, horizon)] * RUNS_PER_FILE
    else:
        per_run = [episodes // RUNS_PER_FILE + (run < episodes % RUNS_PER_FILE) for run in range(RUNS_PER_FILE)]
    span = quality * STEPS_PER_QUALITY
    return [
        EpisodePlan(run, index, (index + 0.5) / n * span)
        for run, n in enumerate(per_run)
        for index in range(n)
    ]


def episode_rng(seed: int, plan: EpisodePlan) -> np.random.Generator:
    """The episode's own generator: a function of (seed, run, index) only, so workers don't matter."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(plan.run, plan.index)))


def rollout_episode(
    env,
    expert,
    spec: TaskSpec,
    plan: EpisodePlan,
    seed: int,
    decoys: np.ndarray | None = None,
    schedule: CoherentSchedule | None = None,
) -> dict[str, np.ndarray]:
    """Run one episode of the spoiled expert and return its per-step arrays.

    ``decoys``: the first observation of every task variation, for the ``coherent`` and ``subskill``
    sources (None: the ``scripted`` source); ``schedule``: their failures (None: ``COHERENT``)."""
    rng = episode_rng(seed, plan)
    horizon, act_dim = spec.horizon, spec.act_dim
    behaviour = behaviour_at(plan.progress, spec.name)
    # Draw every random quantity up front, in a fixed order, whatever the behaviour uses.
    variation = int(rng.integers(N_VARIATIONS))
    uniform_actions = rng.uniform(-1.0, 1.0, (horizon, act_dim))
    offset = behaviour.offset_halfwidth * rng.uniform(-1.0, 1.0, act_dim)
    gaussian = behaviour.noise_std * rng.standard_normal((horizon, act_dim))
    take_random = behaviour.random_only | (rng.random(horizon) < behaviour.random_share)
    # The coherent source's draws come after the scripted source's, so scripted files stay as they were.
    schedule = COHERENT if schedule is None else schedule
    habit = draw_habit(behaviour, variation, rng, schedule) if decoys is not None else None
    hold_jitter = schedule.hold_noise_std * rng.standard_normal((horizon, act_dim)) if decoys is not None else None
    stall_level = habit.stall_level if habit is not None else float("inf")
    holding, grip = False, 0.0

    obs, _ = env.reset(options={"variation": variation})
    qpos0, qvel0 = env.physics_state()
    out = {
        "observations": np.empty((horizon, spec.obs_dim), np.float32),
        "next_observations": np.empty((horizon, spec.obs_dim), np.float32),
        "actions": np.empty((horizon, act_dim), np.float32),
        "rewards": np.empty(horizon, np.float32),
        "success": np.empty(horizon, bool),
        "qpos": np.empty((horizon, len(qpos0)), np.float64),
        "qvel": np.empty((horizon, len(qvel0)), np.float64),
    }
    for t in range(horizon):
        out["qpos"][t], out["qvel"][t] = env.physics_state()
        out["observations"][t] = obs
        if take_random[t]:
            action = uniform_actions[t]
        elif holding:
            assert hold_jitter is not None
            action = hold_jitter[t].copy()
            action[-1] = grip  # the hand stays put and keeps its grip
        else:
            believed = obs.astype(np.float64) if habit is None else believe(obs, habit, decoys, schedule)
            expert_action = np.clip(expert.get_action(believed), -1.0, 1.0)
            action = expert_action + offset + gaussian[t]
            grip = float(expert_action[-1])
        action = np.clip(action, -1.0, 1.0).astype(np.float32)
        obs, reward, _, truncated, info = env.step(action)
        out["next_observations"][t] = obs  # the env's true s', also after the last step
        out["actions"][t] = action
        out["rewards"][t] = reward
        out["success"][t] = info["success"]
        holding = holding or reward >= stall_level
        if truncated and t < horizon - 1:
            raise RuntimeError(f"{spec.name}: episode truncated after {t + 1} of {horizon} steps")
    out["variation"] = np.full(horizon, variation, np.int16)
    return out


def _ignore_expert_warnings() -> None:
    # Metaworld's experts warn that their raw actions exceed [-1, 1]; we clip them on purpose.
    warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")


def _make_roller(task: str, seed: int, source: str):
    """A function plan -> episode arrays, owning one env and one expert."""
    from metaworld.policies import ENV_POLICY_MAP

    spec = get_task(task)
    env, expert = make_env(spec, seed), ENV_POLICY_MAP[spec.env_id]()  # type: ignore[abstract]
    decoys, schedule = None, SOURCE_SCHEDULES.get(source)
    if schedule is not None:  # every variation's first observation: where its objects and goal are
        firsts = np.stack([env.reset(options={"variation": v})[0] for v in range(N_VARIATIONS)])
        decoys = decoy_positions(firsts, schedule)
    return lambda plan: rollout_episode(env, expert, spec, plan, seed, decoys, schedule)


def believe(obs: np.ndarray, habit: Habit, decoys: np.ndarray | None, schedule: CoherentSchedule) -> np.ndarray:
    """What an unskilled episode's expert is shown: ``obs`` with the belief's slots blended towards its decoy."""
    assert decoys is not None
    slots, w = BELIEF_SLOTS[schedule.decoy_slots], habit.belief_weight
    believed = obs.astype(np.float64)
    believed[slots] = w * decoys[habit.decoy_variation, slots] + (1 - w) * believed[slots]
    return believed


def decoy_positions(first_observations: np.ndarray, schedule: CoherentSchedule) -> np.ndarray:
    """The decoys an unskilled episode may believe: each variation's first observation, with the goal
    moved by ``schedule.fixed_goal_shift`` where every variation has the same goal."""
    decoys = first_observations.astype(np.float64)
    goals = decoys[:, GOAL_SLOTS]
    if np.all(goals == goals[0]):
        decoys[:, GOAL_SLOTS] += np.asarray(schedule.fixed_goal_shift)
    return decoys


_worker_roller = None
"""The roller of a pool worker process, built once by the pool initialiser."""
_worker_setup_error: str | None = None


def _init_worker(task: str, seed: int, source: str) -> None:
    global _worker_roller, _worker_setup_error
    try:
        _ignore_expert_warnings()
        _worker_roller = _make_roller(task, seed, source)
    except Exception as exc:  # noqa: BLE001  # raising here would make the pool re-spawn the worker forever
        _worker_setup_error = f"{type(exc).__name__}: {exc}"


def _rollout_in_worker(plan: EpisodePlan) -> dict[str, np.ndarray]:
    if _worker_roller is None:
        raise RuntimeError(f"scripted-data worker could not start ({_worker_setup_error})")
    return _worker_roller(plan)


def _check_arguments(
    spec: TaskSpec, quality: float, episodes: int | None, seed: int, workers: int, source: str = "scripted"
) -> None:
    if source not in SCRIPTED_SOURCES:
        raise ClarifyError(f"source must be one of {', '.join(SCRIPTED_SOURCES)}, got {source!r}")
    if spec.suite != "metaworld":
        raise ClarifyError(f"task {spec.name}: the {source} source covers Metaworld tasks only; use --source sac")
    max_quality = RUN_STEPS / STEPS_PER_QUALITY
    if not (np.isfinite(quality) and 0 < quality <= max_quality):
        raise ClarifyError(f"quality must be in (0, {max_quality:g}] (a run has {RUN_STEPS:,} steps), got {quality}")
    if episodes is not None and episodes < 1:
        raise ClarifyError(f"episodes must be >= 1, got {episodes}")
    check_seed(seed)  # before any worker starts: a pool whose initialiser fails re-spawns it forever
    if workers < 1:
        raise ClarifyError(f"workers must be >= 1, got {workers}")


def generate_scripted(
    task: str,
    quality: float | None = None,
    episodes: int | None = None,
    seed: int = 0,
    workers: int = 2,
    progress: bool = True,
    source: str = "scripted",
) -> OfflineDataset:
    """Roll out the spoiled scripted expert for ``task`` (Metaworld only); ``source`` is one of ``SCRIPTED_SOURCES``.

    ``quality`` defaults to the task's paper quality; ``episodes`` defaults to the full size,
    3 x quality x 100,000 / 500 episodes. The result depends on ``seed`` only, not on ``workers``.
    With ``workers > 1`` the episodes run in a forkserver pool, so a calling script needs the usual
    ``if __name__ == "__main__":`` guard.
    """
    spec = get_task(task)
    quality = spec.paper_quality if quality is None else float(quality)
    _check_arguments(spec, quality, episodes, seed, workers, source)
    plans = plan_episodes(quality, spec.horizon, episodes)

    horizon = spec.horizon
    arrays: dict[str, np.ndarray] = {}
    with ExitStack() as stack:
        if workers == 1:
            stack.enter_context(warnings.catch_warnings())  # restores the caller's filters afterwards
            _ignore_expert_warnings()
            rollouts: Iterable[dict[str, np.ndarray]] = map(_make_roller(spec.name, seed, source), plans)
        else:
            # forkserver, not fork: MuJoCo/EGL state must not be inherited from the parent.
            context = multiprocessing.get_context("forkserver")
            pool = stack.enter_context(
                context.Pool(min(workers, len(plans)), initializer=_init_worker, initargs=(spec.name, seed, source))
            )
            rollouts = pool.imap(_rollout_in_worker, plans)
        bar = tqdm(
            rollouts, total=len(plans), desc=f"{spec.name} {source} q={quality:g}", unit="ep", disable=not progress
        )
        for i, episode in enumerate(bar):
            if not arrays:  # allocate once: full-size datasets run to gigabytes, so never concatenate
                arrays = {key: np.empty((len(plans) * horizon,) + v.shape[1:], v.dtype) for key, v in episode.items()}
            for key, value in episode.items():
                arrays[key][i * horizon : (i + 1) * horizon] = value

    timeouts = np.zeros(len(arrays["rewards"]), bool)
    timeouts[horizon - 1 :: horizon] = True
    return OfflineDataset(
        task=spec.name,
        observations=arrays["observations"],
        next_observations=arrays["next_observations"],
        actions=arrays["actions"],
        rewards=arrays["rewards"],
        terminals=np.zeros_like(timeouts),
        timeouts=timeouts,
        success=arrays["success"],
        source=source,
        quality=quality,
        seed=int(seed),
        qpos=arrays["qpos"],
        qvel=arrays["qvel"],
        variation=arrays["variation"],
    )


def generate_scripted_file(
    task: str,
    out: str | os.PathLike,
    quality: float | None = None,
    episodes: int | None = None,
    seed: int = 0,
    workers: int = 2,
    progress: bool = True,
    source: str = "scripted",
) -> OfflineDataset:
    """``generate_scripted`` into the dataset file ``out``: arguments and the output location are
    checked before any episode runs, and ``<out>.lock`` is held while generating and saving, so a
    second writer of the same file is refused in one line naming the holder."""
    from clarify.data.io import check_writable, save_dataset

    spec = get_task(task)
    _check_arguments(spec, spec.paper_quality if quality is None else float(quality), episodes, seed, workers, source)
    out = check_writable(out)
    with RunLock(out, directory=False):
        dataset = generate_scripted(spec.name, quality, episodes, seed, workers, progress, source)
        save_dataset(dataset, out)
    return dataset
