"""Scripted-expert Metaworld datasets: layout, determinism, file round trip, and that quality matters."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from clarify.data import load_dataset, save_dataset
from clarify.data.scripted import (
    COHERENT,
    SCHEDULE,
    TASK_CALIBRATION,
    Behaviour,
    behaviour_at,
    draw_habit,
    full_size_episodes,
    generate_scripted,
    plan_episodes,
)
from clarify.errors import ClarifyError
from clarify.tasks import TASKS
from clarify.tasks.envs import make_env

TASK = "dial-turn"  # the fastest Metaworld task to simulate
ARRAY_KEYS = (
    "observations", "next_observations", "actions", "rewards", "terminals", "timeouts", "success", "qpos", "qvel",
    "variation",
)


@pytest.fixture(scope="module")
def tiny():
    return generate_scripted(TASK, episodes=4, seed=7, workers=1, progress=False)


def assert_same_arrays(a, b):
    for key in ARRAY_KEYS:
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)


def test_tiny_dataset_layout(tiny):
    n = 4 * 500
    assert len(tiny) == n and tiny.n_episodes == 4
    assert tiny.observations.shape == (n, 39) and tiny.observations.dtype == np.float32
    assert tiny.next_observations.shape == (n, 39) and tiny.next_observations.dtype == np.float32
    assert tiny.next_observations_recorded
    assert tiny.actions.shape == (n, 4) and tiny.actions.dtype == np.float32
    assert tiny.rewards.shape == (n,) and tiny.rewards.dtype == np.float32
    assert tiny.success.shape == (n,) and tiny.success.dtype == np.bool_
    assert tiny.qpos.dtype == np.float64 and tiny.qvel.dtype == np.float64 and len(tiny.qpos) == len(tiny.qvel) == n
    assert tiny.variation.dtype == np.int16
    assert np.flatnonzero(tiny.timeouts).tolist() == [499, 999, 1499, 1999]
    assert not tiny.terminals.any()
    assert np.abs(tiny.actions).max() <= 1.0
    assert tiny.source == "scripted" and tiny.quality == TASKS[TASK].paper_quality and tiny.seed == 7
    per_episode_variation = tiny.variation.reshape(4, 500)
    assert (per_episode_variation == per_episode_variation[:, :1]).all()
    assert ((0 <= tiny.variation) & (tiny.variation < 50)).all()


def test_recorded_episode_replays_exactly(tiny):
    """Actions are the executed ones and qpos/qvel the state *before* each step: a replay matches."""
    env = make_env(TASK, tiny.seed)
    episode = slice(500, 1000)
    obs, _ = env.reset(options={"variation": int(tiny.variation[500])})
    for t in range(500, 1000):
        np.testing.assert_array_equal(obs, tiny.observations[t])
        qpos, qvel = env.physics_state()
        np.testing.assert_array_equal(qpos, tiny.qpos[t])
        np.testing.assert_array_equal(qvel, tiny.qvel[t])
        obs, reward, _, _, info = env.step(tiny.actions[t])
        np.testing.assert_array_equal(obs, tiny.next_observations[t])  # the env's s', also at the last step
        assert np.float32(reward) == tiny.rewards[t]
        assert info["success"] == tiny.success[t]
    assert not np.array_equal(tiny.qpos[episode][0], tiny.qpos[episode][-1])


def test_same_seed_same_data_independent_of_workers(tiny):
    again = generate_scripted(TASK, episodes=4, seed=7, workers=2, progress=False)
    assert_same_arrays(tiny, again)


def test_different_seed_different_data(tiny):
    other = generate_scripted(TASK, episodes=4, seed=8, workers=1, progress=False)
    assert not np.array_equal(tiny.actions, other.actions)
    assert not np.array_equal(tiny.observations, other.observations)


def test_round_trip_through_file(tiny, tmp_path):
    loaded = load_dataset(save_dataset(tiny, tmp_path / "tiny.h5"))
    assert_same_arrays(tiny, loaded)
    assert (loaded.task, loaded.source, loaded.quality, loaded.seed) == (TASK, "scripted", tiny.quality, 7)


def test_higher_quality_gives_better_data():
    # Quality 0.2 ends 20,000 steps into the notional run (skill ~0.02): the expert barely acts.
    # Quality 10 is a whole run (skill up to ~0.98). 12 episodes each separate them robustly.
    low = generate_scripted(TASK, quality=0.2, episodes=12, seed=0, workers=2, progress=False)
    high = generate_scripted(TASK, quality=10.0, episodes=12, seed=0, workers=2, progress=False)
    assert high.episode_success().mean() > low.episode_success().mean()
    assert high.episode_returns().mean() > 2 * low.episode_returns().mean()


def test_plan_full_size_and_subsample():
    quality = 3.5
    full = plan_episodes(quality, 500)
    assert full_size_episodes(quality, 500) == 700
    assert len(full) == 3 * 700
    small = plan_episodes(quality, 500, episodes=100)
    assert len(small) == 100
    assert [sum(p.run == run for p in small) for run in range(3)] == [34, 33, 33]
    for plans in (full, small):
        for run in range(3):
            progress = np.array([p.progress for p in plans if p.run == run])
            assert (np.diff(progress) > 0).all()  # poor to good within each run
            assert 0 < progress.min() and progress.max() < quality * 100_000
        # runs are stored one after the other
        assert [p.run for p in plans] == sorted(p.run for p in plans)
    # the subsample covers the same range of the notional run as the full size
    assert np.mean([p.progress for p in small]) == pytest.approx(np.mean([p.progress for p in full]), rel=0.01)


@pytest.mark.parametrize("task", sorted(TASK_CALIBRATION))
def test_behaviour_improves_along_the_run(task):
    warmup = behaviour_at(SCHEDULE.warmup_steps / 2, task)
    assert warmup.random_only
    steps = np.linspace(SCHEDULE.warmup_steps, 1_000_000, 50)
    behaviours = [behaviour_at(s, task) for s in steps]
    assert not any(b.random_only for b in behaviours)
    for field in ("offset_halfwidth", "noise_std", "random_share"):
        values = np.array([getattr(b, field) for b in behaviours])
        assert (np.diff(values) <= 0).all(), field
        assert values[-1] < values[0], field


def test_every_metaworld_task_is_calibrated():
    assert set(TASK_CALIBRATION) == {name for name, spec in TASKS.items() if spec.suite == "metaworld"}


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(task="walker-walk"), "--source sac"),
        (dict(task="cheetah-run"), "--source sac"),
        (dict(task="no-such-task"), "unknown task"),
        (dict(task=TASK, quality=0.0), "quality"),
        (dict(task=TASK, quality=-1.0), "quality"),
        (dict(task=TASK, quality=10.5), "quality"),
        (dict(task=TASK, quality=float("nan")), "quality"),
        (dict(task=TASK, episodes=0), "episodes"),
        (dict(task=TASK, workers=0), "workers"),
        (dict(task=TASK, seed=-1), "seed"),
        (dict(task=TASK, seed=2**32), "seed"),
        (dict(task=TASK, seed=2**32, workers=2), "seed"),  # used to re-spawn a failing worker forever
        (dict(task=TASK, seed=2**64), "seed"),
        (dict(task=TASK, seed=1.5), "seed"),
    ],
)
def test_bad_arguments(kwargs, message):
    with pytest.raises(ClarifyError, match=message):
        generate_scripted(progress=False, **kwargs)


def test_the_largest_seed_is_accepted():
    dataset = generate_scripted(TASK, episodes=1, seed=2**32 - 1, workers=1, progress=False)
    assert dataset.seed == 2**32 - 1 and len(dataset) == 500


def test_next_observations_continue_the_episode(tiny):
    inner = np.flatnonzero(~tiny.timeouts)
    np.testing.assert_array_equal(tiny.next_observations[inner], tiny.observations[inner + 1])
    ends = np.flatnonzero(tiny.timeouts)
    assert not np.array_equal(tiny.next_observations[ends], tiny.observations[ends])


def test_generate_to_file_holds_a_lock_and_checks_the_output_first(tmp_path, monkeypatch):
    import clarify.data.scripted as scripted
    from clarify.runs import RunLock

    out = tmp_path / "data" / "d.h5"
    dataset = scripted.generate_scripted_file(TASK, out, episodes=1, seed=3, workers=1, progress=False)
    assert_same_arrays(load_dataset(out), dataset)
    assert sorted(p.name for p in out.parent.iterdir()) == ["d.h5"]  # no lock or temp file left

    def must_not_generate(*args, **kwargs):
        raise AssertionError("generated before checking the output")

    monkeypatch.setattr(scripted, "generate_scripted", must_not_generate)
    with RunLock(out, directory=False), pytest.raises(ClarifyError, match="d.h5 is in use by pid"):
        scripted.generate_scripted_file(TASK, out, episodes=1, progress=False)
    with pytest.raises(ClarifyError, match="is a directory"):
        scripted.generate_scripted_file(TASK, tmp_path, episodes=1, progress=False)
    with pytest.raises(ClarifyError, match="seed"):
        scripted.generate_scripted_file(TASK, tmp_path / "new" / "d.h5", episodes=1, seed=2**32, progress=False)
    assert not (tmp_path / "new").exists()


# -- the coherent source (issue 18: bad behaviour that imitation does not average away) --------
def test_coherent_habits_follow_skill():
    rng = np.random.default_rng(0)
    skilled = Behaviour(random_only=False, offset_halfwidth=0, noise_std=0, random_share=0, skill=1.0)
    assert all(draw_habit(skilled, 3, rng) is None for _ in range(50))
    unskilled = Behaviour(random_only=False, offset_halfwidth=0, noise_std=0, random_share=0, skill=0.0)
    habits = [draw_habit(unskilled, 3, rng) for _ in range(1000)]
    assert all(h is not None and h.decoy_variation != 3 for h in habits)
    assert {h.decoy_variation for h in habits} == set(range(50)) - {3}
    weights = np.array([h.belief_weight for h in habits])
    assert weights.min() >= COHERENT.belief_low and weights.max() <= COHERENT.belief_high
    stalled = np.array([np.isfinite(h.stall_level) for h in habits])
    assert 0.15 < stalled.mean() < 0.45  # COHERENT.stall_share = 0.3
    warmup = Behaviour(random_only=True, offset_halfwidth=0, noise_std=0, random_share=0, skill=0.0)
    assert draw_habit(warmup, 3, rng) is None  # the random warm-up holds no belief at all


def test_an_unskilled_coherent_episode_works_at_the_decoy(monkeypatch):
    """With the decoy as its whole belief, the expert turns the decoy's dial: the hand ends near it."""
    from metaworld.policies import ENV_POLICY_MAP

    from clarify.data import scripted

    monkeypatch.setattr(scripted, "COHERENT", scripted.CoherentSchedule(belief_low=1.0, stall_share=0.0))
    monkeypatch.setattr(scripted, "behaviour_at", lambda progress, task: Behaviour(False, 0.0, 0.0, 0.0, skill=0.0))
    spec = TASKS[TASK]
    env = make_env(TASK, 0)
    decoys = np.stack([env.reset(options={"variation": v})[0] for v in range(50)]).astype(np.float64)
    plan = scripted.EpisodePlan(run=0, index=0, progress=50_000.0)
    episode = scripted.rollout_episode(env, ENV_POLICY_MAP[spec.env_id](), spec, plan, 0, decoys)
    clean = scripted.rollout_episode(env, ENV_POLICY_MAP[spec.env_id](), spec, plan, 0, None)  # same variation
    true_dial = episode["observations"][0, 4:6]
    np.testing.assert_array_equal(true_dial, clean["observations"][0, 4:6])
    assert clean["success"].any() and not episode["success"].any()
    # The clean expert's hand ends at the dial; the deluded one's near another variation's dial instead.
    gap = np.linalg.norm(episode["next_observations"][-1, :2] - clean["next_observations"][-1, :2])
    nearest_decoy = np.linalg.norm(decoys[:, 4:6] - episode["next_observations"][-1, :2], axis=1).min()
    assert gap > 0.05 and nearest_decoy < gap


def test_coherent_source_is_deterministic_and_labelled():
    one = generate_scripted(TASK, episodes=3, seed=5, workers=1, progress=False, source="coherent")
    two = generate_scripted(TASK, episodes=3, seed=5, workers=2, progress=False, source="coherent")
    assert_same_arrays(one, two)
    assert one.source == "coherent"
    plain = generate_scripted(TASK, episodes=3, seed=5, workers=1, progress=False)
    assert not np.array_equal(one.actions, plain.actions)


def test_subskill_source_is_coherent_with_every_unskilled_episode_stalling():
    from clarify.data import scripted

    assert scripted.SUBSKILL == dataclasses.replace(scripted.COHERENT, stall_share=1.0)
    rng = np.random.default_rng(0)
    unskilled = Behaviour(random_only=False, offset_halfwidth=0, noise_std=0, random_share=0, skill=0.0)
    habits = [draw_habit(unskilled, 3, rng, scripted.SUBSKILL) for _ in range(200)]
    assert all(h is not None and np.isfinite(h.stall_level) for h in habits)
    coherent = generate_scripted(TASK, episodes=3, seed=5, workers=1, progress=False, source="coherent")
    subskill = generate_scripted(TASK, episodes=3, seed=5, workers=1, progress=False, source="subskill")
    assert subskill.source == "subskill"
    # The same draws: same variations and first observations (only stalls can make the actions differ).
    np.testing.assert_array_equal(coherent.variation, subskill.variation)
    np.testing.assert_array_equal(coherent.observations[::500], subskill.observations[::500])


def test_wrong_goal_moves_only_a_goal_that_no_variation_moves():
    from clarify.data import scripted

    assert scripted.WRONG_GOAL == dataclasses.replace(
        scripted.SUBSKILL, decoy_slots="goal", fixed_goal_shift=(-0.15, 0.0, 0.0)
    )
    firsts = np.zeros((4, 39))
    firsts[:, 4:7] = np.arange(12).reshape(4, 3)  # objects vary
    firsts[:, 36:39] = [0.0, 0.84, 0.02]  # one goal for every variation (sweep-into's)
    moved = scripted.decoy_positions(firsts, scripted.WRONG_GOAL)
    np.testing.assert_allclose(moved[:, 36:39], [[-0.15, 0.84, 0.02]] * 4)
    np.testing.assert_array_equal(moved[:, :36], firsts[:, :36])  # objects and the rest as they were
    np.testing.assert_array_equal(scripted.decoy_positions(firsts, scripted.SUBSKILL), firsts)  # no shift
    firsts[1, 36] = 0.1  # a goal that varies (dial-turn's) is every variation's own
    np.testing.assert_array_equal(scripted.decoy_positions(firsts, scripted.WRONG_GOAL), firsts)


def test_the_wrong_goal_belief_leaves_the_objects_where_they_are():
    from clarify.data import scripted

    obs = np.arange(39, dtype=np.float32)
    decoys = np.full((2, 39), 100.0)
    habit = scripted.Habit(decoy_variation=1, belief_weight=0.75, stall_level=float("inf"))
    goal_only = scripted.believe(obs, habit, decoys, scripted.WRONG_GOAL)
    expected = obs.astype(np.float64)
    expected[36:39] = 0.75 * 100.0 + 0.25 * obs[36:39]
    np.testing.assert_array_equal(goal_only, expected)  # objects (4:7, 11:14) seen right, the goal wrong
    both = scripted.believe(obs, habit, decoys, scripted.SUBSKILL)
    np.testing.assert_array_equal(both[[4, 5, 6, 11, 12, 13]], 0.75 * 100.0 + 0.25 * obs[[4, 5, 6, 11, 12, 13]])
    np.testing.assert_array_equal(both[36:39], expected[36:39])


def test_wrong_goal_draws_what_subskill_draws():
    subskill = generate_scripted(TASK, episodes=3, seed=5, workers=1, progress=False, source="subskill")
    wrong_goal = generate_scripted(TASK, episodes=3, seed=5, workers=1, progress=False, source="wrong-goal")
    assert wrong_goal.source == "wrong-goal"
    np.testing.assert_array_equal(subskill.variation, wrong_goal.variation)
    np.testing.assert_array_equal(subskill.observations[::500], wrong_goal.observations[::500])


def test_an_unskilled_subskill_episode_stops_at_its_plateau(monkeypatch):
    """Against a schedule that never stalls, the episode is the same until its reward first reaches a
    plateau level in [1, 6], and holds still after (SUBSKILL.stall_low/high x Metaworld's max reward 10)."""
    from metaworld.policies import ENV_POLICY_MAP

    from clarify.data import scripted

    monkeypatch.setattr(scripted, "behaviour_at", lambda progress, task: Behaviour(False, 0.0, 0.0, 0.0, skill=0.0))
    spec = TASKS[TASK]
    env = make_env(TASK, 0)
    decoys = np.stack([env.reset(options={"variation": v})[0] for v in range(50)]).astype(np.float64)
    plan = scripted.EpisodePlan(run=0, index=0, progress=50_000.0)
    expert = ENV_POLICY_MAP[spec.env_id]()
    never = scripted.CoherentSchedule(stall_share=0.0)
    moving = scripted.rollout_episode(env, expert, spec, plan, 0, decoys, never)
    stalled = scripted.rollout_episode(env, expert, spec, plan, 0, decoys, scripted.SUBSKILL)
    differs = np.flatnonzero((moving["actions"] != stalled["actions"]).any(axis=1))
    assert len(differs), "the subskill episode never stalled"
    first = differs[0]
    assert stalled["rewards"][first - 1] >= 1.0 and stalled["rewards"][: first - 1].max() < 6.0
    np.testing.assert_array_equal(moving["observations"][:first], stalled["observations"][:first])


def test_unknown_source_is_refused():
    message = "source must be one of scripted, coherent, subskill, wrong-goal, got 'noisy'"
    with pytest.raises(ClarifyError, match=message):
        generate_scripted(TASK, episodes=1, seed=0, workers=1, progress=False, source="noisy")
