"""The four embedding losses of CLARIFY as pure functions on tensors (Sections 4.1 and 4.3).

The distance l(., .) is the L2 distance (Section 4.3). Distances use ``torch.linalg.vector_norm``,
whose gradient at a zero vector is 0 (not NaN), so identical embeddings are safe.
Every loss is well defined on empty inputs: an expectation over nothing contributes 0.
"""

from __future__ import annotations

import torch


def l2_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Row-wise L2 distance ``||a - b||_2`` over the last dimension."""
    return torch.linalg.vector_norm(a - b, dim=-1)


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values[mask]``; 0 (with a gradient path) when the mask is empty."""
    weights = mask.to(values.dtype)
    return (values * weights).sum() / weights.sum().clamp_min(1.0)


def recon_loss(pred_actions: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """L_recon (Eq. recon): mean over segments and steps of ``||a_hat - a||_2``.

    The paper's form (the L2 norm of each step's action error, not squared) is used rather than
    HIM's per-coordinate MSE, because Eq. recon states it; for actions in [-1, 1] it is of the same
    order as the distance-based contrastive terms that the lambdas weigh it against.
    """
    return l2_distance(pred_actions, actions).mean()


def ambiguity_loss(z0: torch.Tensor, z1: torch.Tensor, is_clear: torch.Tensor) -> torch.Tensor:
    """L_amb (Eq. loss_dist): ``-E_clear[l(z0, z1)] + E_ambiguous[l(z0, z1)]``.

    ``z0, z1``: ``(n, d)`` embeddings of each query's two segments; ``is_clear``: ``(n,)`` bool,
    True for p in {0, 1}, False for no_cop. Both expectations are always computed (the reference
    code's precedence slip dropped one, NOTES.md); a side with no pairs contributes 0.
    """
    distance = l2_distance(z0, z1)
    is_clear = is_clear.to(torch.bool)
    return -_masked_mean(distance, is_clear) + _masked_mean(distance, ~is_clear)


def quadrilateral_loss(
    z_plus: torch.Tensor, z_minus: torch.Tensor, z_plus2: torch.Tensor, z_minus2: torch.Tensor
) -> torch.Tensor:
    """L_quad (Eq. loss_quad) over aligned rows of two clear queries (sigma+, sigma-), (sigma+', sigma-'):

    ``-mean[ l(z+, z-') + l(z+', z-) - l(z+, z+') - l(z-, z-') ]``; 0 for no rows.
    """
    margin = (
        l2_distance(z_plus, z_minus2)
        + l2_distance(z_plus2, z_minus)
        - l2_distance(z_plus, z_plus2)
        - l2_distance(z_minus, z_minus2)
    )
    return -margin.sum() / max(margin.numel(), 1)


def ordered_pairs(n: int, device: torch.device | str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """Index arrays ``(i, j)`` of all n(n-1) ordered pairs with i != j among n items (empty if n < 2).

    Used to form every pair of clear queries of a batch for L_quad.
    """
    if n < 2:
        empty = torch.zeros(0, dtype=torch.int64, device=device)
        return empty, empty
    i = torch.arange(n, device=device).repeat_interleave(n - 1)
    offsets = torch.arange(1, n, device=device).repeat(n)
    return i, (i + offsets) % n


def norm_loss(z: torch.Tensor, form: str = "squared") -> torch.Tensor:
    """L_norm: keep ``||z||`` near 1 (Section 4.3). ``form``:

    - ``"squared"``: ``mean (||z|| - 1)^2`` (the reference code's form);
    - ``"max"``: the paper's literal ``mean max(||z||, 1)``;
    - ``"sphere"``: 0 -- the encoder projects z onto the unit sphere, so there is nothing to penalise.

    Why the literal max form cannot hold ||z|| near 1: L_amb's clear term and L_quad are both
    homogeneous of degree 1 in the embedding scale (L(c z) = c L(z)), and so is the max form for
    ||z|| > 1. Once the contrastive terms are more negative than lambda_norm * E||z|| (as soon as
    the embedding is ordered), scaling z up lowers the total loss without bound; the max form also
    exerts no force inside the unit ball, so it cannot stop the collapse to the origin that
    Section 4.3 warns about. The squared penalty is bounded below, but balances the contrastive
    terms at ||z|| ~ 1 + (their magnitude) / (2 lambda_norm), i.e. far from 1 at lambda_norm = 0.1
    (docs/clarity.md measures it); the sphere holds ||z|| = 1 exactly.
    """
    norms = torch.linalg.vector_norm(z, dim=-1)
    if norms.numel() == 0 or form == "sphere":
        return norms.sum() * 0.0
    if form == "squared":
        return (norms - 1.0).square().mean()
    if form == "max":
        return norms.clamp_min(1.0).mean()
    raise ValueError(f"norm_loss: form must be 'squared', 'max' or 'sphere', got {form!r}")


def total_loss(
    recon: torch.Tensor,
    amb: torch.Tensor,
    quad: torch.Tensor,
    norm: torch.Tensor,
    *,
    lambda_amb: float = 0.1,
    lambda_quad: float = 1.0,
    lambda_norm: float = 0.1,
    use_amb_loss: bool = True,
    use_quad_loss: bool = True,
) -> torch.Tensor:
    """Eq. total_loss: ``L_recon + lambda_amb L_amb + lambda_quad L_quad + lambda_norm L_norm``,
    with the ablation switches of Table 6 removing L_amb or L_quad."""
    loss = recon + lambda_norm * norm
    if use_amb_loss:
        loss = loss + lambda_amb * amb
    if use_quad_loss:
        loss = loss + lambda_quad * quad
    return loss
