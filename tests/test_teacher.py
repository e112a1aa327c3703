import numpy as np
import pytest

from clarify.configs import TeacherConfig
from clarify.data import SegmentIndex
from clarify.errors import ClarifyError
from clarify.feedback import ScriptedTeacher, sample_queries
from clarify.feedback.labels import Label
from conftest import synthetic_dataset

H = 4
FIRST, SECOND, NO_COP, EQUAL = Label.FIRST, Label.SECOND, Label.NO_COP, Label.EQUAL


def hand_built(rewards_per_episode):
    """One episode of H steps per row of rewards, so segment k starts at k * H."""
    rewards = np.asarray(rewards_per_episode, np.float32)
    ds = synthetic_dataset(episodes=len(rewards), length=H, rewards=rewards.ravel())
    return ds, SegmentIndex.of(ds, H)


def test_labels_and_skip_threshold_on_hand_built_segments():
    # Segment returns: 4, 6, 4.9, 10  → r_avg = 24.9 / 16
    ds, index = hand_built([[1, 1, 1, 1], [1.5, 1.5, 1.5, 1.5], [1, 1, 1, 1.9], [2.5, 2.5, 2.5, 2.5]])
    teacher = ScriptedTeacher(ds, index, TeacherConfig(skip_rate=0.5))
    threshold = 0.5 * H * ds.rewards.mean()
    assert teacher.skip_threshold == pytest.approx(threshold)  # ≈ 3.11
    queries = np.array([[0, 4], [4, 0], [0, 8], [8, 12], [12, 0], [4, 8]])
    labels = teacher.label(queries)  # gaps 2, 2, 0.9, 5.1, 6, 1.1
    assert labels.dtype == np.int8
    assert list(labels) == [NO_COP, NO_COP, NO_COP, SECOND, FIRST, NO_COP]

    strict = ScriptedTeacher(ds, index, TeacherConfig(skip_rate=0.0))
    assert list(strict.label(queries)) == [SECOND, FIRST, SECOND, SECOND, FIRST, FIRST]


def test_r_avg_can_be_given():
    ds, index = hand_built([[1, 1, 1, 1], [2, 2, 2, 2]])
    teacher = ScriptedTeacher(ds, index, TeacherConfig(skip_rate=1.0), r_avg=0.1)
    assert teacher.label(np.array([[0, 4]]))[0] == SECOND  # gap 4 >= 1.0 * 4 * 0.1


def test_bpref_skip_rule_drops_pairs_without_progress_not_close_pairs():
    # Segment returns 0, 0.4, 8, 8.4; r_avg = 16.8 / 16, threshold 0.5 * 4 * r_avg = 2.1.
    ds, index = hand_built([[0, 0, 0, 0], [0.1, 0.1, 0.1, 0.1], [2, 2, 2, 2], [2.1, 2.1, 2.1, 2.1]])
    queries = np.array([[0, 4], [8, 12], [0, 8], [4, 12]])
    gap = ScriptedTeacher(ds, index, TeacherConfig(skip_rate=0.5, skip_rule="gap"))
    bpref = ScriptedTeacher(ds, index, TeacherConfig(skip_rate=0.5, skip_rule="bpref"))
    # gap: both close pairs skipped; B-Pref: only the pair where neither segment makes progress.
    assert list(gap.label(queries)) == [NO_COP, NO_COP, SECOND, SECOND]
    assert list(bpref.label(queries)) == [NO_COP, SECOND, SECOND, SECOND]
    # B-Pref keeps a query once max(R0, R1) exceeds the threshold: 2 * 4 = 8 > 2.1 here, 0.4 < 2.1.
    assert bpref.skip_threshold == pytest.approx(0.5 * H * 16.8 / 16)


def test_skip_rates_of_both_rules_on_a_synthetic_dataset():
    # Half the episodes make no progress (reward 0); the others earn U(0, 2) per step.
    episodes, length = 8, 100
    rng = np.random.default_rng(0)
    level = np.repeat(np.arange(episodes) % 2, length)
    rewards = level * rng.uniform(0, 2, episodes * length)
    ds = synthetic_dataset(episodes=episodes, length=length, rewards=rewards)
    index = SegmentIndex.of(ds, 50)
    queries = sample_queries(index, np.random.default_rng(1), 20_000)
    episode = queries // length
    both_idle = (episode % 2 == 0).all(axis=1)

    bpref = ScriptedTeacher(ds, index, TeacherConfig(skip_rate=0.1, skip_rule="bpref")).label(queries)
    # B-Pref skips exactly the pairs of two idle segments (a quarter of all pairs) ...
    np.testing.assert_array_equal(bpref == NO_COP, both_idle)
    assert (bpref == NO_COP).mean() == pytest.approx(0.25, abs=0.02)
    # ... while the gap rule at the same epsilon also skips close pairs of two working segments.
    gap = ScriptedTeacher(ds, index, TeacherConfig(skip_rate=0.1, skip_rule="gap")).label(queries)
    assert (gap[both_idle] == NO_COP).all()
    assert (gap == NO_COP).mean() > (bpref == NO_COP).mean() + 0.05


def _many(teacher, query, n=20000):
    return teacher.label(np.repeat(np.asarray([query]), n, axis=0))


def test_boltzmann_rate():
    ds, index = hand_built([[0, 0, 0, 0], [0.25, 0.25, 0, 0]])  # return gap 0.5
    teacher = ScriptedTeacher(ds, index, TeacherConfig(skip_rate=0, rationality=2.0), np.random.default_rng(0))
    share_second = (_many(teacher, [0, 4]) == SECOND).mean()
    assert share_second == pytest.approx(1 / (1 + np.exp(-2.0 * 0.5)), abs=0.015)


def test_mistake_rate():
    ds, index = hand_built([[0, 0, 0, 0], [1, 1, 1, 1]])
    teacher = ScriptedTeacher(ds, index, TeacherConfig(skip_rate=0, mistake_prob=0.2), np.random.default_rng(1))
    assert (_many(teacher, [0, 4]) == FIRST).mean() == pytest.approx(0.2, abs=0.015)


def test_myopic_discount_weights_late_steps():
    # Early reward (segment 0) vs late reward (segment 1): sums 3 vs 2, but gamma = 0.5 favours late.
    ds, index = hand_built([[3, 0, 0, 0], [0, 0, 0, 2]])
    plain = ScriptedTeacher(ds, index, TeacherConfig(skip_rate=0))
    myopic = ScriptedTeacher(ds, index, TeacherConfig(skip_rate=0, myopic_discount=0.5))
    assert plain.label(np.array([[0, 4]]))[0] == FIRST
    assert myopic.label(np.array([[0, 4]]))[0] == SECOND  # 3 * 0.125 < 2


def test_equal_threshold_and_skip_precedence():
    ds, index = hand_built([[1, 1, 1, 1], [1.2, 1.2, 1.2, 1.2], [3, 3, 3, 3]])
    # r_avg = 20.8/12; skip below 0.05*4*r_avg ≈ 0.35, equal below 0.5*4*r_avg ≈ 3.47
    teacher = ScriptedTeacher(ds, index, TeacherConfig(skip_rate=0.05, equal_threshold=0.5))
    labels = teacher.label(np.array([[0, 0], [0, 4], [4, 8], [0, 8]]))
    assert list(labels) == [NO_COP, EQUAL, SECOND, SECOND]  # returns 4, 4.8, 12


@pytest.mark.parametrize("equal_threshold", [0.1, 0.3, 0.5])
def test_equal_threshold_at_or_below_skip_rate_never_answers_equal_with_the_gap_rule(tiny_dataset, equal_threshold):
    index = SegmentIndex.of(tiny_dataset, 50)
    queries = sample_queries(index, np.random.default_rng(0), 5_000)
    config = TeacherConfig(skip_rate=0.5, equal_threshold=equal_threshold, skip_rule="gap")
    labels = ScriptedTeacher(tiny_dataset, index, config).label(queries)
    assert not (labels == EQUAL).any() and (labels == NO_COP).any()
    # Above skip_rate the band between the two thresholds is answered "equal".
    wider = ScriptedTeacher(tiny_dataset, index, TeacherConfig(skip_rate=0.5, equal_threshold=2.0)).label(queries)
    assert (wider == EQUAL).any()


def test_default_teacher_is_a_noiseless_oracle_except_for_skips(tiny_dataset):
    """Defaults: no Boltzmann noise, no myopia, no mistakes, no equal answers: every answered query
    names the segment with the larger true return, whatever the RNG."""
    index = SegmentIndex.of(tiny_dataset, 50)
    queries = sample_queries(index, np.random.default_rng(3), 5_000)
    a = ScriptedTeacher(tiny_dataset, index, TeacherConfig(), np.random.default_rng(0)).label(queries)
    b = ScriptedTeacher(tiny_dataset, index, TeacherConfig(), np.random.default_rng(99)).label(queries)
    np.testing.assert_array_equal(a, b)
    returns = index.segment_sums(tiny_dataset.rewards, queries.ravel()).reshape(-1, 2)
    answered = a != NO_COP
    assert set(np.unique(a)) == {FIRST, SECOND, NO_COP}
    np.testing.assert_array_equal(a[answered] == SECOND, (returns[:, 1] > returns[:, 0])[answered])


@pytest.mark.parametrize(
    "kwargs",
    [dict(skip_rate=-1), dict(skip_rate=float("inf")), dict(rationality=0), dict(myopic_discount=0),
     dict(mistake_prob=1.5), dict(equal_threshold=-0.1), dict(skip_rule="equal")],
)
def test_invalid_teacher_settings(kwargs):
    with pytest.raises(ClarifyError) as info:
        TeacherConfig(**kwargs)
    assert "\n" not in str(info.value) and str(next(iter(kwargs))) in str(info.value)
