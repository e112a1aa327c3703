"""The named methods of the paper's Table 1 as compositions of parts.

A method names, for each part, the factory that builds it: a reward model (``RewardModel``), a
feedback protocol (``FeedbackProtocol``; with its default selector for pairwise methods), whether
it trains CLARIFY's trajectory encoder, and a policy learner (``PolicyLearner``).
``pipeline.Run`` runs any composition without knowing its name. Adding a method is a new entry in
``METHODS`` and new parts in their rooms.

``build_parts`` builds every part of a run and checks that they fit together (a selector that
reads embeddings needs an encoder, one that ranks by disagreement needs an ensemble, ...) before
anything is written.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from clarify.configs import RunConfig
from clarify.data.dataset import TransitionView
from clarify.data.segments import SegmentIndex
from clarify.embedding.trainer import EncoderTrainer
from clarify.errors import ClarifyError
from clarify.feedback.oracle import GroundTruthReward
from clarify.feedback.protocol import FeedbackProtocol
from clarify.feedback.teacher import ScriptedTeacher
from clarify.policy.base import PolicyLearner
from clarify.policy.learners import IQLLearner
from clarify.reward.base import RewardModel
from clarify.reward.ensemble import RewardTrainer
from clarify.seeds import Seeds
from clarify.selection import make_selector
from clarify.selection.base import UniformSelector
from clarify.selection.protocol import PairwiseSelection


@dataclass(frozen=True)
class Ingredients:
    """What a part factory may use to build its part."""

    config: RunConfig
    view: TransitionView
    segments: SegmentIndex
    teacher: ScriptedTeacher
    seeds: Seeds


RewardFactory = Callable[[Ingredients], RewardModel]
PolicyFactory = Callable[[Ingredients], PolicyLearner]


def mlp_ensemble(x: Ingredients) -> RewardModel:
    return RewardTrainer(x.view, x.segments, x.config.reward, x.config.device, seed=x.seeds.int("reward"))


def ground_truth(x: Ingredients) -> RewardModel:
    # The upper-bound row: the only method whose learner gets the true reward, from the teacher.
    return GroundTruthReward(x.teacher)


def iql(x: Ingredients) -> PolicyLearner:
    return IQLLearner(x.view, x.config.iql, x.config.device, seed=x.seeds.int("policy"))


@dataclass(frozen=True)
class Method:
    name: str
    summary: str
    reward_model: RewardFactory | None
    """Builds the reward model (None: the method learns its policy from the labels directly)."""
    selector: str | None
    """Default selector of pairwise feedback (None: the method asks no queries)."""
    policy: PolicyFactory
    uses_encoder: bool = False
    """Trains CLARIFY's trajectory encoder each round."""
    reference: str = ""


METHODS: dict[str, Method] = {
    m.name: m
    for m in [
        Method("mr", "MLP reward ensemble, uniformly drawn queries (Markovian reward)", mlp_ensemble, "uniform", iql),
        Method("oprl", "MLP reward ensemble, queries of maximal ensemble disagreement", mlp_ensemble, "disagreement",
               iql, reference="Shin et al., 2023"),
        Method("clarify", "contrastive embedding + rejection sampling on embedding distance, then disagreement",
               mlp_ensemble, "rejection", iql, uses_encoder=True, reference="this paper"),
        Method("iql-gt", "IQL on the true reward (upper bound)", ground_truth, None, iql),
    ]
}

PLANNED = {"pt": "Preference Transformer", "lire": "LiRE listwise feedback", "oppo": "OPPO"}


def get_method(name: str) -> Method:
    if name in METHODS:
        return METHODS[name]
    if name in PLANNED:
        raise ClarifyError(f"method {name!r} ({PLANNED[name]}) is not implemented yet; available: {', '.join(METHODS)}")
    raise ClarifyError(f"unknown method {name!r}; available: {', '.join(METHODS)}")


@dataclass
class Parts:
    """The built parts of one run."""

    method: Method
    reward: RewardModel | None
    encoder: EncoderTrainer | None
    feedback: FeedbackProtocol | None
    policy: PolicyLearner


def build_parts(method: Method, ingredients: Ingredients, budget: int) -> Parts:
    """Check that the method's parts fit the config, then build them (no file is touched)."""
    config = ingredients.config
    if config.device == "cuda" and not torch.cuda.is_available():
        raise ClarifyError("device 'cuda' requested but CUDA is not available here")
    feedback = None
    if method.selector is not None:
        if budget < config.query_batch:
            raise ClarifyError(f"feedback budget {budget} is smaller than one round of M = {config.query_batch} queries")
        selector = make_selector(config.selection.selector or method.selector, config.selection)
        if selector.needs_embedding and not method.uses_encoder:
            raise ClarifyError(f"selector {selector.name!r} reads embeddings, but method {method.name!r} trains no encoder")
        feedback = PairwiseSelection(selector, UniformSelector(config.selection))
    elif config.selection.selector:
        raise ClarifyError(f"method {method.name!r} asks no queries; --selection.selector does not apply")
    reward = method.reward_model(ingredients) if method.reward_model else None
    if feedback is not None and isinstance(feedback, PairwiseSelection) and feedback.selector.needs_disagreement:
        _check_disagreement(reward, feedback.selector.name, method.name)
    encoder = None
    if method.uses_encoder:
        encoder = EncoderTrainer(ingredients.view, ingredients.segments, config.encoder, device=config.device,
                                 seed=ingredients.seeds.int("encoder"))
    return Parts(method, reward, encoder, feedback, method.policy(ingredients))


def _check_disagreement(reward: RewardModel | None, selector: str, method: str) -> None:
    members = getattr(getattr(reward, "config", None), "members", 0)
    if reward is None or members < 2:
        raise ClarifyError(f"selector {selector!r} ranks by ensemble disagreement, but method {method!r} "
                           "has no reward ensemble of 2 or more members")
