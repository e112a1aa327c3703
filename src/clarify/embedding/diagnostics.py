"""Does embedding distance still predict clarity? An evaluation-only measure of CLARIFY's embedding (issue 13.1).

CLARIFY's selector bets that far-apart embeddings mean clearly different returns (Section 4.3). This
module checks the bet on held-out random pairs, using their TRUE return gaps, which only an
evaluation may read (like the reward model's held-out pair accuracy):

- ``spearman``: rank correlation between embedding distance and the true return gap |R0 - R1|;
- ``clear_auc``: probability that a random clear pair (gap >= the skip threshold) lies farther apart
  than a random ambiguous one (0.5 = distance says nothing about clarity);
- per distance bin of the selector's own histogram: the held-out pairs' true clear share next to the
  clear share rho_clr the selector estimated from its labels, and the acceptance it applied;
- ``accept_clarity``: the clear share the selector's acceptance rule would get on these pairs
  (each pair weighted by its acceptance probability), next to ``base_clarity``, the uniform rate.

Everything here is a pure function of arrays: the caller supplies the distances, the true gaps and
the density the selector used; nothing is trained or sampled.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from scipy.stats import rankdata, spearmanr


def _density_arrays(density: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``(edges, clear_share, acceptance per bin)`` of a ``selection.rejection.ClarityDensity`` or its
    ``to_dict()`` form (read by attribute or key: ``embedding/`` may not import ``selection/``)."""
    if density is None:
        return None
    if isinstance(density, Mapping):
        edges, share, rho = (density[k] for k in ("edges", "clear_share", "rho"))
    else:
        edges, share, rho = density.edges, density.clear_share, density.rho
    edges, share, rho = (np.asarray(a, np.float64) for a in (edges, share, rho))
    peak = rho.max(initial=0.0)
    acceptance = rho / peak if peak > 0 else np.ones_like(rho)
    return edges, share, acceptance


def clear_auc(distances: np.ndarray, is_clear: np.ndarray) -> float | None:
    """P(d_clear > d_ambiguous) over all (clear, ambiguous) pairs, ties counting 1/2 (Mann-Whitney U / n1 n0)."""
    n_clear, n_amb = int(is_clear.sum()), int((~is_clear).sum())
    if n_clear == 0 or n_amb == 0:
        return None
    ranks = rankdata(distances)
    u = ranks[is_clear].sum() - n_clear * (n_clear + 1) / 2
    return float(u / (n_clear * n_amb))


def embedding_diagnostics(
    distances: np.ndarray,
    return_gaps: np.ndarray,
    skip_threshold: float,
    density: Any = None,
    norms: np.ndarray | None = None,
) -> dict:
    """How well embedding distance predicts clarity on held-out pairs.

    ``distances``: embedding distance of each held-out pair (n,); ``return_gaps``: the pair's true
    |R0 - R1| (n,); ``skip_threshold``: the teacher's epsilon * H * r_avg (a gap below it is
    answered no_cop); ``density``: the ClarityDensity (or its ``to_dict()``) the selector used this
    round, or None before the first CLARIFY selection; ``norms``: optional ||z|| of the held-out
    segments. Returns plain floats and lists (JSON-ready); keys are meant to be logged as
    ``embedding_<key>``. Values that cannot be computed (constant inputs, one class) are None.
    """
    distances = np.asarray(distances, np.float64).reshape(-1)
    return_gaps = np.abs(np.asarray(return_gaps, np.float64).reshape(-1))
    if distances.shape != return_gaps.shape:
        raise ValueError(f"distances {distances.shape} and return_gaps {return_gaps.shape} differ in length")
    is_clear = return_gaps >= skip_threshold
    out: dict = {
        "pairs": int(len(distances)),
        "spearman": None,
        "clear_auc": clear_auc(distances, is_clear),
        "base_clarity": float(is_clear.mean()) if len(distances) else None,
        "mean_distance": float(distances.mean()) if len(distances) else None,
    }
    if len(distances) > 2 and np.ptp(distances) > 0 and np.ptp(return_gaps) > 0:
        out["spearman"] = float(spearmanr(distances, return_gaps).statistic)
    if norms is not None and len(norms):
        out["mean_norm"] = float(np.mean(norms))

    arrays = _density_arrays(density)
    if arrays is not None and len(distances):
        edges, estimated_share, acceptance = arrays
        n_bins = len(estimated_share)
        bins = np.clip(np.searchsorted(edges, distances, side="right") - 1, 0, n_bins - 1)
        counts = np.bincount(bins, minlength=n_bins)
        clear_counts = np.bincount(bins, weights=is_clear.astype(np.float64), minlength=n_bins)
        true_share = np.where(counts > 0, clear_counts / np.maximum(counts, 1), np.nan)
        weights = acceptance[bins]
        out |= {
            "bin_edges": [float(e) for e in edges],
            "bin_count": counts.tolist(),
            "bin_true_clear_share": [None if np.isnan(s) else float(s) for s in true_share],
            "bin_estimated_clear_share": [float(s) for s in estimated_share],
            "bin_acceptance": [float(a) for a in acceptance],
            "accept_rate": float(weights.mean()),
            "accept_clarity": float((weights * is_clear).sum() / weights.sum()) if weights.sum() > 0 else None,
        }
    return out
