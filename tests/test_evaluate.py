"""Evaluation rollouts: well-formed results, determinism, and the success / return metrics."""

from __future__ import annotations

import numpy as np
import pytest

from clarify.errors import ClarifyError
from clarify.policy.evaluate import PolicyEvaluator, episode_seeds, evaluate_policy


def _zero_policy(act_dim: int):
    return lambda obs: np.zeros((len(obs), act_dim), np.float32)


def _state_dependent_policy(obs_dim: int, act_dim: int):
    """A fixed, deterministic, observation-dependent policy (so the trajectory matters)."""
    weights = np.random.default_rng(0).normal(size=(obs_dim, act_dim)).astype(np.float32)
    return lambda obs: np.tanh(obs @ weights)


def test_metaworld_result_is_well_formed_and_deterministic():
    act = _state_dependent_policy(39, 4)
    with PolicyEvaluator("drawer-open", episodes=3, seed=5, num_envs=2) as evaluator:
        first = evaluator.run(act)
        # The same seed replays the same episodes exactly, also in the reused environments ...
        assert evaluator.run(act) == first
    assert first["metric"] == "success_rate" and first["task"] == "drawer-open"
    assert first["score"] == first["success_rate"]
    assert 0.0 <= first["success_rate"] <= 100.0
    assert len(first["returns"]) == len(first["successes"]) == 3
    assert first["lengths"] == [500, 500, 500]
    assert all(np.isfinite(first["returns"])) and all(r > 0 for r in first["returns"])
    assert first["success_rate"] == pytest.approx(100.0 * np.mean(first["successes"]))
    # ... and with another number of envs up to the rounding of batched matmuls in act_fn.
    other = evaluate_policy("drawer-open", act, episodes=3, seed=5, num_envs=3)
    assert other["returns"] == pytest.approx(first["returns"], rel=1e-6)
    assert other["successes"] == first["successes"]
    # Another seed draws other task variations, so other returns.
    assert evaluate_policy("drawer-open", act, episodes=3, seed=6, num_envs=3)["returns"] != first["returns"]


@pytest.mark.filterwarnings("ignore:Constant.*may be too high")
def test_scripted_expert_succeeds_and_zero_policy_does_not():
    from metaworld.policies import ENV_POLICY_MAP

    expert = ENV_POLICY_MAP["drawer-open-v3"]()
    expert_act = lambda obs: np.clip(np.stack([expert.get_action(o) for o in obs]), -1, 1)  # noqa: E731
    with PolicyEvaluator("drawer-open", episodes=2, seed=0, num_envs=2, stop_on_success=True) as evaluator:
        assert evaluator(expert_act, 0) == 100.0
        assert all(n < 500 for n in evaluator.last_result["lengths"])  # stopped at the first success
        assert evaluator(_zero_policy(4)) == 0.0


def test_dmc_scores_mean_return():
    result = evaluate_policy("cheetah-run", _zero_policy(6), episodes=2, seed=0, num_envs=2)
    assert result["metric"] == "return" and "success_rate" not in result
    assert result["score"] == result["mean_return"] == pytest.approx(np.mean(result["returns"]))
    assert result["lengths"] == [1000, 1000]


def test_evaluator_reuses_its_envs_and_replays_the_same_episodes():
    act = _state_dependent_policy(24, 6)
    with PolicyEvaluator("walker-walk", episodes=3, seed=1, num_envs=2) as evaluator:
        a = evaluator.run(act)
        b = evaluator.run(act)
    assert a == b
    assert len(set(a["returns"])) == 3  # three different episodes


def test_bad_policy_output_and_episode_count_raise():
    with pytest.raises(ClarifyError, match="act_fn returned shape"):
        evaluate_policy("cheetah-run", lambda obs: np.zeros((len(obs), 2)), episodes=1)
    with pytest.raises(ClarifyError, match="episodes"):
        evaluate_policy("cheetah-run", _zero_policy(6), episodes=0)


def test_episode_seeds_are_a_function_of_the_seed():
    assert np.array_equal(episode_seeds(3, 5), episode_seeds(3, 5))
    assert not np.array_equal(episode_seeds(3, 5), episode_seeds(4, 5))
    assert np.array_equal(episode_seeds(3, 5)[:2], episode_seeds(3, 2))


def _fixed_goal_set(task: str, seed: int) -> np.ndarray:
    import pickle

    from clarify.tasks.envs import make_env

    env = make_env(task, seed)
    try:
        return np.array([pickle.loads(t.data)["rand_vec"] for t in env._variations])
    finally:
        env.close()


def test_fresh_goals_are_the_same_in_every_evaluation_and_not_limited_to_the_50_variations():
    act = _zero_policy(4)
    with PolicyEvaluator("dial-turn", episodes=4, seed=2, num_envs=2) as evaluator:
        assert evaluator.goals == "fresh"  # what the authors evaluated on (docs/datasets.md)
        first = evaluator.run(act)
        assert evaluator.run(act)["goals"] == first["goals"]
    again = evaluate_policy("dial-turn", act, episodes=4, seed=2, num_envs=4)
    assert again["goals"] == first["goals"] and again["returns"] == pytest.approx(first["returns"], rel=1e-6)
    goals = np.array(first["goals"])
    assert len(np.unique(goals, axis=0)) == 4
    fixed_set = _fixed_goal_set("dial-turn", 2)
    assert (np.abs(goals[:, None] - fixed_set[None]).sum(-1).min(1) > 1e-6).all()
    other = evaluate_policy("dial-turn", act, episodes=4, seed=3, num_envs=2)
    assert not np.array_equal(np.array(other["goals"]), goals)


def test_fixed_goals_come_from_the_50_variations():
    result = evaluate_policy("dial-turn", _zero_policy(4), episodes=4, seed=2, num_envs=2, goals="fixed")
    goals = np.array(result["goals"])
    assert (np.abs(goals[:, None] - _fixed_goal_set("dial-turn", 2)[None]).sum(-1).min(1) == 0).all()


@pytest.mark.parametrize("kwargs, message", [(dict(seed=2**32), "evaluation seed"), (dict(seed=-1), "evaluation seed"),
                                             (dict(goals="random"), "goals")])
def test_bad_evaluator_settings_are_refused(kwargs, message):
    with pytest.raises(ClarifyError, match=message):
        PolicyEvaluator("dial-turn", episodes=1, **kwargs)
