"""embedding_diagnostics: distance against the true return gap, per bin against the selector's estimate."""

import numpy as np
import pytest

from clarify.embedding.diagnostics import clear_auc, embedding_diagnostics
from clarify.selection.rejection import estimate_clarity_density


def test_informative_and_uninformative_distances():
    rng = np.random.default_rng(0)
    gaps = rng.exponential(1.0, 3000)
    informative = embedding_diagnostics(gaps + 0.1 * rng.normal(size=3000), gaps, skip_threshold=1.0)
    noise = embedding_diagnostics(rng.uniform(size=3000), gaps, skip_threshold=1.0)
    assert informative["spearman"] > 0.9 and informative["clear_auc"] > 0.95
    assert abs(noise["spearman"]) < 0.1 and abs(noise["clear_auc"] - 0.5) < 0.05
    assert informative["base_clarity"] == pytest.approx((gaps >= 1.0).mean())
    assert "bin_true_clear_share" not in informative  # no density given


def test_per_bin_shares_and_the_acceptance_rules_clarity():
    rng = np.random.default_rng(1)
    distances = rng.uniform(0, 1, 4000)
    gaps = np.where(rng.random(4000) < distances, 2.0, 0.0)  # clear with probability = distance
    density = estimate_clarity_density(distances[:500], gaps[:500] >= 1.0, 1.0, 4)
    out = embedding_diagnostics(distances, gaps, 1.0, density.to_dict(), norms=np.full(10, 2.0))
    np.testing.assert_allclose(out["bin_true_clear_share"], [0.125, 0.375, 0.625, 0.875], atol=0.05)
    assert sum(out["bin_count"]) == 4000 and out["mean_norm"] == 2.0
    assert out["accept_clarity"] > out["base_clarity"] + 0.1  # accepting far pairs pays here
    same = embedding_diagnostics(distances, gaps, 1.0, density)  # the dataclass works as well as its dict
    assert same["accept_clarity"] == out["accept_clarity"]


def test_degenerate_inputs():
    assert clear_auc(np.array([1.0, 2.0]), np.array([True, True])) is None
    assert clear_auc(np.array([1.0, 2.0]), np.array([False, True])) == 1.0
    out = embedding_diagnostics(np.ones(5), np.arange(5.0), 2.0)
    assert out["spearman"] is None and out["clear_auc"] == 0.5
    with pytest.raises(ValueError):
        embedding_diagnostics(np.ones(3), np.ones(4), 1.0)


def test_round_diagnostics_rebuild_the_selectors_density():
    from clarify.configs import SelectionConfig
    from clarify.feedback.labels import Label
    from clarify.selection.diagnostics import round_diagnostics

    rng = np.random.default_rng(2)
    position = rng.uniform(0, 1, 500)  # a 1-D "embedding" per segment start; the true return is 10 x position
    embed = lambda starts: position[starts][:, None]  # noqa: E731
    pairs = rng.integers(0, 500, size=(2000, 2))
    gaps = 10 * np.abs(position[pairs[:, 0]] - position[pairs[:, 1]])
    labelled = rng.integers(0, 500, size=(300, 2))
    labelled_gaps = 10 * np.abs(position[labelled[:, 0]] - position[labelled[:, 1]])
    labels = np.where(labelled_gaps >= 3.0, Label.EQUAL, Label.NO_COP)  # equal answers count as answered
    out = round_diagnostics(embed, pairs, gaps, 3.0, labelled, labels, SelectionConfig(n_bins=8))
    assert all(key.startswith("embedding_") for key in out)
    assert out["embedding_spearman"] == pytest.approx(1.0)
    assert out["embedding_mean_norm"] == pytest.approx(position[pairs.ravel()].mean())
    assert out["embedding_accept_clarity"] > out["embedding_base_clarity"] + 0.2
    assert len(out["embedding_bin_estimated_clear_share"]) == 8
    before_any_label = round_diagnostics(embed, pairs, gaps, 3.0, labelled[:0], labels[:0], SelectionConfig())
    assert "embedding_bin_count" not in before_any_label and before_any_label["embedding_clear_auc"] == 1.0
