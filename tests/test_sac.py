"""SAC replay-buffer generator: valid datasets, warm-up, kill-and-resume, slicing, determinism, the batched maths."""

import dataclasses

import numpy as np
import pytest
import torch

from clarify.data import sac
from clarify.data.io import load_dataset, save_dataset
from clarify.errors import ClarifyError
from clarify.runs import file_digest
from clarify.tasks import get_task

TINY = dict(hidden_dim=32, batch_size=32, warmup_steps=50, checkpoint_every=100)


def tiny(task, **overrides):
    return sac.small_settings(task, **{**TINY, **overrides})


@pytest.fixture
def short_metaworld(monkeypatch):
    """dial-turn with 100-step episodes, so a test sees several episode ends (and checkpoints) in seconds."""
    spec = dataclasses.replace(get_task("dial-turn"), horizon=100)
    monkeypatch.setattr(sac, "get_task", lambda name: spec)
    return spec


def test_dmc_dataset_is_valid_and_keeps_the_true_next_state(tmp_path):
    ds = sac.generate_sac("cheetah-run", steps=120, seed=0, progress=False, settings=tiny("cheetah-run"))
    save_dataset(ds, tmp_path / "d.h5")
    back = load_dataset(tmp_path / "d.h5")
    assert len(back) == 3 * 120 and back.source == "sac" and back.seed == 0
    assert back.quality == pytest.approx(120 / 100_000)
    assert back.next_observations_recorded and back.success is None and back.variation is None
    # each run is one episode cut at 120 steps: s' of step t is s of step t + 1 inside it
    assert back.n_episodes == 3 and back.timeouts.sum() == 3 and not back.terminals.any()
    inside = ~back.timeouts[:-1]
    np.testing.assert_array_equal(back.next_observations[:-1][inside], back.observations[1:][inside])
    assert back.qpos.shape == (360, get_task("cheetah-run").nq)
    assert np.abs(back.actions).max() <= 1.0


def test_metaworld_dataset_has_success_variation_and_physics(tmp_path, short_metaworld):
    ds = sac.generate_sac("dial-turn", steps=250, seed=3, progress=False, settings=tiny("dial-turn"))
    save_dataset(ds, tmp_path / "d.h5")
    back = load_dataset(tmp_path / "d.h5")
    assert back.success is not None and back.variation is not None
    # 100-step episodes, the last one of each run cut at 250: lengths 100, 100, 50 per run
    np.testing.assert_array_equal(back.episode_lengths, [100, 100, 50] * 3)
    for start, length in zip(back.episode_starts, back.episode_lengths):
        assert len(set(back.variation[start : start + length])) == 1  # one variation per episode
    np.testing.assert_array_equal(back.rewards, ds.rewards)


def test_warmup_actions_are_uniform_then_the_policy_acts():
    settings = tiny("cheetah-run", warmup_steps=400)
    ds = sac.generate_sac("cheetah-run", steps=500, seed=1, progress=False, settings=settings)
    actions = ds.actions.reshape(3, 500, -1)
    warm, after = actions[:, :400].ravel(), actions[:, 400:].ravel()

    def chi2_against_uniform(values):
        counts, _ = np.histogram(values, bins=10, range=(-1, 1))
        expected = len(values) / 10
        return float(((counts - expected) ** 2 / expected).sum())

    assert chi2_against_uniform(warm) < 30  # 9 degrees of freedom: p ~ 5e-4
    assert abs(warm.mean()) < 0.03 and abs(warm.var() - 1 / 3) < 0.02
    assert chi2_against_uniform(after) > 60  # the fresh policy's tanh-Gaussian actions are far from uniform


def test_killed_generation_resumes_to_the_same_file(tmp_path, short_metaworld):
    settings = tiny("dial-turn")
    uninterrupted = tmp_path / "a.h5"
    sac.generate_sac_file("dial-turn", uninterrupted, steps=330, seed=5, progress=False, settings=settings)
    assert not (tmp_path / "a.h5.work").exists() and not (tmp_path / "a.h5.lock").exists()

    class Killed(Exception):
        pass

    def kill_at_250(step):
        if step == 250:
            raise Killed

    killed = tmp_path / "b.h5"
    with pytest.raises(Killed):
        sac.generate_sac_file(
            "dial-turn", killed, steps=330, seed=5, progress=False, settings=settings, on_step=kill_at_250
        )
    assert not killed.exists() and (tmp_path / "b.h5.work" / "state.pt").exists()
    seen = []
    sac.generate_sac_file(
        "dial-turn", killed, steps=330, seed=5, progress=False, settings=settings, on_step=seen.append
    )
    assert seen[0] == 201  # resumed after the checkpoint at the episode end at step 200
    assert file_digest(killed) == file_digest(uninterrupted)


def test_resume_refuses_a_different_generation(tmp_path, short_metaworld):
    work = tmp_path / "w"
    sac.generate_sac("dial-turn", steps=100, seed=0, progress=False, settings=tiny("dial-turn"), work_dir=work)
    with pytest.raises(ClarifyError, match="different SAC generation"):
        sac.generate_sac("dial-turn", steps=100, seed=1, progress=False, settings=tiny("dial-turn"), work_dir=work)


def test_fewer_steps_give_a_prefix_of_each_run_and_quality_sets_the_length():
    settings = tiny("cheetah-run", warmup_steps=20)
    long = sac.generate_sac("cheetah-run", steps=90, seed=2, progress=False, settings=settings)
    short = sac.generate_sac("cheetah-run", steps=60, seed=2, progress=False, settings=settings)
    for key in ("observations", "next_observations", "actions", "rewards", "qpos"):
        per_run = getattr(long, key).reshape(3, 90, -1)[:, :60]
        np.testing.assert_array_equal(per_run.reshape(180, -1).squeeze(), getattr(short, key))
    walker = get_task("walker-walk")
    assert sac.resolve_steps(walker, None, None) == 100_000  # the paper's quality 1.0
    assert sac.resolve_steps(walker, 3.5, None) == 350_000
    assert sac.resolve_steps(walker, 3.5, 1234) == 1234
    for bad in (0.0, 10.5, float("nan")):
        with pytest.raises(ClarifyError, match="quality"):
            sac.resolve_steps(walker, bad, None)
    with pytest.raises(ClarifyError, match="steps"):
        sac.resolve_steps(walker, None, 0)


def test_same_seed_same_data_other_seed_other_data():
    settings = tiny("cheetah-run", warmup_steps=20)
    a = sac.generate_sac("cheetah-run", steps=60, seed=4, progress=False, settings=settings)
    b = sac.generate_sac("cheetah-run", steps=60, seed=4, progress=False, settings=settings)
    c = sac.generate_sac("cheetah-run", steps=60, seed=7, progress=False, settings=settings)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.observations, b.observations)
    assert not np.array_equal(a.actions, c.actions)
    # the three runs are different seeds of their own
    runs = a.observations.reshape(3, 60, -1)
    assert not np.array_equal(runs[0], runs[1]) and not np.array_equal(runs[1], runs[2])


def test_squashed_gaussian_log_prob_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    head = torch.randn(5, 8, generator=g, dtype=torch.float64) * 2
    noise = torch.randn(5, 4, generator=g, dtype=torch.float64)
    action, log_prob = sac.squashed_gaussian_sample(head, noise, -5.0, 2.0)
    mean, raw = head.chunk(2, -1)
    log_std = -5.0 + 0.5 * 7.0 * (torch.tanh(raw) + 1)
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mean, log_std.exp()), [torch.distributions.TanhTransform()]
    )
    u = mean + log_std.exp() * noise
    torch.testing.assert_close(action, torch.tanh(u))
    torch.testing.assert_close(log_prob, dist.log_prob(torch.tanh(u)).sum(-1), rtol=1e-6, atol=1e-6)


def _agent(n_runs, seed=0, precision="float32"):
    settings = tiny("cheetah-run", matmul_precision=precision)
    return sac.BatchedSAC(5, 2, settings, n_runs=n_runs, device="cpu", generator=torch.Generator().manual_seed(seed))


def test_stacked_runs_get_exactly_their_own_gradients():
    """Run 0 of a 3-run agent gets the gradients a 1-run agent with its weights gets on its batch alone."""
    many, one = _agent(3), _agent(1, seed=1)
    with torch.no_grad():
        for big, small in [(many.actor, one.actor), (many.critic, one.critic)]:
            for lb, ls in zip(big.layers, small.layers):
                ls.copy_(lb[: ls.shape[0]])
        one.log_alpha.copy_(many.log_alpha[:1])
        many.critic_target.load_state_dict(many.critic.state_dict())
        one.critic_target.load_state_dict(one.critic.state_dict())
    g = torch.Generator().manual_seed(3)
    obs, next_obs = torch.randn(3, 16, 5, generator=g), torch.randn(3, 16, 5, generator=g)
    actions, rewards = torch.rand(3, 16, 2, generator=g) * 2 - 1, torch.randn(3, 16, generator=g)
    not_done, noise = torch.ones(3, 16), torch.randn(2, 3, 16, 2, generator=g)

    def grads(agent, sl):
        agent.optimizer.zero_grad(set_to_none=True)
        losses = agent.losses(obs[sl], actions[sl], rewards[sl], next_obs[sl], not_done[sl], noise[:, sl])
        (losses["critic"] + losses["actor"] + losses["alpha"]).backward()
        return [p.grad.clone() for p in [*agent.actor.parameters(), *agent.critic.parameters(), agent.log_alpha]]

    big, small = grads(many, slice(0, 3)), grads(one, slice(0, 1))
    n_actor = len(list(one.actor.parameters()))
    for i, (gb, gs) in enumerate(zip(big, small)):
        stacks = 1 if i < n_actor else 2  # run 0 owns actor stack 0 and critic stacks 0, 1
        rows = gb[:stacks] if i < len(big) - 1 else gb[:1]
        torch.testing.assert_close(rows, gs, rtol=1e-5, atol=1e-6)
    assert all(p.abs().sum() > 0 for p in small)


def test_actor_loss_does_not_move_the_critics_and_critic_loss_not_the_actor():
    agent = _agent(2)
    g = torch.Generator().manual_seed(4)
    obs = torch.randn(2, 8, 5, generator=g)
    args = (
        obs,
        torch.rand(2, 8, 2, generator=g) * 2 - 1,
        torch.randn(2, 8, generator=g),
        obs.flip(1),
        torch.ones(2, 8),
    )
    losses = agent.losses(*args, torch.randn(2, 2, 8, 2, generator=g))
    actor_params, critic_params = list(agent.actor.parameters()), list(agent.critic.parameters())
    critic_wrt_actor = torch.autograd.grad(losses["critic"], actor_params, allow_unused=True, retain_graph=True)
    actor_wrt_critic = torch.autograd.grad(losses["actor"], critic_params, allow_unused=True, retain_graph=True)
    alpha_wrt_actor = torch.autograd.grad(losses["alpha"], actor_params, allow_unused=True, retain_graph=True)
    assert all(x is None for x in (*critic_wrt_actor, *actor_wrt_critic, *alpha_wrt_actor))
    assert all(x is not None for x in torch.autograd.grad(losses["actor"], actor_params, retain_graph=True))


def test_bf16_hidden_layers_stay_close_to_fp32():
    exact, low = _agent(2, precision="float32"), _agent(2, precision="bfloat16")
    g = torch.Generator().manual_seed(5)
    obs = torch.randn(2, 64, 5, generator=g)
    args = (
        obs,
        torch.rand(2, 64, 2, generator=g) * 2 - 1,
        torch.randn(2, 64, generator=g),
        obs.flip(1),
        torch.ones(2, 64),
    )
    noise = torch.randn(2, 2, 64, 2, generator=g)
    a, b = exact.losses(*args, noise), low.losses(*args, noise)
    assert low.matmul_dtype == torch.bfloat16 and exact.matmul_dtype is None
    for key in ("critic", "actor", "alpha"):
        torch.testing.assert_close(b[key], a[key], rtol=3e-2, atol=3e-2)
        assert b[key].dtype == torch.float32


def test_a_second_generation_of_the_same_file_is_refused(tmp_path):
    from clarify.runs import RunLock

    out = tmp_path / "d.h5"
    with RunLock(out, directory=False), pytest.raises(ClarifyError, match="in use"):
        sac.generate_sac_file("cheetah-run", out, steps=10, progress=False, settings=tiny("cheetah-run"))
    assert not out.exists()


def test_a_cut_of_a_longer_file_is_the_generation_with_fewer_steps(short_metaworld):
    """LiRE's quality q is each run's first q x 100,000 steps: cutting a longer file must give what a
    generation with fewer steps gives, field for field (130 steps: a cut inside an episode)."""
    settings = tiny("dial-turn")
    long = sac.generate_sac("dial-turn", steps=250, seed=3, progress=False, settings=settings)
    short = sac.generate_sac("dial-turn", steps=130, seed=3, progress=False, settings=settings)
    cut = sac.prefix_of_runs(long, 130)
    for key in ("observations", "next_observations", "actions", "rewards", "terminals", "timeouts", "success",
                "qpos", "qvel", "variation"):
        np.testing.assert_array_equal(getattr(cut, key), getattr(short, key), err_msg=key)
    assert (cut.source, cut.quality, cut.seed, cut.task) == ("sac", short.quality, 3, "dial-turn")
    assert cut.timeouts.reshape(3, 130)[:, -1].all()  # each run ends with a truncation


def test_a_cut_is_refused_beyond_the_runs_or_on_a_file_without_runs(short_metaworld):
    long = sac.generate_sac("dial-turn", steps=120, seed=0, progress=False, settings=tiny("dial-turn"))
    with pytest.raises(ClarifyError, match=r"steps must be in \[1, 120\] \(the file's steps per run\), got 121"):
        sac.prefix_of_runs(long, 121)
    scripted = dataclasses.replace(long, source="scripted")
    with pytest.raises(ClarifyError, match="only a SAC file has runs to cut \\(its source is 'scripted'\\)"):
        sac.prefix_of_runs(scripted, 60)
