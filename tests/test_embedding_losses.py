"""The four embedding losses against hand-computed values on tiny tensors."""

import math

import pytest
import torch

from clarify.embedding.losses import (
    ambiguity_loss,
    l2_distance,
    norm_loss,
    ordered_pairs,
    quadrilateral_loss,
    recon_loss,
    total_loss,
)


def t(values):
    return torch.tensor(values, dtype=torch.float32, requires_grad=True)


def test_l2_distance_rowwise():
    assert l2_distance(t([[0.0, 0.0], [1.0, 1.0]]), t([[3.0, 4.0], [1.0, 1.0]])).tolist() == [5.0, 0.0]


def test_recon_loss_is_mean_l2_norm_of_action_error():
    predicted = t([[[0.0, 0.0], [3.0, 4.0]], [[1.0, 0.0], [0.0, 0.0]]])  # (2 segments, 2 steps, 2)
    actions = torch.zeros(2, 2, 2)
    # per-step error norms 0, 5, 1, 0 -> mean 1.5 (not the MSE, which would be (25 + 1) / 8)
    assert recon_loss(predicted, actions).item() == pytest.approx(1.5)


def test_ambiguity_loss_both_terms():
    z0 = t([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    z1 = t([[3.0, 4.0], [1.0, 0.0], [0.0, 2.0]])
    is_clear = torch.tensor([True, False, False])
    # -E_clear d + E_nocop d = -5 + (1 + 2) / 2
    loss = ambiguity_loss(z0, z1, is_clear)
    assert loss.item() == pytest.approx(-3.5)
    loss.backward()
    # the clear pair is pushed apart, the no_cop pairs pulled together
    assert z1.grad[0].tolist() == pytest.approx([-0.6, -0.8])
    assert z1.grad[1].tolist() == pytest.approx([0.5, 0.0])


def test_ambiguity_loss_no_clear_pairs():
    z0, z1 = t([[0.0, 0.0], [0.0, 0.0]]), t([[3.0, 4.0], [1.0, 0.0]])
    assert ambiguity_loss(z0, z1, torch.tensor([False, False])).item() == pytest.approx(3.0)


def test_ambiguity_loss_no_nocop_pairs():
    z0, z1 = t([[0.0, 0.0], [0.0, 0.0]]), t([[3.0, 4.0], [1.0, 0.0]])
    assert ambiguity_loss(z0, z1, torch.tensor([True, True])).item() == pytest.approx(-3.0)


def test_ambiguity_loss_empty_and_identical_pairs_have_finite_gradients():
    empty = t([[0.0, 0.0]])[:0]
    loss = ambiguity_loss(empty, empty, torch.zeros(0, dtype=torch.bool))
    assert loss.item() == 0.0
    z0, z1 = t([[1.0, 2.0]]), t([[1.0, 2.0]])  # zero distance: gradient must not be NaN
    ambiguity_loss(z0, z1, torch.tensor([False])).backward()
    assert torch.isfinite(z0.grad).all()


def test_quadrilateral_loss_unit_square():
    # z+ = (0,0), z- = (1,0), z+' = (0,1), z-' = (1,1):
    # d(z+, z-') = d(z+', z-) = sqrt 2, d(z+, z+') = d(z-, z-') = 1
    loss = quadrilateral_loss(t([[0.0, 0.0]]), t([[1.0, 0.0]]), t([[0.0, 1.0]]), t([[1.0, 1.0]]))
    assert loss.item() == pytest.approx(-(2 * math.sqrt(2) - 2))


def test_quadrilateral_loss_mean_over_rows_and_sign():
    # row 1: the unit square above (loss -(2 sqrt 2 - 2)); row 2: the same square with the two
    # positives on a diagonal, so l(z+, z-') + l(z+', z-) = 2 and l(z+, z+') + l(z-, z-') = 2 sqrt 2
    z_plus = t([[0.0, 0.0], [0.0, 0.0]])
    z_minus = t([[1.0, 0.0], [1.0, 0.0]])
    z_plus2 = t([[0.0, 1.0], [1.0, 1.0]])
    z_minus2 = t([[1.0, 1.0], [0.0, 1.0]])
    rows = [-(2 * math.sqrt(2) - 2), -(2 - 2 * math.sqrt(2))]
    loss = quadrilateral_loss(z_plus, z_minus, z_plus2, z_minus2)
    assert loss.item() == pytest.approx(sum(rows) / 2, abs=1e-6)
    single = quadrilateral_loss(z_plus[1:], z_minus[1:], z_plus2[1:], z_minus2[1:])
    assert single.item() == pytest.approx(rows[1])


def test_quadrilateral_loss_empty_is_zero_with_gradient_path():
    z = t([[0.0, 0.0]])
    loss = quadrilateral_loss(z[:0], z[:0], z[:0], z[:0])
    assert loss.item() == 0.0
    loss.backward()
    assert z.grad.abs().sum().item() == 0.0


def test_norm_loss_forms():
    z = t([[3.0, 4.0], [0.0, 0.0]])
    assert norm_loss(z).item() == pytest.approx(((5 - 1) ** 2 + (0 - 1) ** 2) / 2)
    assert norm_loss(z, form="max").item() == pytest.approx((5 + 1) / 2)
    assert norm_loss(z, form="sphere").item() == 0.0  # the encoder projects onto the sphere instead
    norm_loss(z).backward()
    assert torch.isfinite(z.grad).all()
    with pytest.raises(ValueError):
        norm_loss(z, form="cube")


def test_norm_loss_squared_pulls_small_embeddings_outward():
    z = t([[0.3, 0.4]])  # norm 0.5: the paper's max form has no gradient here, ours pushes outward
    norm_loss(z).backward()
    assert (z.grad * z).sum().item() < 0
    z2 = t([[0.3, 0.4]])
    norm_loss(z2, form="max").backward()
    assert z2.grad.abs().sum().item() == 0.0


def test_total_loss_weights_and_ablation_switches():
    recon, amb, quad, norm = (torch.tensor(v) for v in (1.0, 2.0, 3.0, 4.0))
    assert total_loss(recon, amb, quad, norm).item() == pytest.approx(1 + 0.1 * 2 + 1.0 * 3 + 0.1 * 4)
    assert total_loss(recon, amb, quad, norm, use_amb_loss=False).item() == pytest.approx(1 + 3 + 0.4)
    assert total_loss(recon, amb, quad, norm, use_quad_loss=False).item() == pytest.approx(1 + 0.2 + 0.4)
    weighted = total_loss(recon, amb, quad, norm, lambda_amb=1.0, lambda_quad=0.5, lambda_norm=0.0)
    assert weighted.item() == pytest.approx(1 + 2 + 1.5)


def test_ordered_pairs_covers_every_pair_once():
    i, j = ordered_pairs(4)
    pairs = sorted(zip(i.tolist(), j.tolist()))
    assert pairs == [(a, b) for a in range(4) for b in range(4) if a != b]
    for n in (0, 1):
        i, j = ordered_pairs(n)
        assert len(i) == len(j) == 0
