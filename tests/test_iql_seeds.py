"""IQL with seeds batched: every seed of a ``SeedsIQL`` / ``train_iql_seeds`` run is its ``FastIQL``
/ ``train_iql`` run alone, bit for bit (initial weights, losses, parameters, Adam's state, the
policy, the curve, the checkpoints and their resume), and a mixed-up seed is seen."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from clarify.errors import ClarifyError
from clarify.policy.iql import IQLConfig, TransitionSampler, make_learner, train_iql
from clarify.policy.iql_seeds import SeedsIQL, train_iql_seeds
from conftest import assert_same_state, random_iql_batch

OBS_DIM, ACT_DIM = 7, 3
SEEDS = (3, 0, 7)  # not in order, not from 0: a seed is its number, not its position
_EXACT = dict(matmul_precision="float32", compile="never")


def _transitions(n: int = 400) -> torch.Tensor:
    return random_iql_batch(n, OBS_DIM, ACT_DIM)


def _samplers(transitions: torch.Tensor, config: IQLConfig) -> list[TransitionSampler]:
    """Each seed's sampler as ``train_iql`` builds it (generator seeded ``seed + 1``)."""
    return [TransitionSampler(transitions, config.batch_size, torch.Generator().manual_seed(s + 1)) for s in SEEDS]


_UPDATES = 50


@pytest.mark.parametrize(
    "config",
    [
        IQLConfig(hidden_dim=32, batch_size=64, num_updates=_UPDATES, **_EXACT),
        IQLConfig(hidden_dim=32, batch_size=64, num_updates=_UPDATES, value_lr=1e-3, actor="deterministic", **_EXACT),
        IQLConfig(hidden_dim=16, batch_size=32, num_updates=_UPDATES, n_hidden=3, **_EXACT),
        IQLConfig(hidden_dim=16, batch_size=32, num_updates=_UPDATES, matmul_precision="bfloat16", compile="never"),
    ],
    ids=["gaussian", "deterministic-own-value-group", "three-hidden", "bf16-matmuls"],
)
def test_every_seed_equals_its_run_alone_bit_for_bit(config):
    """S seeds stacked: each seed's initial state, its losses at every update and its parameters
    (targets included) and Adam's state after ``_UPDATES`` updates equal its ``FastIQL`` run's
    alone (``make_learner(seed=s)`` on batches from ``TransitionSampler`` seeded s + 1), exactly.
    The seeds' runs differ from each other, so a seed given another's init or batches fails."""
    transitions = _transitions()
    global_state = torch.get_rng_state()
    batched = SeedsIQL(OBS_DIM, ACT_DIM, config, SEEDS)
    assert torch.equal(torch.get_rng_state(), global_state)  # every draw from the seeds' own generators
    alone = [make_learner(OBS_DIM, ACT_DIM, config, seed=s) for s in SEEDS]
    for i, learner in enumerate(alone):
        assert_same_state(batched.seed_state_dict(i), learner.state_dict(), f"seed {SEEDS[i]} initial")
    batched_samplers, own_samplers = _samplers(transitions, config), _samplers(transitions, config)
    for step in range(_UPDATES):
        losses = batched.update(torch.stack([sampler.sample() for sampler in batched_samplers]))
        assert losses.shape == (len(SEEDS), 3)
        for i, (learner, sampler) in enumerate(zip(alone, own_samplers)):
            assert_same_state(losses[i], learner.update(sampler.sample()), f"seed {SEEDS[i]} losses at update {step}")
    for i, learner in enumerate(alone):
        assert_same_state(batched.seed_state_dict(i), learner.state_dict(), f"seed {SEEDS[i]} after {_UPDATES} updates")
        for (weight, bias), (own_weight, own_bias) in zip(batched.actor_layers(i), learner.actor_layers()):
            assert torch.equal(weight, own_weight) and torch.equal(bias, own_bias)
    finals = [learner.state_dict()["params"]["w1"] for learner in alone]
    assert not torch.equal(finals[0], finals[1]) and not torch.equal(finals[1], finals[2])


def _toy_dataset(n: int = 400, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, OBS_DIM)).astype(np.float32)
    actions = np.clip(np.tanh(obs[:, :ACT_DIM]) + 0.5 * rng.normal(size=(n, ACT_DIM)), -1, 1).astype(np.float32)
    rewards = (1.0 - np.abs(actions - np.tanh(obs[:, :ACT_DIM])).mean(1)).astype(np.float32)
    next_obs = (0.9 * obs + 0.1 * rng.normal(size=obs.shape)).astype(np.float32)
    return dict(observations=obs, actions=actions, rewards=rewards, next_observations=next_obs,
                terminals=np.zeros(n, bool))


def test_train_iql_seeds_returns_each_seeds_train_iql_result():
    """One ``IQLResult`` per seed, in order, each equal to ``train_iql(seed=s)``'s: its curve (scored
    by its own ``evaluate`` callback on its own policy), the losses ``on_eval`` is told, the loss
    log and the final policy."""
    config = IQLConfig(hidden_dim=16, batch_size=32, num_updates=30, eval_every=10, log_every=7, **_EXACT)
    data = _toy_dataset()
    probe = data["observations"][:8]

    def callbacks(seed: int, log: list):
        def evaluate(act, step):
            return float(act(probe).sum()) + 1000 * seed  # every actor parameter, and whose callback it is

        return evaluate, lambda step, score, losses: log.append((step, score, losses))

    logs: list[list] = [[] for _ in SEEDS]
    evaluates, on_evals = zip(*(callbacks(seed, log) for seed, log in zip(SEEDS, logs)))
    results = train_iql_seeds(**data, config=config, seeds=SEEDS, evaluate=evaluates, on_eval=on_evals, progress=False)
    assert len(results) == len(SEEDS)
    for seed, result, log in zip(SEEDS, results, logs):
        own_log: list = []
        evaluate, on_eval = callbacks(seed, own_log)
        alone = train_iql(**data, config=config, seed=seed, evaluate=evaluate, on_eval=on_eval, progress=False)
        assert [step for step, _ in result.curve] == [10, 20, 30]
        assert result.curve == alone.curve, seed
        assert log == own_log, seed
        assert result.loss_history == alone.loss_history and result.losses == alone.losses, seed
        assert_same_state(result.policy.state_dict(), alone.policy.state_dict(), f"seed {seed} policy")
        assert result.matmul_dtype == "float32" and result.train_time_s > 0
    assert results[0].curve != results[1].curve


def test_mixed_up_seeds_are_refused():
    config = IQLConfig(hidden_dim=16, batch_size=32, num_updates=2, **_EXACT)
    with pytest.raises(ClarifyError, match=r"SeedsIQL needs at least one seed and distinct seeds, got \[1, 1\]"):
        SeedsIQL(OBS_DIM, ACT_DIM, config, [1, 1])
    with pytest.raises(ClarifyError, match="train_iql_seeds: 1 evaluate entries for 3 seeds"):
        train_iql_seeds(**_toy_dataset(), config=config, seeds=SEEDS, evaluate=[lambda act, step: 0.0])


_RESUME_CONFIG = IQLConfig(hidden_dim=16, batch_size=32, num_updates=40, eval_every=10, log_every=7, **_EXACT)


def _scorer(seed: int, probe: np.ndarray):
    return lambda act, step: float(act(probe).sum()) + 1000 * seed


def _seeds_run(data, **kwargs):
    states: list[list[dict]] = [[] for _ in SEEDS]
    results = train_iql_seeds(
        **data, config=_RESUME_CONFIG, seeds=SEEDS, progress=False,
        evaluate=[_scorer(seed, data["observations"][:8]) for seed in SEEDS],
        on_checkpoint=[own.append for own in states], **kwargs,
    )
    return results, states


def test_each_seeds_checkpoints_are_its_train_iql_checkpoints_and_resume_exactly(tmp_path):
    """At every evaluation point each seed hands its ``on_checkpoint`` the ``clarify.iql.v1`` state
    its ``train_iql`` run writes, bit for bit; resuming the seeds from their states halfway ends
    where the uninterrupted run ends, and so does ``train_iql`` resumed from one seed's state."""
    data = _toy_dataset()
    full, states = _seeds_run(data)
    for seed, own_states in zip(SEEDS, states):
        alone: list[dict] = []
        train_iql(**data, config=_RESUME_CONFIG, seed=seed, progress=False, on_checkpoint=alone.append,
                  evaluate=_scorer(seed, data["observations"][:8]))
        assert [state["step"] for state in own_states] == [10, 20, 30, 40]
        assert_same_state(own_states, alone, f"seed {seed} checkpoints")

    torch.save([own[1] for own in states], tmp_path / "halfway.pt")
    halfway = torch.load(tmp_path / "halfway.pt", weights_only=True)
    resumed, resumed_states = _seeds_run(data, resume=halfway)
    for seed, result, expected in zip(SEEDS, resumed, full):
        assert result.resumed_from == 20 and result.curve == expected.curve and len(result.curve) == 4, seed
        assert result.loss_history == expected.loss_history and result.losses == expected.losses, seed
        assert_same_state(result.policy.state_dict(), expected.policy.state_dict(), f"seed {seed} policy")
    assert_same_state([own[-1] for own in resumed_states], [own[-1] for own in states])

    alone_resumed = train_iql(**data, config=_RESUME_CONFIG, seed=SEEDS[1], progress=False, resume=halfway[1],
                              evaluate=_scorer(SEEDS[1], data["observations"][:8]))
    assert alone_resumed.curve == full[1].curve
    assert_same_state(alone_resumed.policy.state_dict(), full[1].policy.state_dict())


def test_resuming_refuses_states_of_other_seeds_or_steps():
    data = _toy_dataset()
    _, states = _seeds_run(data)
    with pytest.raises(ClarifyError, match="IQL checkpoint is from another run: seed 0 != 3"):
        _seeds_run(data, resume=[states[1][1], states[0][1], states[2][1]])
    with pytest.raises(ClarifyError, match=r"the seeds' checkpoints are at different steps \[20, 30\]"):
        _seeds_run(data, resume=[states[0][1], states[1][2], states[2][1]])


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # raised inside torch.compile's imports
def test_compiled_seeds_follow_each_seeds_compiled_run_alone():
    """With the loss gradients compiled (``compile="always"``), each seed's parameters and Adam's
    state still equal its compiled ``FastIQL`` run's alone exactly, but the actor loss it reports
    may differ by fp32 rounding (measured: up to 1.2e-6 over 50 updates; over 10, only the actor
    loss differed, at 3-7 updates of 10 for each seed): inductor compiles the vmapped losses as
    kernels over [S, B] whose reduction of the AWR-weighted NLL over the batch sums in another
    order than the single run's kernel over [B]. The losses are bounded instead, by the tolerance
    tests/test_iql.py holds the fast learner to against CORL's; a mixed-up seed is far outside it."""
    config = IQLConfig(hidden_dim=32, batch_size=64, num_updates=10, matmul_precision="float32", compile="always")
    transitions = _transitions()
    batched = SeedsIQL(OBS_DIM, ACT_DIM, config, SEEDS)
    alone = [make_learner(OBS_DIM, ACT_DIM, config, seed=s) for s in SEEDS]
    batched_samplers, own_samplers = _samplers(transitions, config), _samplers(transitions, config)
    for step in range(10):
        losses = batched.update(torch.stack([sampler.sample() for sampler in batched_samplers]))
        for i, (learner, sampler) in enumerate(zip(alone, own_samplers)):
            own = learner.update(sampler.sample())
            torch.testing.assert_close(losses[i], own, rtol=1e-5, atol=1e-6, msg=f"seed {SEEDS[i]} at {step}")
    assert batched._loss_gradients.compiled is not None and batched.compile_s > 0  # it did not fall back
    assert all(learner._loss_gradients.compiled is not None for learner in alone)
    for i, learner in enumerate(alone):
        assert_same_state(batched.seed_state_dict(i), learner.state_dict(), f"seed {SEEDS[i]}")
