"""One round's embedding diagnostics as the pipeline logs them (``embedding_*`` fields, issue 13.1).

Evaluation only: the caller passes the held-out pairs' TRUE return gaps (from the scripted teacher);
nothing here reaches a learner or a selector. The density is rebuilt exactly as CLARIFY's next
selection will build it (the labels so far, under the encoder just trained), with the held-out pairs
standing in for its candidate pool.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from clarify.configs import SelectionConfig
from clarify.embedding.diagnostics import embedding_diagnostics
from clarify.feedback.labels import is_answered
from clarify.selection.rejection import estimate_clarity_density, histogram_top


def pair_distances(embed: Callable[[np.ndarray], np.ndarray], queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(distances (n,), norms (2n,))`` of ``(n, 2)`` queries under ``embed`` (segment starts -> z)."""
    queries = np.asarray(queries, np.int64).reshape(-1, 2)
    z = embed(queries.ravel()).reshape(len(queries), 2, -1)
    return np.linalg.norm(z[:, 0] - z[:, 1], axis=-1), np.linalg.norm(z.reshape(-1, z.shape[-1]), axis=-1)


def round_diagnostics(
    embed: Callable[[np.ndarray], np.ndarray],
    heldout_pairs: np.ndarray,
    return_gaps: np.ndarray,
    skip_threshold: float,
    labelled_queries: np.ndarray,
    labels: np.ndarray,
    config: SelectionConfig,
) -> dict:
    """``embedding_diagnostics`` of uniform held-out pairs, keys prefixed ``embedding_`` for metrics.jsonl.

    ``heldout_pairs``: ``(n, 2)`` uniform random queries (not filtered by the teacher: the point is
    how distance separates clear from ambiguous pairs); ``return_gaps``: their true |R0 - R1|;
    ``labelled_queries`` / ``labels``: the preference buffer so far.
    """
    distances, norms = pair_distances(embed, heldout_pairs)
    density = None
    if len(labels):
        labelled, _ = pair_distances(embed, labelled_queries)
        top = histogram_top(np.concatenate([distances, labelled]), config.density_range)
        density = estimate_clarity_density(labelled, is_answered(labels), top, config.n_bins)
    diagnostics = embedding_diagnostics(distances, return_gaps, skip_threshold, density, norms=norms)
    return {f"embedding_{key}": value for key, value in diagnostics.items()}
