"""Preference Transformer: the weighted-sum score, learning a synthetic preference, relabelling, checkpoints."""

import io

import numpy as np
import pytest
import torch

from clarify.data.segments import SegmentIndex
from clarify.errors import ClarifyError
from clarify.feedback.labels import Label
from clarify.reward.pt import PTConfig, PTRewardModel, preference_cross_entropy, warmup_cosine_lr
from conftest import synthetic_dataset

TINY = {"embed_dim": 32, "n_heads": 2, "attention_dim": 16, "batch_size": 32, "epochs": 5}


def _model(length=10, seed=0, dataset_kwargs=None, **config):
    data = synthetic_dataset(**(dataset_kwargs or {"episodes": 3, "length": 60, "obs_dim": 5, "act_dim": 2}))
    view = data.view()
    segments = SegmentIndex.of(view, length)
    return data, segments, PTRewardModel(view, segments, PTConfig(**{**TINY, **config}), seed=seed)


def test_weights_sum_to_one_and_score_is_their_weighted_sum():
    _, segments, pt = _model()
    with torch.no_grad():  # sharpen the attention so that a plain mean of the rewards would differ
        pt.model.preference_head.weight[:-1] *= 300.0
    pt.model.train()  # with dropout too: the identity is structural
    starts = segments.starts[:7]
    states, actions = pt._gather(torch.as_tensor(starts))
    rewards, weights, scores = pt.model(states, actions, torch.Generator().manual_seed(3))
    assert torch.allclose(weights.sum(-1), torch.ones(7), atol=1e-5)
    assert torch.allclose(scores, (weights * rewards).sum(-1), atol=1e-6)
    # psi = (1/H) sum_i sum_j alpha_ij r_j: rebuild alpha from the head and compare.
    pt.model.eval()
    rewards, weights, scores = pt.model(states, actions)
    head = pt.model.preference_head(pt.model.step_features(states, actions))
    d = pt.config.attention_dim
    alpha = torch.softmax(head[..., :d] @ head[..., d : 2 * d].transpose(1, 2) / d**0.5, dim=-1)
    assert torch.allclose(scores, (alpha @ head[..., -1:]).squeeze(-1).mean(-1), atol=1e-6)
    assert (scores - rewards.mean(-1)).abs().max() > 1e-3  # the weights matter


def test_cross_entropy_targets():
    s0, s1 = torch.tensor([2.0, 0.0, 1.0]), torch.tensor([0.0, 2.0, 1.0])
    labels = torch.tensor([Label.FIRST, Label.SECOND, Label.EQUAL])
    expected = torch.stack([F_softplus(-2.0), F_softplus(-2.0), torch.tensor(np.log(2.0), dtype=torch.float32)])
    for i in range(3):
        assert preference_cross_entropy(s0[i : i + 1], s1[i : i + 1], labels[i : i + 1]) == pytest.approx(
            float(expected[i]), abs=1e-6
        )
    # EQUAL pulls the scores together: its gradient vanishes only at psi_0 = psi_1.
    a = torch.tensor([1.5], requires_grad=True)
    preference_cross_entropy(a, torch.tensor([0.0]), torch.tensor([Label.EQUAL])).backward()
    assert a.grad.item() > 0


def F_softplus(x: float) -> torch.Tensor:
    return torch.nn.functional.softplus(torch.tensor(x))


def test_learns_a_synthetic_preference_and_ignores_no_cop():
    # Reward of a transition: its first state coordinate; the teacher prefers the higher sum.
    data = synthetic_dataset(episodes=4, length=80, obs_dim=4, act_dim=2, seed=1)
    view = data.view()
    segments = SegmentIndex.of(view, 8)
    true_return = segments.segment_sums(data.observations[:, 0], segments.starts)
    rng = np.random.default_rng(0)
    pick = rng.integers(len(segments), size=(300, 2))
    queries = segments.starts[pick]
    labels = np.where(true_return[pick[:, 0]] > true_return[pick[:, 1]], Label.FIRST, Label.SECOND).astype(np.int8)
    labels[:100] = Label.NO_COP
    pt = PTRewardModel(view, segments, PTConfig(**{**TINY, "epochs": 40, "dropout": 0.0, "lr": 1e-3}), seed=0)
    metrics = pt.train(queries, labels)
    assert metrics["reward_labels_used"] == 200
    test = rng.integers(len(segments), size=(400, 2))
    scores = pt.predict_segment_returns(segments.starts[test].reshape(-1)).reshape(-1, 2)
    truth = true_return[test[:, 1]] > true_return[test[:, 0]]
    assert ((scores[:, 1] > scores[:, 0]) == truth).mean() > 0.8


def test_only_no_cop_labels_train_nothing():
    _, segments, pt = _model()
    before = {k: v.clone() for k, v in pt.model.state_dict().items()}
    metrics = pt.train(segments.starts[:4].reshape(2, 2), np.full(2, Label.NO_COP, np.int8))
    assert metrics["reward_labels_used"] == 0 and pt.steps_done == 0
    assert all(torch.equal(before[k], v) for k, v in pt.model.state_dict().items())


def test_relabel_uses_windows_ending_at_t_inside_one_episode():
    data, _segments, pt = _model(length=10, dataset_kwargs={"episodes": 3, "length": 25, "obs_dim": 5, "act_dim": 2})
    pt.model.train()  # relabel must switch to eval itself
    rewards = pt.relabel()
    assert rewards.shape == (len(data.observations),) and rewards.dtype == np.float32
    assert pt.model.training
    pt.model.eval()
    H = 10
    for t in [0, 3, 9, 10, 24, 25, 30, 40, 74]:
        e = (t // 25) * 25
        lo = max(e, t - H + 1)
        states, actions = pt._gather(torch.tensor([lo]))
        k = t - lo + 1
        with torch.no_grad():
            direct = pt.model.step_rewards(pt.model.step_features(states[:, :k], actions[:, :k]))[0, -1]
        assert rewards[t] == pytest.approx(float(direct), abs=1e-5), t
    # No cross-episode context: changing the previous episode leaves the next episode's rewards unchanged.
    pt._states[:25] += 5.0
    changed = pt.relabel()
    np.testing.assert_allclose(changed[25:], rewards[25:], atol=1e-5)
    assert not np.allclose(changed[:25], rewards[:25])


def test_warmup_cosine_is_pt_schedule_by_hand():
    # 100 steps from 1e-4, 10 of warm-up to the 1e-3 peak, then a half cosine back to 1e-4.
    lr = [warmup_cosine_lr(k, 100, 1e-4, 10.0, 0.1) for k in range(101)]
    assert lr[0] == pytest.approx(1e-4) and lr[5] == pytest.approx(5.5e-4) and lr[10] == pytest.approx(1e-3)
    assert lr[55] == pytest.approx(5.5e-4) and lr[100] == pytest.approx(1e-4)
    assert lr[32] == pytest.approx(1e-4 + 9e-4 * 0.5 * (1 + np.cos(np.pi * 22 / 90)))
    assert all(a < b for a, b in zip(lr[:10], lr[1:11])) and all(a > b for a, b in zip(lr[10:100], lr[11:101]))
    assert warmup_cosine_lr(0, 7, 1e-4, 10.0, 0.0) == pytest.approx(1e-3)  # no warm-up: starts at the peak


def _record_lr(pt) -> list[float]:
    seen = []
    step = pt.optimizer.step

    def recorded(*args, **kwargs):
        seen.append(pt.optimizer.param_groups[0]["lr"])
        return step(*args, **kwargs)

    pt.optimizer.step = recorded
    return seen


def test_training_follows_the_configured_lr_schedule():
    _, segments, pt = _model(lr=1e-4, epochs=6, lr_schedule="warmup_cosine", lr_warmup_fraction=0.2)
    queries = segments.starts[np.random.default_rng(0).integers(len(segments), size=(70, 2))]
    labels = np.full(70, Label.FIRST, np.int8)
    seen = _record_lr(pt)
    pt.train(queries, labels)  # 70 labels at batch 32: 3 steps an epoch, 18 in all
    assert seen == pytest.approx([warmup_cosine_lr(k, 18, 1e-4, 10.0, 0.2) for k in range(18)], rel=1e-12)
    assert max(seen) == pytest.approx(1e-3)
    pt.train(queries, labels)  # each training runs the schedule again
    assert seen[18:] == pytest.approx(seen[:18], rel=1e-12)
    _, _, constant = _model(lr=1e-4, epochs=6)
    seen = _record_lr(constant)
    constant.train(queries, labels)
    assert set(seen) == {1e-4}  # the default: constant
    assert constant.trains_every_round and not _model(train_rounds="last")[2].trains_every_round


@pytest.mark.parametrize("field, value, message", [
    ("lr_schedule", "cosine", "pt.lr_schedule must be constant or warmup_cosine, got 'cosine'"),
    ("lr_warmup_fraction", 1.0, "pt.lr_warmup_fraction must be in [0, 1), got 1.0"),
    ("lr_peak_multiplier", 0.5, "pt.lr_peak_multiplier must be >= 1, got 0.5"),
    ("train_rounds", "first", "pt.train_rounds must be every or last, got 'first'"),
])
def test_schedule_settings_are_checked(field, value, message):
    with pytest.raises(ClarifyError) as error:
        PTConfig(**{field: value})
    assert str(error.value) == message


def test_disagreement_is_refused():
    _, segments, pt = _model()
    with pytest.raises(ClarifyError, match="no ensemble"):
        pt.disagreement(segments.starts[:2].reshape(1, 2))


def test_invalid_queries_and_config():
    _, segments, pt = _model()
    with pytest.raises(ClarifyError, match="segment start"):
        pt.train(np.array([[segments.starts[-1] + 1, 0]]), np.array([Label.FIRST], np.int8))
    with pytest.raises(ClarifyError, match="divisible"):
        PTConfig(embed_dim=30, n_heads=4)
    with pytest.raises(ClarifyError, match="dropout"):
        PTConfig(dropout=1.0)


def test_state_dict_loads_with_weights_only_and_resumes_identically():
    _, segments, pt = _model(seed=2)
    queries = segments.starts[np.random.default_rng(0).integers(len(segments), size=(40, 2))]
    labels = np.random.default_rng(1).integers(0, 4, size=40).astype(np.int8)
    pt.train(queries, labels)
    buffer = io.BytesIO()
    torch.save(pt.state_dict(), buffer)
    buffer.seek(0)
    state = torch.load(buffer, weights_only=True)
    _, _, other = _model(seed=99)
    other.load_state_dict(state)
    pt.train(queries, labels)
    other.train(queries, labels)
    np.testing.assert_array_equal(pt.relabel(), other.relabel())
    _, _, mismatched = _model(seed=0, embed_dim=16)
    with pytest.raises(ClarifyError, match="different PTConfig"):
        mismatched.load_state_dict(state)
