"""No learner can see the true reward: permuting the dataset's rewards after the teacher answered changes nothing.

Both runs get the same teacher (answering from the original rewards), one dataset file keeps its
rewards and the other has them permuted. Every label asked, every model state and the relabelled
reward must then be bit-identical: any learner that read the file's rewards would differ.
"""

import dataclasses

import numpy as np
import pytest
import torch

from clarify.configs import resolve
from clarify.data import SegmentIndex, save_dataset
from clarify.feedback import ScriptedTeacher
from clarify.pipeline import Run
from conftest import synthetic_dataset


def _flat_state(state) -> list:
    if isinstance(state, dict):
        return [x for k in sorted(state) for x in _flat_state(state[k])]
    if isinstance(state, (list, tuple)):
        return [x for v in state for x in _flat_state(v)]
    return [state]


def _equal(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    return a == b


@pytest.mark.parametrize("method", ["clarify", "oprl"])
def test_permuted_rewards_change_no_learner_output(tmp_path, method):
    original = synthetic_dataset(episodes=6, length=500, seed=7)
    permuted = dataclasses.replace(original, rewards=np.random.default_rng(0).permutation(original.rewards))
    paths = [save_dataset(original, tmp_path / "a.h5"), save_dataset(permuted, tmp_path / "b.h5")]
    config = resolve("smoke", {"task": "dial-turn", "method": method, "feedback": 150,
                               "encoder": {"n_init_steps": 5, "n_emb_steps": 3}})
    teacher = ScriptedTeacher(original, SegmentIndex.of(original, config.segment_length), config.teacher,
                              np.random.default_rng(1))
    results = []
    for i, path in enumerate(paths):
        run = Run(config, path, tmp_path / f"run{i}", teacher=teacher, progress=False)
        with run.dir.lock():
            run.open()
            run.learn_reward()
        assert run.parts.reward is not None
        results.append((run.buffer.state_dict(), run.parts.reward.state_dict(),
                        run.parts.encoder.state_dict() if run.parts.encoder else {}, run.parts.reward.relabel()))
    (labels_a, reward_a, encoder_a, relabel_a), (labels_b, reward_b, encoder_b, relabel_b) = results
    for key in labels_a:
        np.testing.assert_array_equal(labels_a[key], labels_b[key])
    for a, b in zip(_flat_state(reward_a) + _flat_state(encoder_a), _flat_state(reward_b) + _flat_state(encoder_b)):
        assert _equal(a, b)
    np.testing.assert_array_equal(relabel_a, relabel_b)
    # The check has teeth: the two files really differ where the teacher looks.
    assert not np.array_equal(original.rewards, permuted.rewards)
