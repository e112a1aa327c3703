"""The named methods of DESIGN.md as compositions of parts."""

from __future__ import annotations

from dataclasses import dataclass

from clarify.errors import ClarifyError


@dataclass(frozen=True)
class Method:
    name: str
    selector: str | None
    """Default query selector (``None``: the method asks no queries)."""
    uses_encoder: bool = False
    """Trains CLARIFY's trajectory encoder each round."""
    ground_truth_reward: bool = False
    """Trains the policy on the true reward (the upper bound row)."""
    summary: str = ""


METHODS: dict[str, Method] = {
    m.name: m
    for m in [
        Method("mr", "uniform", summary="MLP reward ensemble, uniformly drawn queries (Markovian reward)"),
        Method("oprl", "disagreement", summary="MLP reward ensemble, queries of maximal ensemble disagreement"),
        Method(
            "clarify",
            "rejection",
            uses_encoder=True,
            summary="contrastive embedding + rejection sampling on embedding distance, then disagreement",
        ),
        Method("iql-gt", None, ground_truth_reward=True, summary="IQL on the true reward (upper bound)"),
    ]
}

PLANNED = {"pt": "Preference Transformer", "lire": "LiRE listwise feedback", "oppo": "OPPO"}


def get_method(name: str) -> Method:
    if name in METHODS:
        return METHODS[name]
    if name in PLANNED:
        raise ClarifyError(f"method {name!r} ({PLANNED[name]}) is not implemented yet; available: {', '.join(METHODS)}")
    raise ClarifyError(f"unknown method {name!r}; available: {', '.join(METHODS)}")
