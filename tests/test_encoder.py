"""The trajectory encoder, action decoder and EncoderTrainer."""

import io
from dataclasses import replace

import numpy as np
import pytest
import torch

from clarify.configs import EncoderConfig, resolve
from clarify.data.dataset import OfflineDataset
from clarify.data.segments import SegmentIndex
from clarify.embedding import EncoderDecoder, EncoderTrainer
from clarify.embedding.encoder import dropout_multiplier
from clarify.errors import ClarifyError
from clarify.feedback.buffer import PreferenceBuffer

H = 10  # short segments keep the tests fast
OBS_DIM, ACT_DIM = 6, 2


def small_config(**overrides) -> EncoderConfig:
    return replace(resolve("smoke").encoder, segment_length=H, **overrides)


def synthetic_problem(episodes=24, length=40, n_queries=200, seed=0):
    """Episodes with a latent quality q: states and actions shift with q, per-step reward is q.

    Labels come from a scripted skip teacher on segment returns (gap < 0.15 H: no_cop).
    """
    rng = np.random.default_rng(seed)
    quality = np.repeat(rng.uniform(0, 1, size=episodes), length)
    n = episodes * length
    observations = (0.5 * rng.normal(size=(n, OBS_DIM))).astype(np.float32)
    observations[:, 0] += 2 * quality
    observations[:, 1] -= 2 * quality
    actions = np.tanh(0.3 * rng.normal(size=(n, ACT_DIM)) + (2 * quality - 1)[:, None]).astype(np.float32)
    timeouts = np.zeros(n, bool)
    timeouts[length - 1 :: length] = True
    dataset = OfflineDataset(
        task="walker-walk",
        observations=observations,
        actions=actions,
        rewards=quality.astype(np.float32),
        terminals=np.zeros(n, bool),
        timeouts=timeouts,
    )
    segments = SegmentIndex.of(dataset, H)
    pairs = segments.sample(rng, 2 * n_queries).reshape(-1, 2)
    returns = segments.segment_sums(dataset.rewards, pairs.ravel()).reshape(-1, 2)
    clear_label = np.where(returns[:, 0] > returns[:, 1], 0, 1)
    labels = np.where(np.abs(returns[:, 0] - returns[:, 1]) < 0.15 * H, 2, clear_label)
    buffer = PreferenceBuffer()
    buffer.add(pairs, labels, 0)
    return dataset, segments, buffer


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """Tiny models: one intra-op thread is fastest, and on a busy 2-core machine torch's
    spinning OpenMP threads otherwise make each small op wait for a descheduled peer."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def problem():
    return synthetic_problem()


def random_segment(generator, n=1):
    states = torch.randn(n, H, OBS_DIM, generator=generator)
    actions = torch.rand(n, H, ACT_DIM, generator=generator) * 2 - 1
    timesteps = torch.arange(H).repeat(n, 1) + 7
    return states, actions, timesteps


# ------------------------------------------------------------------------------------------
# the model


@pytest.mark.parametrize("position", [0, H // 2, H - 1])
@pytest.mark.parametrize("field", ["state", "action"])
def test_embedding_depends_on_every_timestep(position, field):
    generator = torch.Generator().manual_seed(0)
    model = EncoderDecoder(OBS_DIM, ACT_DIM, small_config(), torch.Generator().manual_seed(1)).eval()
    states, actions, timesteps = random_segment(generator)
    with torch.no_grad():
        z = model.encode(states, actions, timesteps)
        changed_states, changed_actions = states.clone(), actions.clone()
        if field == "state":
            changed_states[0, position, 3] += 1.0
        else:
            changed_actions[0, position, 1] = -changed_actions[0, position, 1]
        z_changed = model.encode(changed_states, changed_actions, timesteps)
    assert (z - z_changed).abs().max().item() > 1e-4


def test_embedding_depends_on_true_timesteps():
    model = EncoderDecoder(OBS_DIM, ACT_DIM, small_config(), torch.Generator().manual_seed(1)).eval()
    states, actions, timesteps = random_segment(torch.Generator().manual_seed(0))
    with torch.no_grad():
        moved = model.encode(states, actions, timesteps + 100)
        assert (model.encode(states, actions, timesteps) - moved).abs().max().item() > 1e-4


def test_decoder_is_causal():
    model = EncoderDecoder(OBS_DIM, ACT_DIM, small_config(), torch.Generator().manual_seed(1)).eval()
    states, actions, timesteps = random_segment(torch.Generator().manual_seed(0))
    z = torch.randn(1, 16, generator=torch.Generator().manual_seed(2))
    k = H // 2
    changed = states.clone()
    changed[0, k] += 1.0
    with torch.no_grad():
        before, after = model.decode(z, states, timesteps), model.decode(z, changed, timesteps)
    assert torch.equal(before[0, :k], after[0, :k])  # a_t sees only z and s_0..s_t
    assert (before[0, k:] - after[0, k:]).abs().max().item() > 1e-5
    assert before.abs().max().item() < 1.0  # tanh output


def test_train_mode_dropout_follows_the_explicit_generator():
    model = EncoderDecoder(OBS_DIM, ACT_DIM, small_config(dropout=0.3), torch.Generator().manual_seed(1)).train()
    states, actions, timesteps = random_segment(torch.Generator().manual_seed(0), n=4)
    global_state = torch.random.get_rng_state()
    a = model.encode(states, actions, timesteps, torch.Generator().manual_seed(5))
    b = model.encode(states, actions, timesteps, torch.Generator().manual_seed(5))
    c = model.encode(states, actions, timesteps, torch.Generator().manual_seed(6))
    assert torch.equal(a, b)
    assert (a - c).abs().max().item() > 1e-5
    assert torch.equal(torch.random.get_rng_state(), global_state)


def test_dropout_multiplier_rate_and_values():
    p = 0.1
    multiplier = dropout_multiplier((200_000,), p, torch.Generator().manual_seed(0), "cpu", torch.float32)
    dropped = (multiplier == 0).float().mean().item()
    assert abs(dropped - p) < 0.005
    kept = multiplier[multiplier != 0]
    assert torch.allclose(kept, torch.full_like(kept, 1 / (1 - p)), rtol=1e-4)


def test_model_init_does_not_touch_global_rng():
    global_state = torch.random.get_rng_state()
    a = EncoderDecoder(OBS_DIM, ACT_DIM, small_config(), torch.Generator().manual_seed(3))
    b = EncoderDecoder(OBS_DIM, ACT_DIM, small_config(), torch.Generator().manual_seed(3))
    assert torch.equal(torch.random.get_rng_state(), global_state)
    for pa, pb in zip(a.parameters(), b.parameters()):
        assert torch.equal(pa, pb)


def test_same_parameters_as_the_conventional_implementation():
    """The conventional model (nn.MultiheadAttention), given our weights, computes the same function."""
    from clarify.embedding.reference import ConventionalEncoderDecoder, copy_weights

    config = small_config()
    ours = EncoderDecoder(OBS_DIM, ACT_DIM, config, torch.Generator().manual_seed(1)).eval()
    theirs = ConventionalEncoderDecoder(OBS_DIM, ACT_DIM, config)
    copy_weights(ours, theirs)
    theirs.eval()
    assert sum(p.numel() for p in ours.parameters()) == sum(p.numel() for p in theirs.parameters())
    states, actions, timesteps = random_segment(torch.Generator().manual_seed(0), n=3)
    with torch.no_grad():
        z = ours.encode(states, actions, timesteps)
        assert torch.allclose(z, theirs.encode(states, actions, timesteps), atol=1e-5)
        assert torch.allclose(ours.decode(z, states, timesteps), theirs.decode(z, states, timesteps), atol=1e-5)


# ------------------------------------------------------------------------------------------
# the trainer


def test_embed_is_independent_of_batch_composition(problem):
    dataset, segments, _ = problem
    trainer = EncoderTrainer(dataset.view(), segments, small_config(), seed=0)
    starts = segments.starts[[5, 40, 77, 300, 301]]
    together = trainer.embed(starts)
    assert together.shape == (5, 16) and together.dtype == np.float32
    one_by_one = trainer.embed(starts, batch=1)
    shuffled = trainer.embed(np.concatenate([segments.starts[[700, 3]], starts[::-1]]))[2:][::-1]
    np.testing.assert_allclose(together, one_by_one, atol=1e-5)
    np.testing.assert_allclose(together, shuffled, atol=1e-5)
    np.testing.assert_array_equal(trainer.embed(starts), together)  # eval mode: deterministic
    assert trainer.embed(np.zeros(0, np.int64)).shape == (0, 16)


def test_embed_uses_the_training_normalisation(problem):
    dataset, segments, _ = problem
    trainer = EncoderTrainer(dataset.view(), segments, small_config(), seed=0)
    view = dataset.view()
    normalised = trainer.normalize_states(view.observations)
    np.testing.assert_allclose(normalised.mean(axis=0), 0.0, atol=1e-4)
    start = segments.starts[10]
    model = trainer.model.eval()
    with torch.no_grad():
        z = model.encode(
            torch.as_tensor(normalised[start : start + H])[None],
            torch.as_tensor(view.actions[start : start + H])[None],
            torch.as_tensor(view.timesteps[start : start + H])[None],
        )
    np.testing.assert_allclose(trainer.embed(np.array([start]))[0], z[0].numpy(), atol=1e-6)


def test_training_reduces_the_total_loss(problem):
    dataset, segments, buffer = problem
    trainer = EncoderTrainer(dataset.view(), segments, small_config(lr=1e-3), seed=0)
    global_state = torch.random.get_rng_state()
    first = trainer.train(buffer, 10)
    trainer.train(buffer, 100)
    last = trainer.train(buffer, 10)
    assert torch.equal(torch.random.get_rng_state(), global_state)
    assert set(first) >= {"loss", "recon", "amb", "quad", "norm"}
    assert last["loss"] < first["loss"] - 0.05
    assert last["recon"] < first["recon"]
    assert trainer.steps_done == 120


def test_preference_losses_separate_clear_from_ambiguous_pairs(problem):
    """On held-out queries, clear pairs end up farther apart than ambiguous ones, and much more so
    than with reconstruction alone (which already separates them a little on this problem)."""
    dataset, segments, buffer = problem
    _, _, held_out = synthetic_problem(seed=0, n_queries=600)
    queries, labels = held_out.queries[200:], held_out.label[200:]  # the first 200 are the training ones

    def separation(**switches) -> float:
        trainer = EncoderTrainer(dataset.view(), segments, small_config(lr=1e-3, **switches), seed=0)
        trainer.train(buffer, 120)
        distance = np.linalg.norm(trainer.embed(queries[:, 0]) - trainer.embed(queries[:, 1]), axis=1)
        return distance[labels != 2].mean() / distance[labels == 2].mean()

    clarify = separation()
    recon_only = separation(use_amb_loss=False, use_quad_loss=False)
    assert clarify > 1.5 * recon_only, (clarify, recon_only)


def test_training_with_an_empty_buffer_trains_reconstruction_only(problem):
    dataset, segments, _ = problem
    trainer = EncoderTrainer(dataset.view(), segments, small_config(), seed=0)
    losses = trainer.train(PreferenceBuffer(), 3)
    assert losses["amb"] == 0.0 and losses["quad"] == 0.0 and np.isfinite(losses["loss"])


def test_same_seed_same_result_and_checkpoint_resume(problem):
    dataset, segments, buffer = problem
    config = small_config()
    a = EncoderTrainer(dataset.view(), segments, config, seed=3)
    b = EncoderTrainer(dataset.view(), segments, config, seed=3)
    assert a.train(buffer, 4) == b.train(buffer, 4)
    # resume from a serialised checkpoint into a trainer built with another seed
    file = io.BytesIO()
    torch.save(a.state_dict(), file)
    file.seek(0)
    c = EncoderTrainer(dataset.view(), segments, config, seed=99)
    c.load_state_dict(torch.load(file, weights_only=True))
    assert a.train(buffer, 3) == c.train(buffer, 3)
    starts = segments.starts[:7]
    np.testing.assert_array_equal(a.embed(starts), c.embed(starts))


def test_ablation_switches_remove_the_losses(problem):
    dataset, segments, buffer = problem
    full = EncoderTrainer(dataset.view(), segments, small_config(), seed=0)
    ablated = EncoderTrainer(dataset.view(), segments, small_config(use_amb_loss=False, use_quad_loss=False), seed=0)
    f, g = full.train(buffer, 1), ablated.train(buffer, 1)
    assert f["recon"] == pytest.approx(g["recon"]) and f["amb"] == pytest.approx(g["amb"])
    assert g["loss"] == pytest.approx(g["recon"] + 0.1 * g["norm"], rel=1e-5)
    assert f["loss"] == pytest.approx(f["recon"] + 0.1 * f["amb"] + f["quad"] + 0.1 * f["norm"], rel=1e-5)


def test_user_errors(problem):
    dataset, segments, buffer = problem
    with pytest.raises(ClarifyError, match="segment_length"):
        EncoderTrainer(dataset.view(), segments, resolve("smoke").encoder, seed=0)
    with pytest.raises(ClarifyError, match="max_timestep"):
        EncoderTrainer(dataset.view(), segments, small_config(max_timestep=20), seed=0)
    with pytest.raises(ClarifyError, match="profile"):
        resolve("huge")
    with pytest.raises(ClarifyError, match="divisible"):
        small_config(hidden_dim=30, n_heads=4)
    trainer = EncoderTrainer(dataset.view(), segments, small_config(), seed=0)
    with pytest.raises(ClarifyError, match="outside"):
        trainer.embed(np.array([len(dataset) - 2]))
    bad = PreferenceBuffer()
    bad.add(np.array([[segments.starts[0], len(dataset) - 1]]), np.array([0]), 0)
    with pytest.raises(ClarifyError, match="valid segment starts"):
        trainer.train(bad, 1)
    other = EncoderTrainer(dataset.view(), segments, small_config(lambda_amb=0.5), seed=0)
    with pytest.raises(ClarifyError, match="EncoderConfig"):
        other.load_state_dict(trainer.state_dict())


def test_config_profiles_are_overrides():
    paper = EncoderConfig()
    assert (paper.embedding_dim, paper.n_layers, paper.n_heads, paper.segment_length) == (16, 4, 4, 50)
    assert (paper.lambda_amb, paper.lambda_quad, paper.lambda_norm, paper.grad_clip) == (0.1, 1.0, 0.1, 0.25)
    assert resolve("paper").encoder == paper
    fast = resolve("fast").encoder
    assert fast.lambda_quad == paper.lambda_quad and fast.hidden_dim < paper.hidden_dim
    restored = replace(
        fast, hidden_dim=128, n_layers=4, n_heads=4, batch_size=256, recon_batch_size=256,
        n_init_steps=20000, n_emb_steps=2000, bf16="off",
    )
    assert restored == paper


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu(problem):
    dataset, segments, buffer = problem
    cpu = EncoderTrainer(dataset.view(), segments, small_config(), device="cpu", seed=0)
    gpu = EncoderTrainer(dataset.view(), segments, small_config(), device="cuda", seed=0)
    starts = segments.starts[:50]
    np.testing.assert_allclose(cpu.embed(starts), gpu.embed(starts), atol=1e-4)  # same init on any device
    losses = gpu.train(buffer, 5)
    assert np.isfinite(losses["loss"])
    assert gpu.embed(starts).shape == (50, 16)
    state = gpu.state_dict()
    resumed = EncoderTrainer(dataset.view(), segments, small_config(), device="cuda", seed=1)
    resumed.load_state_dict(state)
    assert gpu.train(buffer, 2) == resumed.train(buffer, 2)


def test_bf16_autocast_trains_and_embeds_in_fp32(problem):
    dataset, segments, buffer = problem
    trainer = EncoderTrainer(dataset.view(), segments, small_config(bf16="on"), seed=0)
    assert trainer.use_bf16
    losses = trainer.train(buffer, 3)
    assert all(np.isfinite(losses[name]) for name in ("loss", "recon", "amb", "quad", "norm"))
    starts = segments.starts[[1, 50, 99]]
    z = trainer.embed(starts)
    assert z.dtype == np.float32
    np.testing.assert_allclose(z, trainer.embed(starts, batch=1), atol=1e-5)


# ------------------------------------------------------------------------------------------
# issue 9 / 13: the norm constraint, L_quad's pairs, the equal label, the switches


def test_default_norm_constraint_keeps_mean_norm_near_one(problem):
    """Section 4.3: ||z|| close to 1. The run's default form must hold it on a smoke-sized run
    (the squared penalty at lambda_norm = 0.1 lets ||z|| drift to 3-10 here)."""
    dataset, segments, buffer = problem
    trainer = EncoderTrainer(dataset.view(), segments, small_config(lr=1e-3), seed=0)
    trainer.train(buffer, 60)
    last = trainer.train(buffer, 10)
    norms = np.linalg.norm(trainer.embed(segments.starts[:200]), axis=1)
    assert 0.5 <= last["z_norm"] <= 2.0 and 0.5 <= norms.mean() <= 2.0, (last["z_norm"], norms.mean())


@pytest.mark.parametrize("form", ["squared", "max", "sphere"])
def test_norm_forms(problem, form):
    dataset, segments, buffer = problem
    trainer = EncoderTrainer(dataset.view(), segments, small_config(lr=1e-3, norm_form=form), seed=0)
    losses = trainer.train(buffer, 3)
    norms = np.linalg.norm(trainer.embed(segments.starts[:50]), axis=1)
    if form == "sphere":
        np.testing.assert_allclose(norms, 1.0, atol=1e-5)
        assert losses["norm"] == 0.0
    else:
        assert np.ptp(norms) > 1e-3 and losses["norm"] > 0
    with pytest.raises(ClarifyError, match="norm_form"):
        small_config(norm_form="cube")


def _one_query_buffer(segments, label):
    buffer = PreferenceBuffer()
    buffer.add(np.array([[segments.starts[0], segments.starts[5]]]), np.array([label]), 0)
    return buffer


def test_quadrilateral_loss_never_pairs_a_query_with_itself(problem):
    """A batch drawn with replacement from ONE clear query holds it many times; every (i, j) pair of
    those copies is the query with itself, so L_quad must have no term at all (issue 9.6)."""
    dataset, segments, _ = problem
    trainer = EncoderTrainer(dataset.view(), segments, small_config(), seed=0)
    assert trainer.train(_one_query_buffer(segments, 1), 2)["quad"] == 0.0
    # The same query stored twice, once in the other order, is still the same query.
    twice = PreferenceBuffer()
    twice.add(np.array([[segments.starts[0], segments.starts[5]], [segments.starts[5], segments.starts[0]]]),
              np.array([1, 0]), 0)
    assert trainer.train(twice, 2)["quad"] == 0.0
    # Two different clear queries do form quadrilaterals.
    two = PreferenceBuffer()
    two.add(np.array([[segments.starts[0], segments.starts[5]], [segments.starts[9], segments.starts[14]]]),
            np.array([1, 0]), 0)
    assert trainer.train(two, 2)["quad"] != 0.0


def test_equal_answers_are_pulled_together_like_no_cop(problem):
    """L_amb: "clearly distinguished" is p in {0, 1}; an equal answer (label 3) says the two perform
    alike, so it sits on the ambiguous side, exactly like no_cop, and forms no quadrilateral."""
    from clarify.feedback.labels import Label

    dataset, segments, _ = problem
    config = small_config(dropout=0.0)

    def losses(label):
        return EncoderTrainer(dataset.view(), segments, config, seed=0).train(_one_query_buffer(segments, label), 1)

    equal, no_cop, clear = losses(Label.EQUAL), losses(Label.NO_COP), losses(Label.SECOND)
    assert equal["amb"] == pytest.approx(no_cop["amb"]) and equal["amb"] > 0
    assert clear["amb"] == pytest.approx(-equal["amb"])
    assert equal["quad"] == 0.0


def test_state_tokens_ignore_the_actions():
    generator = torch.Generator().manual_seed(0)
    states, actions, timesteps = random_segment(generator, 3)
    for tokens, should_change in (("states", False), ("state_action", True)):
        model = EncoderDecoder(OBS_DIM, ACT_DIM, small_config(tokens=tokens), torch.Generator().manual_seed(1)).eval()
        with torch.no_grad():
            z = model.encode(states, actions, timesteps)
            z_other = model.encode(states, -actions, timesteps)
        assert (not torch.allclose(z, z_other)) == should_change, tokens


def test_lr_warmup_is_linear_in_the_trainers_steps(problem):
    dataset, segments, buffer = problem
    trainer = EncoderTrainer(dataset.view(), segments, small_config(lr=1e-3, lr_warmup_steps=10), seed=0)
    trainer.train(buffer, 1)
    assert trainer.optimizer.param_groups[0]["lr"] == pytest.approx(1e-4)
    trainer.train(buffer, 4)
    assert trainer.optimizer.param_groups[0]["lr"] == pytest.approx(5e-4)
    trainer.train(buffer, 10)
    assert trainer.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)
    plain = EncoderTrainer(dataset.view(), segments, small_config(lr=1e-3), seed=0)
    plain.train(buffer, 1)
    assert plain.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)
