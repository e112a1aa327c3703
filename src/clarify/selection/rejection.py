"""CLARIFY's query selection (Section 4.3): rejection sampling on embedding distance, then disagreement.

From the labelled buffer we estimate, per distance bin, the share of clear answers rho_clr(d)
(and rho_amb = 1 - rho_clr). rho_1 ∝ max(0, rho_clr - rho_amb), rho_2 ∝ rho_clr / rho_amb and
rho = (rho_1 + rho_2) / 2. A fresh candidate at distance d is accepted with probability
rho(d) / max rho, so accepted distances follow q = p · rho (p: the pool's own distance density).
"Clear" here means answered: an "equal" answer (label 3) is an answer, only no_cop is a skip.

The histogram spans [0, top]; with ``density_range="robust"`` top is the 99th percentile of the
distances involved, and the 1% beyond it share the last bin, so one far-away pair cannot squeeze
every other distance into the first few bins. (The authors' code drops distances beyond mean +
3 std; but one extreme distance inflates the std itself, by ~d_max / sqrt(n), so that bound is not
robust to the very case it is meant for -- tests/test_selection.py.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from clarify.configs import SelectionConfig
from clarify.feedback.labels import is_answered
from clarify.feedback.queries import sample_queries
from clarify.selection.base import top_by_disagreement
from clarify.selection.types import SelectionContext, SelectionResult

ROBUST_QUANTILE = 0.99
"""density_range="robust": the histogram's upper edge is this quantile of the distances."""

PSEUDO_COUNT = 1.0
"""Additive smoothing of the per-bin clear share, so rho_clr / rho_amb stays finite."""


@dataclass
class ClarityDensity:
    """Per-bin estimate of how often queries at an embedding distance get a clear answer."""

    edges: np.ndarray
    clear_counts: np.ndarray
    no_cop_counts: np.ndarray
    clear_share: np.ndarray
    """rho_clr per bin (smoothed; empty bins copy their nearest non-empty neighbour)."""
    rho: np.ndarray
    """The acceptance density rho per bin (integrates to 1 over the distance axis)."""
    mode: str
    """How rho was obtained: ``paper`` or a named fallback for a degenerate buffer."""

    def bin_of(self, distances: np.ndarray) -> np.ndarray:
        return np.clip(np.searchsorted(self.edges, distances, side="right") - 1, 0, len(self.rho) - 1)

    def acceptance(self, distances: np.ndarray) -> np.ndarray:
        """Acceptance probability rho(d) / max rho for each distance."""
        peak = self.rho.max()
        return self.rho[self.bin_of(distances)] / peak if peak > 0 else np.ones(len(distances))

    def to_dict(self) -> dict:
        return {
            "edges": self.edges.tolist(),
            "clear_counts": self.clear_counts.tolist(),
            "no_cop_counts": self.no_cop_counts.tolist(),
            "clear_share": self.clear_share.tolist(),
            "rho": self.rho.tolist(),
            "mode": self.mode,
        }


def estimate_clarity_density(
    labelled_distances: np.ndarray, is_clear: np.ndarray, max_distance: float, n_bins: int
) -> ClarityDensity:
    """Histogram labelled distances into ``n_bins`` equal bins on ``[0, max_distance]`` and build rho."""
    edges = np.linspace(0.0, max(float(max_distance), 1e-12), n_bins + 1)
    edges[-1] = np.inf  # anything beyond the last edge falls in the last bin
    clear_counts = np.histogram(labelled_distances[is_clear], bins=edges)[0].astype(np.float64)
    no_cop_counts = np.histogram(labelled_distances[~is_clear], bins=edges)[0].astype(np.float64)
    width = np.diff(edges[:-1]).mean() if n_bins > 1 else 1.0
    total = clear_counts + no_cop_counts
    share = (clear_counts + PSEUDO_COUNT) / (total + 2 * PSEUDO_COUNT)
    filled = np.flatnonzero(total > 0)
    if len(filled):
        nearest = filled[np.abs(np.arange(n_bins)[:, None] - filled[None, :]).argmin(axis=1)]
        share = np.where(total > 0, share, share[nearest])

    if clear_counts.sum() == 0 or no_cop_counts.sum() == 0:
        # Without both kinds of answer there is nothing to contrast: accept every candidate.
        rho = np.full(n_bins, 1.0 / (n_bins * width))
        mode = "no_ambiguous_labels" if no_cop_counts.sum() == 0 else "no_clear_labels"
        return ClarityDensity(edges, clear_counts, no_cop_counts, share, rho, mode)

    def normalised(values: np.ndarray) -> np.ndarray | None:
        mass = values.sum() * width
        return values / mass if mass > 0 else None

    rho_1 = normalised(np.maximum(0.0, share - (1.0 - share)))
    rho_2 = normalised(share / (1.0 - share))
    assert rho_2 is not None  # share > 0 everywhere (smoothed), so the ratio has positive mass
    if rho_1 is None:  # rho_clr <= rho_amb everywhere: only the ratio term carries information
        return ClarityDensity(edges, clear_counts, no_cop_counts, share, rho_2, "ratio_only")
    return ClarityDensity(edges, clear_counts, no_cop_counts, share, 0.5 * (rho_1 + rho_2), "paper")


def histogram_top(distances: np.ndarray, form: str = "robust") -> float:
    """The upper edge of the distance histogram: the largest distance, or (robust) its 99th percentile."""
    distances = np.asarray(distances, np.float64)
    if len(distances) == 0:
        return 0.0
    top = float(distances.max())
    if form == "robust":
        top = float(np.quantile(distances, ROBUST_QUANTILE))
    elif form != "max":
        raise ValueError(f"histogram_top: form must be 'robust' or 'max', got {form!r}")
    return top


def embedding_distances(context: SelectionContext, queries: np.ndarray) -> np.ndarray:
    """L2 distance between the embeddings of each query's two segments."""
    if context.embed is None:
        raise ValueError("embedding-based selection needs an encoder")
    z = context.embed(queries.reshape(-1)).reshape(len(queries), 2, -1)
    return np.linalg.norm(z[:, 0] - z[:, 1], axis=-1)


class RejectionSelector:
    """CLARIFY: rejection-sample a fresh pool by rho(d), then keep the M with the largest disagreement
    (``after_accept="random"``: a uniform M of the accepted; ``"weighted"``: the M of the whole pool with the
    largest disagreement x rho_clr(d))."""

    name = "rejection"
    needs_disagreement = True
    needs_embedding = True

    def __init__(self, config: SelectionConfig):
        self.config = config

    def select(self, context: SelectionContext, rng: np.random.Generator, m: int) -> SelectionResult:
        pool, distances, density = self._pool_and_density(context, rng, m)
        accepted = rng.random(len(pool)) < density.acceptance(distances)

        if self.config.after_accept == "weighted":
            # Issue 18.4: both signals at once -- the whole pool ranked by disagreement x rho_clr(d), the
            # estimated chance that the pair is answered (the expected uncertainty an answer resolves).
            assert context.disagreement is not None, "methods.build_parts pairs this selector with an ensemble"
            score = context.disagreement(pool) * density.clear_share[density.bin_of(distances)]
            chosen, topped_up = np.argsort(-score, kind="stable")[:m], 0
        else:
            chosen = np.flatnonzero(accepted)[self._keep(context, rng, pool[accepted], m)]
            topped_up = max(0, m - len(chosen))
        if topped_up:
            rejected = np.flatnonzero(~accepted)
            chosen = np.concatenate([chosen, rejected[self._keep(context, rng, pool[rejected], topped_up)]])
        metrics = {"accepted_share": float(accepted.mean()), "topped_up": int(topped_up)}
        return SelectionResult(pool[chosen], metrics | _pool_metrics(pool, distances, chosen, density))

    def _keep(self, context: SelectionContext, rng: np.random.Generator, candidates: np.ndarray, m: int) -> np.ndarray:
        """Indices of the ``m`` candidates to ask: largest disagreement (paper) or a uniform draw."""
        if self.config.after_accept == "random":
            return rng.permutation(len(candidates))[:m]
        return top_by_disagreement(context, candidates, m)

    def _pool_and_density(
        self, context: SelectionContext, rng: np.random.Generator, m: int
    ) -> tuple[np.ndarray, np.ndarray, ClarityDensity]:
        """A fresh candidate pool, its embedding distances, and rho estimated from the labels so far."""
        pool = sample_queries(context.segments, rng, m * self.config.candidates_per_query)
        distances = embedding_distances(context, pool)
        labelled = embedding_distances(context, context.buffer.queries)
        is_clear = is_answered(context.buffer.label)
        top = histogram_top(np.concatenate([distances, labelled]), self.config.density_range)
        return pool, distances, estimate_clarity_density(labelled, is_clear, top, self.config.n_bins)


def _pool_metrics(pool: np.ndarray, distances: np.ndarray, chosen: np.ndarray, density: ClarityDensity) -> dict:
    return {
        "pool_size": len(pool),
        "selected_mean_distance": float(distances[chosen].mean()),
        "pool_mean_distance": float(distances.mean()),
        "density": density.to_dict(),
    }


class DensitySelector(RejectionSelector):
    """Ablation of Table 5: the M pool queries with the highest clear share rho_clr(d)."""

    name = "density"
    needs_disagreement = False

    def select(self, context: SelectionContext, rng: np.random.Generator, m: int) -> SelectionResult:
        pool, distances, density = self._pool_and_density(context, rng, m)
        clear_share = density.clear_share[density.bin_of(distances)]
        # Highest rho_clr first; ties (same bin) broken by a random permutation for diversity.
        chosen = np.lexsort((rng.permutation(len(pool)), -clear_share))[:m]
        return SelectionResult(pool[chosen], _pool_metrics(pool, distances, chosen, density))
