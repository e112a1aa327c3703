import numpy as np
import pytest

from clarify.configs import SelectionConfig
from clarify.data import SegmentIndex
from clarify.feedback import Label, PreferenceBuffer
from clarify.selection import SelectionContext, make_selector
from clarify.selection.rejection import estimate_clarity_density
from conftest import synthetic_dataset


def test_rho_follows_the_paper_formula():
    # 4 bins on [0, 4): clear shares (with +1 smoothing) 1/10, 3/10... built from counts
    distances = np.array([0.5] * 8 + [1.5] * 8 + [2.5] * 8 + [3.5] * 8)
    is_clear = np.array([0] * 7 + [1] + [0] * 4 + [1] * 4 + [1] * 6 + [0] * 2 + [1] * 8, bool)
    density = estimate_clarity_density(distances, is_clear, 4.0, 4)
    share = (np.array([1, 4, 6, 8]) + 1) / (8 + 2)
    np.testing.assert_allclose(density.clear_share, share)
    rho1 = np.maximum(0, 2 * share - 1)
    rho1 /= rho1.sum()
    rho2 = share / (1 - share)
    rho2 /= rho2.sum()
    np.testing.assert_allclose(density.rho, 0.5 * (rho1 + rho2))  # bin width 1
    assert density.mode == "paper"


def test_acceptance_frequencies_match_target_density():
    rng = np.random.default_rng(0)
    labelled = rng.uniform(0, 1, 5000)
    is_clear = rng.random(5000) < labelled  # clearer at larger distance
    density = estimate_clarity_density(labelled, is_clear, 1.0, 10)
    pool = rng.beta(2, 5, 2_000_000)  # the pool's own distance density p
    accepted = pool[rng.random(len(pool)) < density.acceptance(pool)]
    observed = np.histogram(accepted, bins=density.edges[:-1].tolist() + [1.0])[0] / len(accepted)
    p = np.histogram(pool, bins=density.edges[:-1].tolist() + [1.0])[0] / len(pool)
    target = p * density.rho
    target /= target.sum()
    assert np.abs(observed - target).sum() / 2 < 0.02  # total-variation distance
    assert accepted.mean() > pool.mean()  # shifted toward clearly distinguishable distances


def test_degenerate_buffers_are_defined():
    no_ambiguous = estimate_clarity_density(np.array([0.2, 0.4]), np.array([True, True]), 1.0, 8)
    assert no_ambiguous.mode == "no_ambiguous_labels"
    np.testing.assert_allclose(no_ambiguous.acceptance(np.array([0.1, 0.9])), 1.0)
    empty = estimate_clarity_density(np.zeros(0), np.zeros(0, bool), 1.0, 8)
    assert np.isfinite(empty.rho).all()
    # Empty bins copy the nearest filled bin rather than inventing a value.
    sparse = estimate_clarity_density(np.array([0.05, 0.06, 0.95]), np.array([False, False, True]), 1.0, 10)
    assert sparse.clear_share[1] == sparse.clear_share[0] and sparse.clear_share[8] == sparse.clear_share[9]
    assert np.isfinite(sparse.rho).all() and sparse.rho.max() > 0


def _context(labels_by_distance):
    ds = synthetic_dataset(episodes=4, length=100)
    index = SegmentIndex.of(ds, 10)
    position = np.random.default_rng(1).uniform(0, 1, len(ds))  # a 1-D "embedding" per start
    embed = lambda starts: position[starts][:, None]  # noqa: E731
    rng = np.random.default_rng(2)
    starts = index.sample(rng, 400).reshape(200, 2)
    d = np.abs(position[starts[:, 0]] - position[starts[:, 1]])
    buffer = PreferenceBuffer()
    buffer.add(starts, labels_by_distance(d), 0)
    disagreement = lambda q: np.abs(position[q[:, 0]] - position[q[:, 1]])  # noqa: E731
    return SelectionContext(index, buffer, disagreement=disagreement, embed=embed), position


def test_rejection_selector_prefers_clear_distances_and_reports():
    context, position = _context(lambda d: np.where(d > 0.3, Label.SECOND, Label.NO_COP))
    selector = make_selector("rejection", SelectionConfig(candidates_per_query=20, n_bins=10))
    result = selector.select(context, np.random.default_rng(3), 50)
    assert result.queries.shape == (50, 2)
    d = np.abs(position[result.queries[:, 0]] - position[result.queries[:, 1]])
    assert (d > 0.3).mean() > 0.9
    assert 0 < result.metrics["accepted_share"] < 1 and result.metrics["density"]["mode"] == "paper"
    assert len(result.metrics["density"]["rho"]) == 10  # n_bins is a real parameter


def test_rejection_selector_tops_up_when_too_few_are_accepted():
    context, _ = _context(lambda d: np.where(d > 0.7, Label.SECOND, Label.NO_COP))
    selector = make_selector("rejection", SelectionConfig(candidates_per_query=2, n_bins=10))
    result = selector.select(context, np.random.default_rng(3), 50)
    assert len(result.queries) == 50 and result.metrics["topped_up"] > 0


def test_density_selector_and_unknown_selector():
    context, position = _context(lambda d: np.where(d > 0.3, Label.SECOND, Label.NO_COP))
    result = make_selector("density", SelectionConfig()).select(context, np.random.default_rng(0), 20)
    d = np.abs(position[result.queries[:, 0]] - position[result.queries[:, 1]])
    assert (d > 0.3).all()
    from clarify.errors import ClarifyError

    with pytest.raises(ClarifyError):
        make_selector("best", SelectionConfig())


def test_disagreement_selector_takes_the_most_uncertain():
    context, position = _context(lambda d: np.where(d > 0.3, Label.SECOND, Label.NO_COP))
    result = make_selector("disagreement", SelectionConfig(candidates_per_query=10)).select(
        context, np.random.default_rng(0), 10
    )
    chosen = context.disagreement(result.queries)
    assert chosen.min() >= np.quantile(context.disagreement(context.buffer.queries), 0.8)


def test_density_estimate_is_stable_under_one_extreme_distance():
    """One far pair must not squeeze every other distance into the first bins (issue 9.5)."""
    from clarify.selection.rejection import histogram_top

    rng = np.random.default_rng(0)
    labelled = rng.uniform(0, 1, 400)
    is_clear = rng.random(400) < labelled
    pool = rng.uniform(0, 1, 1000)
    probe = np.linspace(0.05, 0.95, 10)

    def acceptance(form, extra):
        everything = np.concatenate([pool, labelled, extra])
        density = estimate_clarity_density(labelled, is_clear, histogram_top(everything, form), 8)
        return density.acceptance(probe), density

    clean, _ = acceptance("robust", np.zeros(0))
    robust, density = acceptance("robust", np.array([1000.0]))
    np.testing.assert_allclose(robust, clean, atol=0.15)
    assert density.edges[-2] < 2.0  # the histogram still spans the bulk; the outlier sits in the last bin
    assert density.acceptance(np.array([1000.0]))[0] == density.acceptance(np.array([density.edges[-2]]))[0]
    squashed, _ = acceptance("max", np.array([1000.0]))
    assert np.ptp(squashed) == 0  # what the robust range avoids: every bulk distance in one bin


def test_equal_answers_count_as_clear_in_the_density():
    from clarify.feedback.labels import Label

    context, _ = _context(lambda d: np.where(d > 0.3, Label.EQUAL, Label.NO_COP))
    selector = make_selector("rejection", SelectionConfig(candidates_per_query=20, n_bins=10))
    density = selector.select(context, np.random.default_rng(3), 20).metrics["density"]
    assert sum(density["clear_counts"]) == int((context.buffer.label == Label.EQUAL).sum())
    assert density["mode"] == "paper"


def test_after_accept_random_keeps_accepted_candidates_not_the_most_uncertain():
    context, position = _context(lambda d: np.where(d > 0.3, Label.SECOND, Label.NO_COP))

    def chosen_disagreement(after_accept):
        config = SelectionConfig(candidates_per_query=20, n_bins=10, after_accept=after_accept)
        result = make_selector("rejection", config).select(context, np.random.default_rng(3), 50)
        d = np.abs(position[result.queries[:, 0]] - position[result.queries[:, 1]])
        assert (d > 0.3).mean() > 0.8  # both keep to the accepted (clear) distances
        return context.disagreement(result.queries).mean()

    assert chosen_disagreement("disagreement") > chosen_disagreement("random") + 0.05
    from clarify.errors import ClarifyError

    with pytest.raises(ClarifyError, match="after_accept"):
        SelectionConfig(after_accept="best")


def test_after_accept_weighted_keeps_disagreement_but_not_at_the_price_of_clarity():
    """An ensemble disagrees most on near-ties; weighting by rho_clr keeps the uncertain *and* answerable ones."""
    # Clear beyond 0.27, which is an edge of this context's 10-bin histogram, so rho_clr can resolve it.
    context, position = _context(lambda d: np.where(d > 0.27, Label.SECOND, Label.NO_COP))

    def tie_disagreement(q):
        d = np.abs(position[q[:, 0]] - position[q[:, 1]])
        return np.exp(-(((d - 0.22) / 0.1) ** 2))  # largest on near-ties, inside the ambiguous range

    context = SelectionContext(context.segments, context.buffer, disagreement=tie_disagreement, embed=context.embed)

    def chosen(after_accept):
        config = SelectionConfig(candidates_per_query=20, n_bins=10, after_accept=after_accept)
        result = make_selector("rejection", config).select(context, np.random.default_rng(3), 50)
        assert result.metrics["density"]["edges"][3] == pytest.approx(0.27, abs=0.005)
        d = np.abs(position[result.queries[:, 0]] - position[result.queries[:, 1]])
        return (d > 0.27).mean(), tie_disagreement(result.queries).mean()

    clear_weighted, disagreement_weighted = chosen("weighted")
    clear_paper, _ = chosen("disagreement")
    _, disagreement_random = chosen("random")
    oprl = make_selector("disagreement", SelectionConfig(candidates_per_query=20)).select(
        context, np.random.default_rng(3), 50).queries
    clear_oprl = (np.abs(position[oprl[:, 0]] - position[oprl[:, 1]]) > 0.27).mean()
    assert clear_weighted >= clear_paper and clear_weighted > clear_oprl + 0.5  # the weight avoids the near-ties
    assert disagreement_weighted > disagreement_random + 0.05  # and still asks where the ensemble is unsure
