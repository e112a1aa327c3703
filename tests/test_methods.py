"""configs.METHOD_INFO (torch-free) says what every method of methods.METHODS is made of, as built."""

import subprocess
import sys

import numpy as np
import pytest

from clarify import methods
from clarify.configs import METHOD_INFO, method_info, resolve
from clarify.data.segments import SegmentIndex
from clarify.errors import ClarifyError
from clarify.feedback.oracle import GroundTruthReward
from clarify.feedback.teacher import ScriptedTeacher
from clarify.policy.learners import IQLLearner
from clarify.policy.oppo import OPPOLearner
from clarify.reward.constant import ConstantReward
from clarify.seeds import Seeds
from clarify.selection.protocol import PairwiseSelection
from conftest import synthetic_dataset

LEARNERS = {"iql": (IQLLearner, methods.relabelled_reward), "oppo": (OPPOLearner, methods.labelled_pairs)}
"""Each policy_learner kind: the learner class it builds and the input function it is paired with."""


@pytest.fixture(scope="module")
def dataset():
    return synthetic_dataset(episodes=2, length=500)


def test_every_method_has_its_info_in_the_table_order():
    assert list(METHOD_INFO) == list(methods.METHODS)


@pytest.mark.parametrize("name", list(methods.METHODS))
def test_method_info_says_what_the_method_builds(dataset, name):
    config = resolve("smoke", {"task": dataset.task, "method": name})
    view = dataset.view()
    segments = SegmentIndex.of(view, config.segment_length)
    teacher = ScriptedTeacher(dataset, segments, config.teacher, np.random.default_rng(0))
    ingredients = methods.Ingredients(config, view, segments, teacher, Seeds(0))
    parts = methods.build_parts(methods.METHODS[name], ingredients, 100)
    info = method_info(name)

    assert info.asks_queries == (parts.feedback is not None)
    assert info.trains_encoder == (parts.encoder is not None)
    pairwise = isinstance(parts.feedback, PairwiseSelection)
    # An encoder is trained exactly when the method's own selector reads its embeddings.
    assert info.trains_encoder == (pairwise and parts.feedback.selector.needs_embedding)
    ranks_by_disagreement = pairwise and parts.feedback.selector.needs_disagreement
    assert info.needs_ensemble == ranks_by_disagreement
    if info.needs_ensemble:
        assert parts.reward is not None and parts.reward.ensemble_size >= 2
    learnt = parts.reward is not None and not isinstance(parts.reward, (GroundTruthReward, ConstantReward))
    assert info.learns_reward_model == learnt
    learner_class, inputs = LEARNERS[info.policy_learner]
    assert isinstance(parts.policy, learner_class)
    assert parts.policy_inputs is inputs
    if inputs is methods.relabelled_reward:
        assert parts.reward is not None  # the input it is paired with relabels the data with the reward model


def test_method_info_of_an_unknown_method():
    with pytest.raises(ClarifyError) as error:
        method_info("nope")
    assert str(error.value) == f"unknown method 'nope'; available: {', '.join(methods.METHODS)}"


def test_method_info_loads_no_torch():
    code = "import sys; from clarify.configs import method_info; method_info('oppo'); assert 'torch' not in sys.modules"
    result = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
