"""The paper's intuitive example: L_quad alone orders free 2-D embeddings by value."""

import json

import numpy as np
import pytest
import torch

from clarify.embedding.quad_example import (
    first_principal_component,
    optimise_quad_embeddings,
    run_quad_example,
    spearman,
)


def test_spearman_and_pc1_helpers():
    x = np.arange(10.0)
    assert spearman(x, x**3) == pytest.approx(1.0)
    assert spearman(x, -x) == pytest.approx(-1.0)
    points = np.stack([x, 2 * x + 1], axis=1)  # all on one line: PC1 is the line itself
    assert abs(spearman(x, first_principal_component(points))) == pytest.approx(1.0)


def test_quad_example_orders_points_by_value(tmp_path):
    summary = run_quad_example(tmp_path, seed=0, steps=600)
    assert summary["spearman_value_pc1"] > 0.9
    assert summary["final_loss"] < summary["initial_loss"]
    assert np.isfinite(summary["max_norm"])
    payload = json.loads((tmp_path / "quad_example.json").read_text())
    points = payload["points"]
    assert len(points) == 1000
    assert all(0.0 <= p["value"] <= 1.0 and len(p["embedding"]) == 2 for p in points)
    # the reported measure is recomputable from the written points
    values = np.array([p["value"] for p in points])
    embeddings = np.array([p["embedding"] for p in points])
    assert abs(spearman(values, first_principal_component(embeddings))) == summary["spearman_value_pc1"]
    assert (tmp_path / "quad_example.png").stat().st_size > 1000


def test_without_quad_loss_the_embedding_is_not_ordered():
    """Control: the measure is not high by construction (norm penalty alone keeps a random cloud)."""
    rng = np.random.default_rng(0)
    values = rng.uniform(size=1000)
    embeddings, _ = optimise_quad_embeddings(
        values, rng, torch.Generator().manual_seed(0), steps=200, lambda_quad=0.0
    )
    assert abs(spearman(values, first_principal_component(embeddings))) < 0.2


def test_same_seed_same_embedding(tmp_path):
    a = run_quad_example(tmp_path / "a", seed=3, steps=50, figure=False)
    b = run_quad_example(tmp_path / "b", seed=3, steps=50, figure=False)
    assert (tmp_path / "a" / "quad_example.json").read_text() == (tmp_path / "b" / "quad_example.json").read_text()
    assert a["spearman_value_pc1"] == b["spearman_value_pc1"]


def test_sphere_form_holds_unit_norm_and_orders_points(tmp_path):
    summary = run_quad_example(tmp_path, seed=0, steps=600, norm_form="sphere", figure=False)
    assert summary["mean_norm"] == pytest.approx(1.0, abs=1e-5) and summary["max_norm"] < 1.0 + 1e-5
    assert summary["spearman_value_pc1"] > 0.75  # an arc of the unit circle: PC1 orders it less linearly
    squared = run_quad_example(tmp_path / "sq", seed=0, steps=600, figure=False)
    assert squared["mean_norm"] > 3.0  # what the sphere avoids: lambda_norm = 0.1 lets ||z|| drift far from 1
