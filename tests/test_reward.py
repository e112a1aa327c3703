import math

import numpy as np
import pytest
import torch
from torch import nn

from clarify.data import SegmentIndex
from clarify.feedback import FIRST, NO_COP, SECOND, PreferenceBuffer, ScriptedTeacher, TeacherConfig, sample_queries
from clarify.feedback.teacher import EQUAL
from clarify.reward import EnsembleMLP, RewardConfig, RewardTrainer, bradley_terry_loss

from conftest import synthetic_dataset


def test_bradley_terry_loss_by_hand():
    r0 = torch.tensor([1.0, 0.0, 2.0])
    r1 = torch.tensor([0.0, 1.0, 2.0])
    labels = torch.tensor([FIRST, FIRST, EQUAL])
    # -log sigmoid(1), -log sigmoid(-1), and 0.5/0.5 at a tie: log 2
    expected = (math.log(1 + math.exp(-1)) + math.log(1 + math.exp(1)) + math.log(2)) / 3
    assert bradley_terry_loss(r0, r1, labels).item() == pytest.approx(expected, rel=1e-6)
    assert bradley_terry_loss(r0[:1], r1[:1], torch.tensor([SECOND])).item() == pytest.approx(
        math.log(1 + math.exp(1)), rel=1e-6
    )


def test_batched_ensemble_equals_independent_mlps():
    config = RewardConfig(members=3, hidden_dim=16, hidden_layers=3)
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
            layers += [linear, nn.Tanh() if i == len(ensemble.weights) - 1 else nn.ReLU()]
        mlp = nn.Sequential(*layers)
        torch.testing.assert_close(out[k], mlp(x).squeeze(-1))
    # members get different inputs when given a (members, n, d) batch
    xs = torch.randn(3, 5, 7)
    torch.testing.assert_close(ensemble(xs)[1], ensemble(xs[1])[1])


def _trainer_and_buffer(labels_fn=None, n=200, seed=0):
    ds = synthetic_dataset(episodes=6, length=100)
    index = SegmentIndex.of(ds, 10)
    teacher = ScriptedTeacher(ds, index, TeacherConfig(skip_rate=0.0))
    rng = np.random.default_rng(seed)
    queries = sample_queries(index, rng, n)
    labels = teacher.label(queries) if labels_fn is None else labels_fn(queries)
    buffer = PreferenceBuffer()
    buffer.add(queries, labels, 0)
    trainer = RewardTrainer(ds.view(), index, RewardConfig(hidden_dim=32, epochs=1), seed=seed)
    return trainer, buffer, teacher, index


def test_no_cop_labels_never_enter_the_loss():
    trainer, buffer, _, _ = _trainer_and_buffer()
    before = [p.detach().clone() for p in trainer.model.parameters()]
    only_no_cop = PreferenceBuffer()
    only_no_cop.add(buffer.queries, np.full(len(buffer), NO_COP), 0)
    stats = trainer.train(only_no_cop, epochs=3)
    assert stats["reward_labels_used"] == 0
    for a, b in zip(before, trainer.model.parameters()):
        torch.testing.assert_close(a, b)

    # Mixing no_cop labels into a buffer changes nothing: same seed, same clear labels → same model.
    mixed = PreferenceBuffer()
    mixed.add(buffer.queries, buffer.label, 0)
    mixed.add(buffer.queries[:50], np.full(50, NO_COP), 1)
    t1, _, _, _ = _trainer_and_buffer()
    t2, _, _, _ = _trainer_and_buffer()
    t1.train(buffer, epochs=2)
    t2.train(mixed, epochs=2)
    for a, b in zip(t1.model.parameters(), t2.model.parameters()):
        torch.testing.assert_close(a, b)


def test_training_learns_the_preferences():
    trainer, buffer, teacher, index = _trainer_and_buffer(n=400)
    starts = index.sample(np.random.default_rng(9), 300)
    trainer.train(buffer, epochs=15)
    assert trainer.accuracy(buffer) > 0.85
    predicted = trainer.predict_segment_returns(starts)
    true = teacher.segment_returns(starts)
    assert np.corrcoef(predicted, true)[0, 1] > 0.8


def test_disagreement_and_relabel_shapes():
    trainer, buffer, _, index = _trainer_and_buffer()
    queries = buffer.queries[:17]
    disagreement = trainer.preference_disagreement(queries)
    assert disagreement.shape == (17,) and (disagreement >= 0).all()
    obs = np.zeros((5, 39), np.float32)
    act = np.zeros((5, 4), np.float32)
    rewards = trainer.relabel(obs, act)
    assert rewards.shape == (5,) and np.all(np.abs(rewards) < 1)
