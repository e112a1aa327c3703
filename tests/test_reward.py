import math

import numpy as np
import pytest
import torch
from torch import nn

from clarify.configs import RewardConfig, TeacherConfig
from clarify.data import SegmentIndex
from clarify.errors import ClarifyError
from clarify.feedback import Label, ScriptedTeacher, sample_queries
from clarify.reward import EnsembleMLP, RewardTrainer, bradley_terry_loss
from clarify.reward.ensemble import linear_bradley_terry_loss
from conftest import synthetic_dataset


def test_bradley_terry_loss_by_hand():
    r0 = torch.tensor([1.0, 0.0, 2.0])
    r1 = torch.tensor([0.0, 1.0, 2.0])
    labels = torch.tensor([Label.FIRST, Label.FIRST, Label.EQUAL])
    # -log sigmoid(1), -log sigmoid(-1), and 0.5/0.5 at a tie: log 2
    expected = (math.log(1 + math.exp(-1)) + math.log(1 + math.exp(1)) + math.log(2)) / 3
    assert bradley_terry_loss(r0, r1, labels).item() == pytest.approx(expected, rel=1e-6)
    assert bradley_terry_loss(r0[:1], r1[:1], torch.tensor([Label.SECOND])).item() == pytest.approx(
        math.log(1 + math.exp(1)), rel=1e-6
    )


def test_equal_label_is_a_half_half_target():
    r0 = torch.tensor([0.3, -1.2], requires_grad=True)
    r1 = torch.tensor([1.5, 0.4], requires_grad=True)
    first = bradley_terry_loss(r0, r1, torch.tensor([Label.FIRST] * 2))
    second = bradley_terry_loss(r0, r1, torch.tensor([Label.SECOND] * 2))
    equal = bradley_terry_loss(r0, r1, torch.tensor([Label.EQUAL] * 2))
    assert equal.item() == pytest.approx((first.item() + second.item()) / 2, rel=1e-6)
    # an "equal" target pulls the two returns together: zero gradient once they are equal
    a, b = torch.tensor([0.7], requires_grad=True), torch.tensor([0.7], requires_grad=True)
    bradley_terry_loss(a, b, torch.tensor([Label.EQUAL])).backward()
    assert a.grad.abs().item() < 1e-7 and b.grad.abs().item() < 1e-7


@pytest.mark.parametrize("activation, module", [("relu", nn.ReLU), ("leaky_relu", nn.LeakyReLU)])
def test_batched_ensemble_equals_independent_mlps(activation, module):
    config = RewardConfig(members=3, hidden_dim=16, hidden_layers=3, activation=activation)
    ensemble = EnsembleMLP(7, config, torch.Generator().manual_seed(0))
    x = torch.randn(11, 7)
    out = ensemble(x)
    assert out.shape == (3, 11)
    for k in range(3):
        layers = []
        for i, (w, b) in enumerate(zip(ensemble.weights, ensemble.biases)):
            linear = nn.Linear(w.shape[1], w.shape[2])
            linear.weight.data = w[k].T.clone()
            linear.bias.data = b[k, 0].clone()
            layers += [linear, nn.Tanh() if i == len(ensemble.weights) - 1 else module()]
        mlp = nn.Sequential(*layers)
        torch.testing.assert_close(out[k], mlp(x).squeeze(-1))
    # members get different inputs when given a (members, n, d) batch
    xs = torch.randn(3, 5, 7)
    torch.testing.assert_close(ensemble(xs)[1], ensemble(xs[1])[1])


def _setup(n=200, seed=0, **config):
    ds = synthetic_dataset(episodes=6, length=100)
    index = SegmentIndex.of(ds, 10)
    teacher = ScriptedTeacher(ds, index, TeacherConfig(skip_rate=0.0))
    queries = sample_queries(index, np.random.default_rng(seed), n)
    labels = teacher.label(queries)
    trainer = RewardTrainer(ds.view(), index, RewardConfig(**{"hidden_dim": 32, "epochs": 1, **config}), seed=seed)
    return trainer, queries, labels, teacher, index, ds


def _count_steps(trainer) -> list[int]:
    """Wraps the optimiser so every gradient step is counted."""
    count = [0]
    step = trainer.optimizer.step

    def counted(*args, **kwargs):
        count[0] += 1
        return step(*args, **kwargs)

    trainer.optimizer.step = counted
    return count


def test_no_cop_labels_never_enter_the_loss():
    trainer, queries, labels, _, _, _ = _setup(epochs=3)
    before = [p.detach().clone() for p in trainer.model.parameters()]
    stats = trainer.train(queries, np.full(len(queries), Label.NO_COP, np.int8))
    assert stats["reward_labels_used"] == 0 and stats["reward_steps"] == 0
    for a, b in zip(before, trainer.model.parameters()):
        torch.testing.assert_close(a, b)

    # Mixing no_cop labels in changes nothing: same seed, same clear labels → same model.
    mixed_queries = np.concatenate([queries, queries[:50]])
    mixed_labels = np.concatenate([labels, np.full(50, Label.NO_COP, np.int8)])
    t1 = _setup(epochs=2)[0]
    t2 = _setup(epochs=2)[0]
    t1.train(queries, labels)
    t2.train(mixed_queries, mixed_labels)
    for a, b in zip(t1.model.parameters(), t2.model.parameters()):
        torch.testing.assert_close(a, b)


def test_train_rejects_mismatched_labels():
    trainer, queries, labels, _, _, _ = _setup()
    with pytest.raises(ClarifyError):
        trainer.train(queries, labels[:-1])


def test_accuracy_counts_strict_labels_only():
    trainer, queries, labels, _, _, _ = _setup()
    returns = trainer.predict_segment_returns(queries.reshape(-1)).reshape(-1, 2)
    predicted = np.where(returns[:, 1] > returns[:, 0], Label.SECOND, Label.FIRST)
    # half the labels agree with the model, half disagree: accuracy 0.5 exactly
    strict = np.where(np.arange(len(queries)) % 2 == 0, predicted, 1 - predicted).astype(np.int8)
    assert trainer.accuracy(queries, strict) == pytest.approx(0.5)
    # equal and no_cop answers appended to the same pairs are not counted (either way would move it off 0.5)
    padded = np.concatenate([strict, np.full(len(queries), Label.EQUAL), np.full(len(queries), Label.NO_COP)])
    assert trainer.accuracy(np.concatenate([queries] * 3), padded.astype(np.int8)) == pytest.approx(0.5)
    assert math.isnan(trainer.accuracy(queries, np.full(len(queries), Label.EQUAL, np.int8)))


def test_steps_schedule_makes_exactly_n_gradient_steps():
    # 200 labels at batch 64: 4 minibatches a pass, so 7 steps is one pass and 3 steps of the next
    trainer, queries, labels, _, _, _ = _setup(schedule="steps", steps=7, batch_size=64, epochs=50)
    count = _count_steps(trainer)
    stats = trainer.train(queries, labels)
    assert count[0] == 7 and stats["reward_steps"] == 7
    assert stats["reward_epochs"] == pytest.approx(7 / 4)


def test_epochs_schedule_makes_n_passes():
    trainer, queries, labels, _, _, _ = _setup(schedule="epochs", epochs=3, batch_size=64, steps=1)
    count = _count_steps(trainer)
    seen = []
    segment_returns = trainer.segment_returns

    def recording(starts):
        if starts.dim() == 2:  # training minibatches are (members, 2b)
            seen.append(starts.detach().clone())
        return segment_returns(starts)

    trainer.segment_returns = recording
    stats = trainer.train(queries, labels)
    assert count[0] == 3 * 4 and stats["reward_steps"] == 12 and stats["reward_epochs"] == 3
    # each member sees every labelled pair exactly 3 times
    first_segments = torch.cat([s.reshape(s.shape[0], -1, 2)[..., 0] for s in seen], dim=1)
    for member in first_segments:
        values, counts = np.unique(member.numpy(), return_counts=True)
        expected_values, expected_counts = np.unique(queries[:, 0], return_counts=True)
        np.testing.assert_array_equal(values, expected_values)
        np.testing.assert_array_equal(counts, 3 * expected_counts)


def _record_lr(trainer) -> list[float]:
    """Wraps the optimiser so the learning rate of every gradient step is recorded."""
    seen = []
    step = trainer.optimizer.step

    def recorded(*args, **kwargs):
        seen.append(trainer.optimizer.param_groups[0]["lr"])
        return step(*args, **kwargs)

    trainer.optimizer.step = recorded
    return seen


def test_lr_decay_is_lire_step_lr_over_each_training():
    # 200 labels at batch 64: 4 steps an epoch; 25 epochs with the lr x 0.9 every 10 (LiRE's StepLR).
    trainer, queries, labels, _, _, _ = _setup(epochs=25, batch_size=64, lr=1e-3, lr_decay=0.9, lr_decay_epochs=10)
    seen = _record_lr(trainer)
    trainer.train(queries, labels)
    reference = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=1e-3)
    scheduler = torch.optim.lr_scheduler.StepLR(reference, step_size=10, gamma=0.9)
    expected = []
    for _ in range(25):
        expected += [reference.param_groups[0]["lr"]] * 4
        reference.step()
        scheduler.step()
    assert seen == pytest.approx(expected, rel=1e-12) and seen[-1] == pytest.approx(1e-3 * 0.81)
    trainer.train(queries, labels)  # the next training starts again from reward.lr
    assert seen[100:] == pytest.approx(expected, rel=1e-12)
    constant, queries, labels, _, _, _ = _setup(epochs=25, batch_size=64, lr=1e-3)
    seen = _record_lr(constant)
    constant.train(queries, labels)
    assert set(seen) == {1e-3}  # the default decay 1: constant


def test_early_stop_schedule_stops_at_the_first_epoch_reaching_the_threshold():
    trainer, queries, labels, _, _, _ = _setup(schedule="early_stop", epochs=40, early_stop_accuracy=0.8, batch_size=64)
    count = _count_steps(trainer)
    history = []
    accuracy = trainer.accuracy

    def recording(q, lab):
        history.append(accuracy(q, lab))
        return history[-1]

    trainer.accuracy = recording
    stats = trainer.train(queries, labels)
    per_epoch = history[:-1]  # the last call is the reported train accuracy
    assert 1 <= len(per_epoch) < 40  # it stopped early ...
    assert per_epoch[-1] >= 0.8 and all(a < 0.8 for a in per_epoch[:-1])  # ... at the first epoch reaching 0.8
    assert count[0] == 4 * len(per_epoch) and stats["reward_epochs"] == len(per_epoch)


def test_early_stop_runs_every_epoch_when_the_threshold_is_out_of_reach():
    trainer, queries, _, _, _, _ = _setup(schedule="early_stop", epochs=3, early_stop_accuracy=1.0, batch_size=64)
    # contradictory labels: each pair asked twice with opposite answers caps accuracy at 0.5
    both = np.concatenate([queries, queries])
    labels = np.concatenate([np.full(len(queries), Label.FIRST), np.full(len(queries), Label.SECOND)]).astype(np.int8)
    count = _count_steps(trainer)
    trainer.train(both, labels)
    assert count[0] == 3 * 7


@pytest.mark.parametrize("loss", ["bt", "linear_bt"])
def test_training_learns_the_preferences(loss):
    trainer, queries, labels, teacher, index, _ = _setup(n=400, epochs=15, loss=loss)
    trainer.train(queries, labels)
    assert trainer.accuracy(queries, labels) > 0.85
    starts = index.sample(np.random.default_rng(9), 300)
    predicted = trainer.predict_segment_returns(starts)
    true = teacher.segment_returns(starts)
    assert np.corrcoef(predicted, true)[0, 1] > 0.8


@pytest.mark.parametrize("loss, loss_fn", [("bt", bradley_terry_loss), ("linear_bt", linear_bradley_terry_loss)])
def test_a_training_step_descends_the_configured_loss(loss, loss_fn):
    # one step over all pairs at once (batch >= n): the member shuffles do not change the mean loss
    config = {"schedule": "steps", "steps": 1, "batch_size": 256, "loss": loss}
    trainer, queries, labels, _, index, _ = _setup(n=100, **config)
    manual = _setup(n=100, **config)[0]
    trainer.train(queries, labels)
    returns = manual.segment_returns(torch.as_tensor(queries.reshape(-1))).reshape(3, -1, 2)
    targets = torch.as_tensor(labels.astype(np.int64)).expand(3, -1)
    extra = (index.length,) if loss == "linear_bt" else ()
    (loss_fn(returns[..., 0], returns[..., 1], targets, *extra) * 3).backward()
    manual.optimizer.step()
    for a, b in zip(trainer.model.parameters(), manual.model.parameters()):
        torch.testing.assert_close(a, b)


def test_preference_probability_follows_the_loss():
    r0, r1 = torch.tensor([-3.0, 2.0]), torch.tensor([1.0, 2.0])
    bt = _setup(loss="bt")[0]
    torch.testing.assert_close(bt.preference_probability(r0, r1), torch.sigmoid(r1 - r0))
    linear = _setup(loss="linear_bt")[0]  # segments of H = 10: S' = S + 10 + 1e-5
    expected = torch.tensor([11.0 / (7.0 + 11.0), 0.5])
    torch.testing.assert_close(linear.preference_probability(r0, r1), expected, rtol=1e-5, atol=1e-6)


def test_disagreement_and_relabel():
    trainer, queries, _, _, _, ds = _setup(relabel_batch=7)
    disagreement = trainer.disagreement(queries[:17])
    assert disagreement.shape == (17,) and (disagreement >= 0).all() and disagreement.max() > 0
    rewards = trainer.relabel()
    view = ds.view()
    x = torch.as_tensor(np.concatenate([view.observations, view.actions], axis=1), dtype=torch.float32)
    with torch.no_grad():
        expected = trainer.model(x).mean(0).numpy()
    assert rewards.shape == (len(view.observations),)
    np.testing.assert_allclose(rewards, expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    "field, value", [("schedule", "passes"), ("loss", "hinge"), ("steps", -1), ("early_stop_accuracy", 0.0)]
)
def test_reward_config_rejects_bad_values(field, value):
    with pytest.raises(ClarifyError):
        RewardConfig(**{field: value})


@pytest.mark.parametrize("field, value, message", [
    ("activation", "gelu", "reward.activation must be relu or leaky_relu, got 'gelu'"),
    ("lr_decay", 0.0, "reward.lr_decay must be in (0, 1], got 0.0"),
    ("lr_decay", 1.5, "reward.lr_decay must be in (0, 1], got 1.5"),
    ("lr_decay_epochs", 0, "reward.lr_decay_epochs must be >= 1, got 0"),
    ("train_rounds", "first", "reward.train_rounds must be every or last, got 'first'"),
])
def test_reward_config_names_the_bad_lire_switch(field, value, message):
    with pytest.raises(ClarifyError) as error:
        RewardConfig(**{field: value})
    assert str(error.value) == message
