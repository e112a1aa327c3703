"""The resolved configuration of one run and the named profiles (``paper``, ``fast``, ``smoke``).

Defaults are the paper's values (Algorithm 1, Tables 7-10); profiles are named overrides.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from clarify.config import apply_overrides
from clarify.embedding.encoder import ENCODER_PROFILES, EncoderConfig
from clarify.errors import ClarifyError
from clarify.feedback.teacher import TeacherConfig
from clarify.policy.iql import IQLConfig
from clarify.reward.ensemble import RewardConfig
from clarify.selection.base import SelectionConfig


@dataclass
class RunConfig:
    """Everything that determines one run."""

    task: str = "dial-turn"
    """Task name (see ``clarify tasks``)."""
    method: str = "clarify"
    """Method name: mr, oprl, clarify, iql-gt."""
    seed: int = 0
    """Seed of every random stream of the run."""
    feedback: int = 0
    """N_total: total labels, no_cop included (0 = the task's budget from the paper's Table 8)."""
    query_batch: int = 50
    """M: queries per round; the first round is uniform (Algorithm 1)."""
    segment_length: int = 50
    """H: steps per segment."""
    heldout_pairs: int = 1000
    """Held-out pairs the teacher would not skip, for pair_accuracy."""
    heldout_segments: int = 1000
    """Held-out segments for return_spearman."""
    device: str = "cpu"
    """Torch device for every model: cpu or cuda."""
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    selection: SelectionConfig = field(default_factory=SelectionConfig)
    iql: IQLConfig = field(default_factory=IQLConfig)


PROFILES: dict[str, dict] = {
    "paper": {},
    # A CPU run of minutes that still shows the methods apart (see README for measured times).
    "fast": {
        "feedback": 500,
        "reward": {"epochs": 20, "hidden_dim": 128},
        "encoder": ENCODER_PROFILES["fast"],
        "iql": {"num_updates": 20000, "eval_every": 5000, "eval_episodes": 10},
    },
    # Seconds, for tests.
    "smoke": {
        "feedback": 100,
        "heldout_pairs": 200,
        "heldout_segments": 200,
        "reward": {"epochs": 2, "hidden_dim": 32},
        "encoder": ENCODER_PROFILES["smoke"] | {"n_init_steps": 10, "n_emb_steps": 5},
        "iql": {"num_updates": 200, "eval_every": 100, "eval_episodes": 2, "hidden_dim": 32},
    },
}


def resolve(profile: str = "paper", overrides: dict | None = None) -> RunConfig:
    """The default config with a profile's overrides, then the caller's, applied in that order."""
    if profile not in PROFILES:
        raise ClarifyError(f"unknown profile {profile!r}; known: {', '.join(PROFILES)}")
    config = apply_overrides(RunConfig(), PROFILES[profile], f"profile {profile}")
    config = apply_overrides(config, overrides or {}, "option")
    # The encoder's context is the segment: one length, set in one place.
    return dataclasses.replace(config, encoder=dataclasses.replace(config.encoder, segment_length=config.segment_length))


def from_dict(payload: dict) -> RunConfig:
    """Rebuild a config from ``config.json``."""
    payload = {k: v for k, v in payload.items() if k != "profile"}
    return apply_overrides(RunConfig(), payload, "config.json")


def as_dict(config: RunConfig) -> dict:
    return dataclasses.asdict(config)
