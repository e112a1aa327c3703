import numpy as np
import pytest

from clarify.data import SegmentIndex
from clarify.errors import ClarifyError
from clarify.feedback import FIRST, NO_COP, SECOND, ScriptedTeacher, TeacherConfig
from clarify.feedback.teacher import EQUAL

from conftest import synthetic_dataset

H = 4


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
    gaps = [2, 2, 0.9, 5.1, 6, 1.1]
    expected = [NO_COP if g < threshold else None for g in gaps]
    labels = teacher.label(queries)
    assert list(labels[:3]) == [NO_COP, NO_COP, NO_COP]
    assert labels[3] == SECOND and labels[4] == FIRST and labels[5] == NO_COP
    assert [lab == NO_COP for lab in labels] == [e == NO_COP for e in expected]

    strict = ScriptedTeacher(ds, index, TeacherConfig(skip_rate=0.0))
    assert list(strict.label(queries)) == [SECOND, FIRST, SECOND, SECOND, FIRST, FIRST]


def test_r_avg_can_be_given():
    ds, index = hand_built([[1, 1, 1, 1], [2, 2, 2, 2]])
    teacher = ScriptedTeacher(ds, index, TeacherConfig(skip_rate=1.0), r_avg=0.1)
    assert teacher.label(np.array([[0, 4]]))[0] == SECOND  # gap 4 >= 1.0 * 4 * 0.1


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


@pytest.mark.parametrize(
    "config",
    [TeacherConfig(skip_rate=-1), TeacherConfig(rationality=0), TeacherConfig(myopic_discount=0),
     TeacherConfig(mistake_prob=1.5), TeacherConfig(equal_threshold=-0.1)],
)
def test_invalid_teacher_settings(config):
    ds, index = hand_built([[1, 1, 1, 1], [2, 2, 2, 2]])
    with pytest.raises(ClarifyError):
        ScriptedTeacher(ds, index, config)


def test_noise_models_are_off_by_default():
    config = TeacherConfig()
    assert config.rationality is None and config.myopic_discount == 1.0
    assert config.mistake_prob == 0.0 and config.equal_threshold == 0.0
