"""The named methods of the paper's Table 1 as compositions of parts.

A method names, for each part, the factory that builds it: a reward model (``RewardModel``), a
feedback protocol (``FeedbackProtocol``; with its default selector for pairwise methods), and a
policy learner (``PolicyLearner``) paired with the
function that builds the learner's input from what the label rounds left (``PolicyStage``: IQL
gets the relabelled reward, OPPO the labelled pairs). What a method is made of (asks queries, trains
CLARIFY's trajectory encoder, ...) is also said torch-free in ``configs.METHOD_INFO``, for the tools that
must know it without building it; ``build_parts`` reads the encoder and the budget check from it, and
tests/test_methods.py checks the rest against what ``METHODS`` builds.
``pipeline.Run`` runs any composition without knowing its name. Adding a method is a new entry in
``METHODS`` and new parts in their rooms.

``build_parts`` builds every part of a run and checks that they fit together (a selector that
reads embeddings needs an encoder, one that ranks by disagreement needs an ensemble, ...) before
anything is written.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable, Generic, TypeVar

import numpy as np
import torch

from clarify.configs import MethodInfo, RunConfig, method_info
from clarify.data.dataset import TransitionView
from clarify.data.segments import SegmentIndex
from clarify.embedding.trainer import EncoderTrainer
from clarify.errors import ClarifyError
from clarify.feedback.listwise import ListwiseFeedback
from clarify.feedback.oracle import GroundTruthReward
from clarify.feedback.protocol import FeedbackProtocol
from clarify.feedback.teacher import ScriptedTeacher
from clarify.policy.base import LabelledPairs, PolicyLearner
from clarify.policy.learners import IQLLearner
from clarify.policy.oppo import OPPOLearner
from clarify.reward.base import RewardModel
from clarify.reward.constant import ConstantReward
from clarify.reward.ensemble import RewardTrainer
from clarify.reward.pt import PTRewardModel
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


@dataclass(frozen=True)
class LabelRounds:
    """What the label rounds leave for the policy learner."""

    reward: RewardModel | None
    """The trained reward model (None: the method has none)."""
    pairs: LabelledPairs
    """Every asked pair and its answer."""


Data = TypeVar("Data")


@dataclass(frozen=True)
class PolicyStage(Generic[Data]):
    """A policy learner and the function that builds its input (so the two always fit)."""

    learner: PolicyLearner[Data]
    inputs: Callable[[LabelRounds], Data]


RewardFactory = Callable[[Ingredients], RewardModel]
FeedbackFactory = Callable[[Ingredients], FeedbackProtocol]
PolicyFactory = Callable[[Ingredients], PolicyStage[Any]]


# -- reward models -------------------------------------------------------------------------------
def mlp_ensemble(x: Ingredients) -> RewardModel:
    return RewardTrainer(x.view, x.segments, x.config.reward, x.config.device, seed=x.seeds.int("reward"))


def linear_bt_ensemble(x: Ingredients) -> RewardModel:
    # LiRE's reward model: the same ensemble, trained with its linear Bradley-Terry loss (Table 10: "Linear").
    config = dataclasses.replace(x.config.reward, loss="linear_bt")
    return RewardTrainer(x.view, x.segments, config, x.config.device, seed=x.seeds.int("reward"))


def preference_transformer(x: Ingredients) -> RewardModel:
    return PTRewardModel(x.view, x.segments, x.config.pt, device=x.config.device, seed=x.seeds.int("reward"))


def ground_truth(x: Ingredients) -> RewardModel:
    # The upper-bound row: the only method whose learner gets the true reward, from the teacher.
    return GroundTruthReward(x.teacher)


def constant_reward(x: Ingredients) -> RewardModel:
    return ConstantReward(x.view)


# -- feedback protocols --------------------------------------------------------------------------
def pairwise(default_selector: str) -> FeedbackFactory:
    """Rounds of M pairs chosen by a selector (``--selection.selector`` overrides the method's own)."""

    def build(x: Ingredients) -> FeedbackProtocol:
        selection = x.config.selection
        return PairwiseSelection(
            make_selector(selection.selector or default_selector, selection), UniformSelector(selection)
        )

    return build


def listwise(x: Ingredients) -> FeedbackProtocol:
    return ListwiseFeedback(x.config.listwise)


# -- policy learners and their inputs ------------------------------------------------------------
def minmax(x: np.ndarray) -> np.ndarray:
    lo, hi = float(x.min()), float(x.max())
    return ((x - lo) / (hi - lo) if hi > lo else np.zeros_like(x)).astype(np.float32)


def relabelled_reward(rounds: LabelRounds) -> np.ndarray:
    """Every transition relabelled by the reward model, min-max scaled to [0, 1] (IQL's input)."""
    assert rounds.reward is not None, "every method with an IQL learner has a reward model (tests/test_methods.py)"
    return minmax(rounds.reward.relabel())


def labelled_pairs(rounds: LabelRounds) -> LabelledPairs:
    """The labels themselves (OPPO's input)."""
    return rounds.pairs


def iql(x: Ingredients) -> PolicyStage[np.ndarray]:
    return PolicyStage(IQLLearner(x.view, x.config.iql, x.config.device, seed=x.seeds.int("policy")), relabelled_reward)


def behaviour_cloning(x: Ingredients) -> PolicyStage[np.ndarray]:
    # IQL's actor loss with beta = 0 weighs every transition exp(0) = 1: plain behaviour cloning.
    config = dataclasses.replace(x.config.iql, beta=0.0)
    return PolicyStage(IQLLearner(x.view, config, x.config.device, seed=x.seeds.int("policy")), relabelled_reward)


def oppo(x: Ingredients) -> PolicyStage[LabelledPairs]:
    learner = OPPOLearner(x.view, x.segments, x.config.oppo, device=x.config.device, seed=x.seeds.int("policy"))
    return PolicyStage(learner, labelled_pairs)


@dataclass(frozen=True)
class Method:
    name: str
    summary: str
    reward_model: RewardFactory | None
    """Builds the reward model (None: the method learns its policy from the labels directly)."""
    feedback: FeedbackFactory | None
    """Builds the feedback protocol (None: the method asks no queries)."""
    policy: PolicyFactory
    """Builds the policy learner and says how its input is made."""
    reference: str = ""

    @property
    def info(self) -> MethodInfo:
        """What the method is made of (``configs.METHOD_INFO``)."""
        return method_info(self.name)

    @property
    def uses_encoder(self) -> bool:
        """Trains CLARIFY's trajectory encoder each round."""
        return self.info.trains_encoder


METHODS: dict[str, Method] = {
    m.name: m
    for m in [
        Method(
            "mr",
            "MLP reward ensemble, uniformly drawn queries (Markovian reward)",
            mlp_ensemble,
            pairwise("uniform"),
            iql,
            reference="Lee et al., 2021 (B-Pref)",
        ),
        Method(
            "pt",
            "Preference Transformer reward (causal transformer, preference attention), uniform queries",
            preference_transformer,
            pairwise("uniform"),
            iql,
            reference="Kim et al., ICLR 2023",
        ),
        Method(
            "oprl",
            "MLP reward ensemble, queries of maximal ensemble disagreement",
            mlp_ensemble,
            pairwise("disagreement"),
            iql,
            reference="Shin et al., 2023",
        ),
        Method(
            "lire",
            "listwise feedback: ranked lists by binary insertion (Q = 100), linear Bradley-Terry reward",
            linear_bt_ensemble,
            listwise,
            iql,
            reference="Choi et al., ICML 2024",
        ),
        Method(
            "oppo",
            "no reward model: hindsight embedding with a triplet preference loss, z*-conditioned policy",
            None,
            pairwise("uniform"),
            oppo,
            reference="Kang et al., ICML 2023",
        ),
        Method(
            "clarify",
            "contrastive embedding + rejection sampling on embedding distance, then disagreement",
            mlp_ensemble,
            pairwise("rejection"),
            iql,
            reference="Mu et al., ICML 2025",
        ),
        Method("iql-gt", "IQL on the true reward (upper bound)", ground_truth, None, iql),
        Method(
            "iql-zero",
            "IQL on a constant reward (LiRE's trivial-reward check: what the data give without a reward)",
            constant_reward,
            None,
            iql,
        ),
        Method(
            "bc",
            "behaviour cloning: IQL's actor with uniform weights (beta = 0 whatever --iql.beta says), no reward",
            constant_reward,
            None,
            behaviour_cloning,
        ),
    ]
}


def get_method(name: str) -> Method:
    if name in METHODS:
        return METHODS[name]
    raise ClarifyError(f"unknown method {name!r}; available: {', '.join(METHODS)}")


@dataclass
class Parts:
    """The built parts of one run."""

    method: Method
    reward: RewardModel | None
    encoder: EncoderTrainer | None
    feedback: FeedbackProtocol | None
    policy: PolicyLearner[Any]
    policy_inputs: Callable[[LabelRounds], Any]
    """Builds ``policy``'s input after the label rounds (``PolicyStage.inputs``)."""


def build_parts(method: Method, ingredients: Ingredients, budget: int) -> Parts:
    """Check that the method's parts fit the config, then build them (no file is touched)."""
    config, info = ingredients.config, method.info
    if config.device == "cuda" and not torch.cuda.is_available():
        raise ClarifyError("device 'cuda' requested but CUDA is not available here")
    if info.asks_queries and budget < config.query_batch:
        raise ClarifyError(f"feedback budget {budget} is smaller than one round of M = {config.query_batch} queries")
    feedback = method.feedback(ingredients) if method.feedback else None
    if config.selection.selector and not isinstance(feedback, PairwiseSelection):
        raise ClarifyError(
            f"method {method.name!r} does not pick pairs with a selector; --selection.selector does not apply"
        )
    reward = method.reward_model(ingredients) if method.reward_model else None
    if isinstance(feedback, PairwiseSelection):
        selector = feedback.selector
        if selector.needs_embedding and not info.trains_encoder:
            raise ClarifyError(
                f"selector {selector.name!r} reads embeddings, but method {method.name!r} trains no encoder"
            )
        if selector.needs_disagreement and getattr(reward, "ensemble_size", 1) < 2:
            raise ClarifyError(
                f"selector {selector.name!r} ranks by ensemble disagreement, but method {method.name!r} "
                "has no reward ensemble of 2 or more members"
            )
        if selector.needs_disagreement and reward is not None and not reward.trains_every_round:
            raise ClarifyError(
                f"selector {selector.name!r} ranks by the disagreement of a reward model trained every round; "
                "reward.train_rounds=last trains it only after the last"
            )
    encoder = None
    if info.trains_encoder:
        encoder = EncoderTrainer(
            ingredients.view,
            ingredients.segments,
            config.encoder,
            device=config.device,
            seed=ingredients.seeds.int("encoder"),
        )
    policy = method.policy(ingredients)
    return Parts(method, reward, encoder, feedback, policy.learner, policy.inputs)
