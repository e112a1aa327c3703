"""OPPO: the losses on hand-made embeddings, conditioning on z, the evaluation context, exact resume."""

import io

import numpy as np
import pytest
import torch

from clarify.data.segments import SegmentIndex
from clarify.errors import ClarifyError
from clarify.feedback.labels import Label
from clarify.policy.base import LabelledPairs
from clarify.policy.oppo import OPPOConfig, OPPOLearner, OPPOPolicy, norm_loss, triplet_loss
from conftest import synthetic_dataset

TINY = {
    "embedding_dim": 4,
    "hidden_dim": 16,
    "n_layers": 1,
    "n_heads": 2,
    "context_length": 6,
    "batch_size": 8,
    "recon_batch_size": 8,
    "num_updates": 6,
    "eval_every": 2,
    "warmup_steps": 3,
}


def _learner(seed=0, segment_length=6, **config):
    data = synthetic_dataset(episodes=3, length=40, obs_dim=5, act_dim=2)
    view = data.view()
    segments = SegmentIndex.of(view, segment_length)
    return data, segments, OPPOLearner(view, segments, OPPOConfig(**{**TINY, **config}), seed=seed)


def _labels(segments, n=30, seed=0):
    rng = np.random.default_rng(seed)
    queries = segments.starts[rng.integers(len(segments), size=(n, 2))]
    labels = rng.integers(0, 4, size=n).astype(np.int8)
    return queries, labels


def test_triplet_loss_on_hand_made_embeddings():
    z_star = torch.tensor([0.0, 0.0])
    z_plus = torch.tensor([[3.0, 4.0], [1.0, 0.0]])  # distances 5 and 1 from z*
    z_minus = torch.tensor([[0.0, 1.0], [0.0, 3.0]])  # distances 1 and 3
    # max(0, 5 - 1 + 1) = 5 and max(0, 1 - 3 + 1) = 0
    assert triplet_loss(z_star, z_plus, z_minus, margin=1.0).item() == pytest.approx(2.5)
    assert triplet_loss(z_star, z_plus, z_minus, margin=2.5).item() == pytest.approx((6.5 + 0.5) / 2)
    assert triplet_loss(z_star, z_plus[:0], z_minus[:0], margin=1.0).item() == 0.0
    # The same as PyTorch's triplet margin loss (up to its 1e-6 distance epsilon), per-row anchors too.
    anchors = z_star.expand(2, 2)
    reference = torch.nn.functional.triplet_margin_loss(anchors, z_plus, z_minus, margin=1.0)
    assert triplet_loss(anchors, z_plus, z_minus, 1.0).item() == pytest.approx(reference.item(), abs=1e-5)
    assert norm_loss(torch.tensor([[3.0, 4.0], [0.0, 0.5]])).item() == pytest.approx((16 + 0.25) / 2)


def test_triplets_are_the_clear_answers_oriented_preferred_first():
    _, segments, learner = _learner()
    s = segments.starts
    queries = np.array([[s[0], s[1]], [s[2], s[3]], [s[4], s[5]], [s[6], s[7]]])
    labels = np.array([Label.FIRST, Label.SECOND, Label.NO_COP, Label.EQUAL], np.int8)
    preferred, other = learner._triplets(queries, labels)
    assert preferred.tolist() == [s[0], s[3]] and other.tolist() == [s[1], s[2]]
    with pytest.raises(ClarifyError, match="segment start"):
        learner._triplets(np.array([[s[-1] + 1, s[0]]]), np.array([Label.FIRST], np.int8))
    with pytest.raises(ClarifyError, match="unknown label"):
        learner._triplets(queries, np.array([0, 1, 2, 7], np.int8))


def test_policy_conditions_on_z():
    _, segments, learner = _learner()
    learner.policy.eval()
    states, actions, timesteps = learner._gather(torch.as_tensor(segments.starts[:3]), 6)
    with torch.no_grad():
        a = learner.policy(torch.zeros(4), states, actions, timesteps)
        b = learner.policy(torch.ones(4), states, actions, timesteps)
    assert (a - b).abs().min() > 0  # every step of every segment depends on z
    observations = np.asarray(learner._states[:2].numpy() * learner.state_std + learner.state_mean)

    def play(z):
        policy = OPPOPolicy(learner.policy, z, learner.state_mean, learner.state_std, 6, 1000)
        return policy.act(observations, np.arange(2), np.ones(2, bool))

    assert not np.allclose(play(torch.zeros(4)), play(torch.full((4,), 2.0)))


def test_evaluation_context_matches_training_and_restarts_at_an_episode_start():
    data, _, learner = _learner()
    learner.policy.eval()
    horizon, k = 40, 6
    policy = OPPOPolicy(learner.policy, learner.z_star.detach(), learner.state_mean, learner.state_std, k, 1000)
    # Two envs replay episodes 0 and 1 of the dataset in lockstep, taking the dataset's actions as context.
    episodes = [data.observations[:horizon], data.observations[horizon : 2 * horizon]]
    envs = np.arange(2)
    played = []
    for t in range(horizon):
        played.append(policy.act(np.stack([episodes[0][t], episodes[1][t]]), envs, np.full(2, t == 0)))
        policy._actions[:, min(t, k - 1)] = torch.as_tensor(np.stack([data.actions[t], data.actions[horizon + t]]))
    for t in [0, 3, 5, 6, 20, 39]:
        for row in range(2):
            lo = row * horizon + max(0, t - k + 1)
            states, actions, timesteps = learner._gather(torch.tensor([lo]), min(t + 1, k))
            with torch.no_grad():
                expected = learner.policy(learner.z_star.detach(), states, actions, timesteps)[0, -1]
            np.testing.assert_allclose(played[t][row], expected.numpy(), atol=1e-5)
    # An episode start forgets the context: the first action repeats exactly.
    again = policy.act(np.stack([episodes[0][0], episodes[1][0]]), envs, np.ones(2, bool))
    np.testing.assert_allclose(again, played[0], atol=1e-6)
    # Without the start flag the env goes on with its context (step 40 of the episode).
    assert not np.allclose(policy.act(episodes[0][:1], envs[:1], np.zeros(1, bool)), played[0][:1], atol=1e-3)


def test_env_ids_and_episode_starts_keep_each_env_its_own_context():
    _, _, learner = _learner()
    make = lambda: OPPOPolicy(  # noqa: E731
        learner.policy, learner.z_star.detach(), learner.state_mean, learner.state_std, 6, 1000
    )
    rng = np.random.default_rng(4)
    episode_a, episode_b, episode_c = (rng.normal(size=(9, 5)).astype(np.float32) for _ in range(3))
    # Env 0 plays episode a; env 1 plays b for 4 steps, then starts c; later env 0 is no longer stepped.
    shared = make()
    out_a, out_c = [], []
    for t in range(4):
        actions = shared.act(np.stack([episode_a[t], episode_b[t]]), np.array([0, 1]), np.full(2, t == 0))
        out_a.append(actions[0])
    for t in range(7):
        batch = [episode_c[t]] + ([episode_a[4 + t]] if t < 5 else [])
        ids = [1] + ([0] if t < 5 else [])
        actions = shared.act(
            np.stack(batch), env_ids=np.array(ids), episode_start=np.array([t == 0] + [False] * (len(ids) - 1))
        )
        out_c.append(actions[0])
        if t < 5:
            out_a.append(actions[1])

    def alone(episode):
        policy = make()
        return np.concatenate([policy.act(o[None], np.zeros(1), np.array([t == 0])) for t, o in enumerate(episode)])

    np.testing.assert_allclose(np.stack(out_a), alone(episode_a), atol=1e-6)
    np.testing.assert_allclose(np.stack(out_c), alone(episode_c[:7]), atol=1e-6)
    with pytest.raises(ClarifyError, match="env 2 acts before its episode started"):
        shared.act(episode_a[:1], np.array([2]), np.zeros(1, bool))
    with pytest.raises(ClarifyError, match="env_ids must be distinct"):
        shared.act(episode_a[:2], np.array([1, 1]), np.zeros(2, bool))


class _CountingEnv:
    """An env whose observation says which episode it plays and at which step: ``[episode, t, 0, 0, 0]``.

    Episode ``j`` (found from its reset seed) succeeds at step ``succeed_at[j]`` (never if 0) and is
    truncated after ``horizon`` steps; actions do not matter. ``finished`` once success or truncation
    is reported, until the next reset.
    """

    def __init__(self, seeds, succeed_at, horizon):
        self.seeds, self.succeed_at, self.horizon = list(seeds), succeed_at, horizon
        self.episode, self.t, self.finished = -1, 0, True

    def _obs(self):
        return np.array([self.episode, self.t, 0, 0, 0], np.float32)

    def reset(self, seed):
        self.episode, self.t, self.finished = self.seeds.index(seed), 0, False
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        success = self.t == self.succeed_at[self.episode]
        truncated = self.t >= self.horizon
        self.finished = success or truncated
        return self._obs(), 0.0, False, truncated, {"success": success}

    def close(self):
        pass


def test_evaluator_gives_each_env_the_context_of_its_own_episode(monkeypatch):
    """Through ``PolicyEvaluator``: episodes stopped at an early success start the env's next episode,
    envs with no episode left drop out (the batch shrinks), and every row's context is exactly the
    states and timesteps of its own episode's last K steps."""
    import dataclasses

    import clarify.policy.evaluate as evaluate_module
    from clarify.tasks import get_task

    horizon, k, episodes, seed = 14, 6, 7, 3
    succeed_at = [3, 0, 9, 1, 0, 5, 2]  # episode j succeeds at this step (0: never, runs `horizon` steps)
    seeds = evaluate_module.episode_seeds(seed, episodes)
    envs = []

    def make_env(spec, env_seed, goals):
        envs.append(_CountingEnv(seeds, succeed_at, horizon))
        return envs[-1]

    monkeypatch.setattr(evaluate_module, "make_env", make_env)
    spec = dataclasses.replace(get_task("dial-turn"), obs_dim=5, act_dim=2, horizon=horizon)
    _, _, learner = _learner()
    policy = learner.current_policy()
    mean, std = np.asarray(policy.state_mean), np.asarray(policy.state_std)
    seen = []  # per policy call: [(episode, t)] of each row, and the context the network was given

    def record(module, args):
        _, states, _, timesteps = args
        playing = [(env.episode, env.t) for env in envs if not env.finished]
        seen.append((playing, states.clone().numpy(), timesteps.clone().numpy()))

    learner.policy.register_forward_pre_hook(record)
    with evaluate_module.PolicyEvaluator(spec, episodes, seed=seed, num_envs=3, stop_on_success=True) as evaluator:
        result = evaluator.run(policy)
    assert result["lengths"] == [s or horizon for s in succeed_at]
    assert len({len(playing) for playing, _, _ in seen}) == 3  # the batch shrank from 3 envs to 1
    assert sum(len(playing) for playing, _, _ in seen) == sum(result["lengths"])
    for playing, states, timesteps in seen:
        assert len(states) == len(playing)
        for row, (episode, t) in enumerate(playing):
            steps = np.arange(max(0, t - k + 1), t + 1)  # the episode's last min(t + 1, K) steps
            expected = np.zeros((k, 5), np.float32)  # positions after the last step hold zeros
            episode_obs = np.zeros((len(steps), 5), np.float32)
            episode_obs[:, 0], episode_obs[:, 1] = episode, steps
            expected[: len(steps)] = (episode_obs - mean) / std
            np.testing.assert_allclose(states[row], expected, atol=1e-4, err_msg=f"episode {episode}, step {t}")
            assert timesteps[row].tolist() == steps.tolist() + [0] * (k - len(steps)), (episode, t)


def _fake_evaluate(scores):
    probe = np.random.default_rng(5).normal(size=(3, 5)).astype(np.float32)

    def evaluate(policy):
        score = float(np.asarray(policy.act(probe, np.arange(3), np.ones(3, bool))).sum())
        scores.append(score)
        return score

    return evaluate


def test_resume_equals_uninterrupted_and_checkpoints_load_weights_only():
    _, segments, learner = _learner(seed=3)
    queries, labels = _labels(segments)
    checkpoints, evals = [], []
    result = learner.learn(
        LabelledPairs(queries, labels),
        _fake_evaluate([]),
        lambda s, v, losses: evals.append((s, losses)),
        on_checkpoint=checkpoints.append,
    )
    assert [step for step, _ in result.curve] == [2, 4, 6] and len(checkpoints) == 3
    assert set(evals[0][1]) == {"loss", "recon", "pref", "norm", "z_star_pref"}
    assert evals[0][1]["pref"] > 0

    buffer = io.BytesIO()
    torch.save(checkpoints[0], buffer)
    buffer.seek(0)
    state = torch.load(buffer, weights_only=True)
    _, _, resumed = _learner(seed=77)
    resumed_result = resumed.learn(LabelledPairs(queries, labels), _fake_evaluate([]), lambda *a: None, resume=state)
    assert resumed_result.curve == result.curve
    for key, value in learner.state_dict()["policy"].items():
        assert torch.equal(value, resumed.state_dict()["policy"][key]), key
    assert torch.equal(learner.z_star, resumed.z_star)
    # The returned policy is a snapshot that plays the same actions as the learner's final policy.
    probe = np.random.default_rng(1).normal(size=(2, 5)).astype(np.float32)
    envs, starts = np.arange(2), np.ones(2, bool)
    np.testing.assert_array_equal(
        result.policy.act(probe, envs, starts), resumed_result.policy.act(probe, envs, starts)
    )
    buffer = io.BytesIO()
    torch.save(result.policy.state_dict(), buffer)
    buffer.seek(0)
    assert set(torch.load(buffer, weights_only=True)) == {"policy", "z_star", "state_mean", "state_std"}


def test_z_star_moves_towards_the_preferred_embeddings():
    _, segments, learner = _learner(seed=1, num_updates=40, eval_every=40, z_star_lr=5e-2, dropout=0.0)
    queries, labels = _labels(segments, n=40, seed=2)
    preferred, other = learner._triplets(queries, labels)

    def margin_violation():
        learner.encoder.eval()
        with torch.no_grad():
            z_plus = learner.encoder(*learner._gather(preferred, 6))
            z_minus = learner.encoder(*learner._gather(other, 6))
        return triplet_loss(learner.z_star.detach(), z_plus, z_minus, 1.0).item()

    before = margin_violation()
    learner.learn(LabelledPairs(queries, labels), _fake_evaluate([]), lambda *a: None)
    assert margin_violation() < before


def test_config_validation_and_a_mismatched_checkpoint():
    with pytest.raises(ClarifyError, match="divisible"):
        OPPOConfig(hidden_dim=30, n_heads=4)
    with pytest.raises(ClarifyError, match="alpha"):
        OPPOConfig(alpha=-1.0)
    _, _, learner = _learner()
    _, _, other = _learner(alpha=0.25)
    with pytest.raises(ClarifyError, match="different OPPOConfig"):
        other.load_state_dict(learner.state_dict())
    with pytest.raises(ClarifyError, match="context_length"):
        _learner(segment_length=8)


# ----------------------------------------------------------------------------------------------
# The encoder's switches (issue 21.4): OPPO's BERT pools by a sum and uses post-LN blocks


def _segment_batch(n=3, length=6, obs_dim=5, act_dim=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, length, obs_dim, generator=g), torch.randn(n, length, act_dim, generator=g),
            torch.randint(0, 40, (n, length), generator=g))


def test_sum_pooling_is_2k_times_the_mean_before_the_projection_to_z():
    _, _, mean_learner = _learner(seed=4)
    _, _, sum_learner = _learner(seed=4, pooling="sum")
    mean_encoder, sum_encoder = mean_learner.encoder.eval(), sum_learner.encoder.eval()
    batch = _segment_batch(length=TINY["context_length"])
    for name, value in mean_encoder.state_dict().items():  # the same weights: only the pooling differs
        assert torch.equal(value, sum_encoder.state_dict()[name]), name
    with torch.no_grad():
        mean, total = mean_encoder.pooled(*batch), sum_encoder.pooled(*batch)
        z = sum_encoder(*batch)
    tokens = 2 * TINY["context_length"]
    torch.testing.assert_close(total, tokens * mean, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(total, mean)
    torch.testing.assert_close(z, sum_encoder.to_z(tokens * mean), rtol=1e-5, atol=1e-5)


def _hand_attention(block, x):
    n, t, width = x.shape
    heads, head_dim = block.n_heads, width // block.n_heads
    q, k, v = (y.reshape(n, t, heads, head_dim).transpose(1, 2) for y in block.qkv(x).split(width, dim=-1))
    probs = torch.softmax(q @ k.transpose(-1, -2) / head_dim**0.5, dim=-1)
    return block.attn_out((probs @ v).transpose(1, 2).reshape(n, t, width))


def _layer_norm(ln, x):
    return torch.nn.functional.layer_norm(x, ln.normalized_shape, ln.weight, ln.bias, ln.eps)


@pytest.mark.parametrize("norm", ["post", "pre"])
def test_a_block_computes_its_layer_norm_form_written_by_hand(norm):
    from clarify.nets.transformer import TransformerBlock

    torch.manual_seed(0)
    block = TransformerBlock(16, 2, 32, 0.1, "relu", causal=False, norm=norm).eval()
    with torch.no_grad():
        for ln in (block.ln_attn, block.ln_ffn):  # LayerNorms that are not the identity at init
            ln.weight.uniform_(0.5, 1.5)
            ln.bias.uniform_(-0.5, 0.5)
        x = torch.randn(3, 7, 16) * 3 + 1
        ffn = lambda h: block.ffn_out(torch.relu(block.ffn_in(h)))  # noqa: E731
        if norm == "post":  # LN(x + Attn(x)), then LN(h + FFN(h))
            h = _layer_norm(block.ln_attn, x + _hand_attention(block, x))
            expected = _layer_norm(block.ln_ffn, h + ffn(h))
        else:  # x + Attn(LN(x)), then h + FFN(LN(h))
            h = x + _hand_attention(block, _layer_norm(block.ln_attn, x))
            expected = h + ffn(_layer_norm(block.ln_ffn, h))
        torch.testing.assert_close(block(x), expected, rtol=1e-5, atol=1e-5)


def test_the_post_ln_encoder_has_post_ln_blocks_and_no_final_layer_norm():
    _, _, learner = _learner(encoder_norm="post")
    encoder = learner.encoder
    assert [block.norm for block in encoder.blocks] == ["post"] * TINY["n_layers"]
    assert isinstance(encoder.ln_final, torch.nn.Identity)
    assert [block.norm for block in learner.policy.blocks] == ["pre"] * TINY["n_layers"]  # the policy stays GPT's
    _, _, default = _learner()
    assert [block.norm for block in default.encoder.blocks] == ["pre"] * TINY["n_layers"]
    assert isinstance(default.encoder.ln_final, torch.nn.LayerNorm)
    # The authors' encoder (both switches) trains: every loss of every evaluation is finite.
    _, segments, authors = _learner(pooling="sum", encoder_norm="post")
    evals = []
    authors.learn(LabelledPairs(*_labels(segments)), _fake_evaluate([]), lambda s, v, losses: evals.append(losses))
    assert len(evals) == 3 and all(np.isfinite(list(losses.values())).all() for losses in evals)


def test_the_switches_default_to_today_and_are_validated():
    from clarify.configs import as_dict, resolve

    for profile in ("paper", "smoke"):
        oppo = as_dict(resolve(profile, {"method": "oppo"}))["oppo"]  # config.json's "oppo" section
        assert (oppo["pooling"], oppo["encoder_norm"]) == ("mean", "pre"), profile
    with pytest.raises(ClarifyError) as error:
        OPPOConfig(pooling="max")
    assert str(error.value) == "oppo.pooling must be 'mean' or 'sum', got 'max'"
    with pytest.raises(ClarifyError) as error:
        OPPOConfig(encoder_norm="sandwich")
    assert str(error.value) == "oppo.encoder_norm must be 'pre' or 'post', got 'sandwich'"


def test_the_switches_reach_train_and_sweep(tmp_path, capsys):
    from clarify.cli import main, parse

    _, args = parse(["train", "--task", "dial-turn", "--method", "oppo", "--dataset", "d.h5", "--out", "r",
                     "--oppo.pooling", "sum", "--oppo.encoder_norm", "post"])
    assert (args.config.oppo.pooling, args.config.oppo.encoder_norm) == ("sum", "post")
    out = tmp_path / "sweep"
    argv = ["sweep", "--tasks", "dial-turn", "--methods", "oppo", "--seeds", "0", "--skip-rates", "0.5",
            "--profile", "smoke", "--set", "oppo.pooling=sum,mean", "--set", "oppo.encoder_norm=post,pre",
            "--out", str(out), "--dry-run"]
    assert main(argv) == 0
    cells = [line for line in capsys.readouterr().out.splitlines() if line.startswith("dial-turn/")]
    assert sorted(cells) == sorted(f"dial-turn/oppo/eps0.5_encoder_norm={n}_pooling={p}/seed0"
                                   for p in ("sum", "mean") for n in ("post", "pre"))
