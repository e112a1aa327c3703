import json
import math
from collections import Counter

import numpy as np
import pytest
import torch

from clarify.data import SegmentIndex
from clarify.errors import ClarifyError
from clarify.feedback import Label, PreferenceBuffer
from clarify.feedback.listwise import ListwiseConfig, ListwiseFeedback
from clarify.reward.ensemble import linear_bradley_terry_loss
from clarify.selection.types import SelectionContext


class KnownReturns:
    """A teacher answering from known segment values: the larger wins, equal values are a tie."""

    def __init__(self, values: np.ndarray, tie: Label = Label.NO_COP):
        self.values = values
        self.tie = tie

    def label(self, queries: np.ndarray) -> np.ndarray:
        v0, v1 = self.values[queries[:, 0]], self.values[queries[:, 1]]
        return np.where(v0 > v1, Label.FIRST, np.where(v0 < v1, Label.SECOND, self.tie)).astype(np.int8)


def _index(n: int) -> SegmentIndex:
    """``n`` segments of length 1 whose starts are 0..n-1, so a start indexes the value array."""
    return SegmentIndex(np.array([0]), np.array([n]), length=1)


def _ask(protocol, index, teacher, rng, n, on_answer=None):
    """Drive the protocol like the pipeline: propose, ask the teacher, hand the answer back, n times."""
    context = SelectionContext(index, PreferenceBuffer())
    asked, answers = [], []
    for k in range(n):
        query = protocol.propose(context, rng, remaining=n - k, first_round=False)
        assert query.shape == (1, 2)
        label = teacher.label(query)
        protocol.receive(query, label)
        asked.append(query)
        answers.append(label)
        if on_answer is not None:
            on_answer(query, label)
    return np.concatenate(asked), np.concatenate(answers)


def _cross_group_pairs(lists, equal=False):
    """The expected training pairs, written out independently: (worse, better) across groups of one list.

    A multiset: two lists may both hold the same two segments, and each list contributes its pair.
    """
    expected = Counter()
    for groups in lists:
        for low, lower in enumerate(groups):
            for higher in groups[low + 1 :]:
                expected.update((a, b, int(Label.SECOND)) for a in lower for b in higher)
            if equal:
                expected.update((a, b, int(Label.EQUAL)) for i, a in enumerate(lower) for b in lower[i + 1 :])
    return expected


def test_insertion_ranks_by_known_returns_and_charges_each_comparison():
    values = np.random.default_rng(0).integers(0, 12, size=500)  # many ties
    index, teacher = _index(500), KnownReturns(values)
    protocol = ListwiseFeedback(ListwiseConfig(comparisons_per_list=10_000))
    placements = []  # (groups before the insertion, comparisons it took)
    state = {"segments": 0, "groups": 0, "since": 0}

    def check(query, label):
        state["since"] += 1
        groups = protocol.lists[-1]
        segments = sum(len(g) for g in groups)
        if segments > state["segments"] and state["segments"] > 0:
            placements.append((state["groups"], state["since"]))
        if segments > state["segments"]:
            state.update(segments=segments, groups=len(groups), since=0)
        else:  # a search step: the query compares the new segment with a member of the list
            assert any(int(query[0, 1]) in g for g in groups)

    queries, labels = _ask(protocol, index, teacher, np.random.default_rng(1), 150, check)
    assert protocol.comparisons == 150 and protocol.list_comparisons == [150]
    (groups,) = protocol.lists
    group_values = [np.unique(values[g]) for g in groups]
    assert all(len(v) == 1 for v in group_values)  # a group holds only tied segments
    assert np.all(np.diff([v[0] for v in group_values]) > 0)  # groups strictly ordered worse → better
    assert len(groups) == len(np.unique(values[[s for g in groups for s in g]]))  # every tie found its group
    starts = [s for g in groups for s in g]
    assert len(starts) == len(set(starts))
    # binary search: an insertion into g groups takes at most g.bit_length() comparisons
    assert placements and all(1 <= used <= g.bit_length() for g, used in placements)
    np.testing.assert_array_equal(labels, teacher.label(queries))


def test_equal_answers_join_the_group_too():
    values = np.repeat(np.arange(5), 20)
    protocol = ListwiseFeedback(ListwiseConfig(comparisons_per_list=10_000))
    _ask(protocol, _index(100), KnownReturns(values, tie=Label.EQUAL), np.random.default_rng(2), 60)
    (groups,) = protocol.lists
    assert len(groups) <= 5 and all(len(np.unique(values[g])) == 1 for g in groups)


def test_a_list_never_uses_more_than_q_comparisons_and_a_new_one_follows():
    values = np.random.default_rng(3).permutation(1000)
    protocol = ListwiseFeedback(ListwiseConfig(comparisons_per_list=10))
    _ask(protocol, _index(1000), KnownReturns(values), np.random.default_rng(4), 300)
    assert protocol.comparisons == 300 and len(protocol.lists) >= 300 // 10
    assert max(protocol.list_comparisons) <= 10
    # a list closes only when the worst case of one more insertion would cross Q
    for used, groups in zip(protocol.list_comparisons[:-1], protocol.lists[:-1]):
        assert used + len(groups).bit_length() > 10
    metrics = protocol.round_metrics()
    assert metrics["listwise_lists"] == len(protocol.lists)
    # distinct values: every segment is its own group
    assert metrics["listwise_mean_segments"] == metrics["listwise_mean_groups"] > 2


def test_q_of_one_is_independent_pairs():
    values = np.random.default_rng(5).permutation(200)
    protocol = ListwiseFeedback(ListwiseConfig(comparisons_per_list=1))
    queries, _ = _ask(protocol, _index(200), KnownReturns(values), np.random.default_rng(6), 40)
    assert protocol.list_comparisons == [1] * 40
    pairs, labels = protocol.training_pairs(queries, np.zeros(40))
    assert len(pairs) == 40 and np.all(values[pairs[:, 0]] < values[pairs[:, 1]])
    assert {tuple(sorted(p)) for p in pairs.tolist()} == {tuple(sorted(q)) for q in queries.tolist()}


def test_a_segment_is_never_inserted_twice_into_one_list():
    values = np.random.default_rng(7).permutation(12)
    protocol = ListwiseFeedback(ListwiseConfig(comparisons_per_list=10_000))
    _ask(protocol, _index(12), KnownReturns(values), np.random.default_rng(8), 120)
    assert len(protocol.lists) > 1  # a list holding every segment closes
    for groups in protocol.lists:
        starts = [s for g in groups for s in g]
        assert len(starts) == len(set(starts))


@pytest.mark.parametrize("equal", [False, True])
def test_training_pairs_are_exactly_the_cross_group_pairs_within_lists(equal):
    values = np.random.default_rng(9).integers(0, 15, size=300)
    teacher = KnownReturns(values)
    protocol = ListwiseFeedback(ListwiseConfig(comparisons_per_list=40, use_equal_pairs=equal))
    rng = np.random.default_rng(10)
    queries, labels = _ask(protocol, _index(300), teacher, rng, 120)
    while protocol.state_dict()["pending"] is not None:  # finish the insertion in progress
        more_q, more_l = _ask(protocol, _index(300), teacher, rng, 1)
        queries, labels = np.concatenate([queries, more_q]), np.concatenate([labels, more_l])
    pairs, pair_labels = protocol.training_pairs(queries, labels)
    got = [(a, b, int(c)) for (a, b), c in zip(pairs.tolist(), pair_labels)]
    assert Counter(got) == _cross_group_pairs(protocol.lists, equal)
    strict = pair_labels == Label.SECOND
    assert np.all(values[pairs[strict, 0]] < values[pairs[strict, 1]])
    assert np.all(values[pairs[~strict, 0]] == values[pairs[~strict, 1]])
    assert (~strict).any() == equal
    assert pairs.dtype == np.int64 and pair_labels.dtype == np.int8


def test_an_unfinished_insertion_contributes_the_pairs_it_implies():
    values = np.random.default_rng(11).permutation(500)
    protocol = ListwiseFeedback(ListwiseConfig(comparisons_per_list=10_000))
    rng = np.random.default_rng(12)
    queries, labels = _ask(protocol, _index(500), KnownReturns(values), rng, 40)
    while True:  # stop in the middle of a search that has narrowed the window
        pending = protocol.state_dict()["pending"]
        if pending is not None and pending["kind"] == "insert" and (pending["low"], pending["high"]) != (
            0, len(protocol.lists[-1])
        ):
            break
        q, lab = _ask(protocol, _index(500), KnownReturns(values), rng, 1)
        queries, labels = np.concatenate([queries, q]), np.concatenate([labels, lab])
    pairs, _ = protocol.training_pairs(queries, labels)
    finished = _cross_group_pairs(protocol.lists)
    extra = [p for p in pairs.tolist() if (p[0], p[1], int(Label.SECOND)) not in finished]
    segment = pending["segment"]
    assert extra and all(segment in p for p in extra)
    assert all(values[a] < values[b] for a, b in extra)


def test_resume_from_state_dict_continues_identically():
    values = np.random.default_rng(13).integers(0, 30, size=400)
    index, teacher = _index(400), KnownReturns(values)
    original = ListwiseFeedback(ListwiseConfig(comparisons_per_list=25))
    rng = np.random.default_rng(14)
    first_q, first_l = _ask(original, index, teacher, rng, 57)
    state = json.loads(json.dumps(original.state_dict()))  # plain lists and ints
    rng_state = rng.bit_generator.state
    proposed = original.propose(SelectionContext(index, PreferenceBuffer()), rng, 1, False)  # asked, unanswered
    resumed = ListwiseFeedback(ListwiseConfig(comparisons_per_list=25))
    resumed.load_state_dict(state)
    resumed_rng = np.random.default_rng(0)
    resumed_rng.bit_generator.state = rng_state
    rng.bit_generator.state = rng_state
    original.load_state_dict(state)  # drop the unanswered proposal, as a crash would
    a = _ask(original, index, teacher, rng, 80)
    b = _ask(resumed, index, teacher, resumed_rng, 80)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[0][:1], proposed)
    all_q, all_l = np.concatenate([first_q, a[0]]), np.concatenate([first_l, a[1]])
    for x, y in zip(original.training_pairs(all_q, all_l), resumed.training_pairs(all_q, all_l)):
        np.testing.assert_array_equal(x, y)


def test_protocol_misuse_is_a_clear_error():
    index = _index(50)
    context = SelectionContext(index, PreferenceBuffer())
    protocol = ListwiseFeedback()
    rng = np.random.default_rng(15)
    with pytest.raises(ClarifyError):
        protocol.receive(np.array([[0, 1]]), np.array([Label.FIRST]))  # nothing was asked
    query = protocol.propose(context, rng, 5, True)
    np.testing.assert_array_equal(protocol.propose(context, rng, 5, True), query)  # asking again: same query
    with pytest.raises(ClarifyError):
        protocol.receive(query[:, ::-1], np.array([Label.FIRST]))  # an answer to another query
    with pytest.raises(ClarifyError):
        protocol.receive(query, np.array([7]))
    with pytest.raises(ClarifyError):
        protocol.propose(context, rng, 0, True)
    protocol.receive(query, np.array([Label.FIRST]))
    with pytest.raises(ClarifyError):
        protocol.training_pairs(np.zeros((2, 2), np.int64), np.zeros(2))  # one comparison was answered
    with pytest.raises(ClarifyError):
        ListwiseConfig(comparisons_per_list=0)


def test_linear_bradley_terry_loss_by_hand():
    length = 5  # S' = S + 5 + 1e-5
    r0 = torch.tensor([1.0, -2.0, 0.0])
    r1 = torch.tensor([-1.0, 3.0, 0.0])
    labels = torch.tensor([Label.FIRST, Label.SECOND, Label.EQUAL])
    s0 = np.array([6.0, 3.0, 5.0]) + 1e-5
    s1 = np.array([4.0, 8.0, 5.0]) + 1e-5
    expected = np.mean([-math.log(s0[0] / (s0[0] + s1[0])), -math.log(s1[1] / (s0[1] + s1[1])), math.log(2)])
    assert linear_bradley_terry_loss(r0, r1, labels, length).item() == pytest.approx(expected, rel=1e-6)
    # the most extreme bounded returns keep the score positive and the loss finite
    worst = linear_bradley_terry_loss(torch.tensor([-5.0]), torch.tensor([5.0]), torch.tensor([Label.FIRST]), length)
    assert math.isfinite(worst.item()) and worst.item() == pytest.approx(-math.log(1e-5 / (10 + 2e-5)), rel=1e-4)
    # ensemble-shaped input: the mean over members and pairs
    batched = linear_bradley_terry_loss(r0.expand(3, -1), r1.expand(3, -1), labels.expand(3, -1), length)
    assert batched.item() == pytest.approx(expected, rel=1e-6)
