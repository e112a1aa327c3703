"""IQL: the loss functions, the fast update against the plain CORL one, and the training loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from clarify.errors import ClarifyError
from clarify.policy.iql import (
    LOSS_NAMES,
    FastIQL,
    IQLConfig,
    IQLPolicy,
    ReferenceIQL,
    TransitionSampler,
    advantage_weights,
    awr_actor_loss,
    deterministic_bc_loss,
    expectile_loss,
    gaussian_bc_loss,
    iql_head_losses,
    pack_transitions,
    resolve_matmul_dtype,
    state_normalizer,
    train_iql,
    twin_q_loss,
    unpack_transitions,
)

OBS_DIM, ACT_DIM = 7, 3


# ---- the loss functions, against values computed by hand ---------------------------------------


def test_expectile_loss_matches_hand_computation():
    diff = torch.tensor([1.0, -2.0, 0.5])
    # weights |0.7 - 1[u < 0]| = [0.7, 0.3, 0.7]; mean(w u^2) = (0.7 + 1.2 + 0.175) / 3
    assert expectile_loss(diff, 0.7).item() == pytest.approx(2.075 / 3, rel=1e-6)
    assert expectile_loss(diff, 0.5).item() == pytest.approx(0.5 * (1 + 4 + 0.25) / 3, rel=1e-6)


def test_twin_q_loss_is_mean_of_the_two_mses():
    q1, q2, target = torch.tensor([1.0, 2.0]), torch.tensor([0.0, 2.0]), torch.tensor([1.0, 1.0])
    # MSE(q1) = (0 + 1) / 2 = 0.5, MSE(q2) = (1 + 1) / 2 = 1.0
    assert twin_q_loss(q1, q2, target).item() == pytest.approx(0.75)


def test_advantage_weights_are_clamped_exponentials():
    weights = advantage_weights(torch.tensor([0.0, 1.0, 10.0, -1.0]), beta=3.0, max_weight=100.0)
    expected = [1.0, math.exp(3.0), 100.0, math.exp(-3.0)]
    assert weights.tolist() == pytest.approx(expected, rel=1e-6)


def test_awr_actor_loss_matches_hand_computation():
    mean = torch.tensor([[0.0, 0.5], [1.0, -1.0]])
    actions = torch.tensor([[1.0, 0.5], [0.0, 0.0]])
    weights = torch.tensor([2.0, 0.5])
    bc = deterministic_bc_loss(mean, actions)
    assert bc.tolist() == pytest.approx([1.0, 2.0])
    assert awr_actor_loss(weights, bc).item() == pytest.approx((2.0 * 1.0 + 0.5 * 2.0) / 2)
    # Gaussian NLL with log std (0, log 2): sum_j (a - m)^2 / (2 s^2) + log s + log(2 pi) / 2
    log_std = torch.tensor([0.0, math.log(2.0)])
    nll = gaussian_bc_loss(mean, log_std, actions)
    const = math.log(2.0) + math.log(2 * math.pi)
    assert nll.tolist() == pytest.approx([0.5 + const, 0.5 + 1.0 / 8 + const], rel=1e-6)
    assert awr_actor_loss(weights, nll).item() == pytest.approx((2.0 * nll[0] + 0.5 * nll[1]).item() / 2, rel=1e-6)


def test_state_normalizer_adds_eps_to_std():
    obs = np.array([[0.0, 1.0], [2.0, 1.0]])
    mean, std = state_normalizer(obs, 1e-3)
    assert mean.tolist() == pytest.approx([1.0, 1.0])
    assert std.tolist() == pytest.approx([1.001, 0.001])


@pytest.mark.parametrize("gaussian", [True, False])
def test_head_losses_match_the_pure_losses_and_autograd(gaussian):
    g = torch.Generator().manual_seed(0)
    A, B = ACT_DIM, 32
    heads = torch.randn(7, A, B, generator=g).requires_grad_()
    rewards, not_done = torch.rand(B, generator=g), (torch.rand(B, generator=g) > 0.2).float()
    actions = torch.rand(A, B, generator=g) * 2 - 1
    log_std = torch.tensor([0.0, -0.5, 0.3]) if gaussian else None
    kw = dict(expectile=0.7, beta=3.0, discount=0.99, exp_adv_max=100.0)
    losses, grad_heads, grad_log_std = iql_head_losses(heads.detach(), rewards, not_done, actions, log_std, **kw)

    # The same losses from the pure functions, and autograd through them.
    log_std_param = log_std.clone().requires_grad_() if gaussian else None
    q, v, next_v, mean = heads[:4, 0], heads[4, 0], heads[6, 0], torch.tanh(heads[5])
    advantage = torch.minimum(q[0], q[1]).detach() - v  # the target critics get no gradient
    value_loss = expectile_loss(advantage, 0.7)
    q_loss = twin_q_loss(q[2], q[3], rewards + 0.99 * not_done * next_v.detach())
    weights = advantage_weights(advantage, 3.0, 100.0)
    bc = gaussian_bc_loss(mean.t(), log_std_param, actions.t()) if gaussian else deterministic_bc_loss(mean.t(), actions.t())
    actor_loss = awr_actor_loss(weights, bc)
    expected = torch.stack([value_loss, q_loss, actor_loss])
    torch.testing.assert_close(losses, expected.detach(), rtol=1e-5, atol=1e-6)
    expected.sum().backward()
    trained = heads.grad[2:6]  # q1, q2, value, actor
    torch.testing.assert_close(grad_heads, trained, rtol=1e-5, atol=1e-7)
    assert not heads.grad[[0, 1, 6]].any()  # targets and V(s') get no gradient
    if gaussian:
        torch.testing.assert_close(grad_log_std, log_std_param.grad, rtol=1e-5, atol=1e-7)
    else:
        assert grad_log_std is None


# ---- the fast update against the plain one -------------------------------------------------------


def _batch(batch_size: int = 64, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch_size, OBS_DIM, generator=g)
    actions = torch.rand(batch_size, ACT_DIM, generator=g) * 2 - 1
    rewards = torch.rand(batch_size, generator=g)
    next_obs = obs + 0.1 * torch.randn(batch_size, OBS_DIM, generator=g)
    terminals = torch.rand(batch_size, generator=g) < 0.2  # exercise the done mask
    return pack_transitions(obs, actions, rewards, next_obs, terminals)


def _pair(config: IQLConfig, seed: int = 1) -> tuple[ReferenceIQL, FastIQL]:
    reference = ReferenceIQL(OBS_DIM, ACT_DIM, config, seed=seed)
    fast = FastIQL(OBS_DIM, ACT_DIM, config)
    fast.load_reference(reference)
    return reference, fast


def _reference_gradients(reference: ReferenceIQL, batch: torch.Tensor) -> tuple[torch.Tensor, dict]:
    """Losses and autograd gradients of the three losses, on the reference's current weights."""
    cfg = reference.config
    x, x_next, rewards, not_done = unpack_transitions(batch, OBS_DIM, ACT_DIM)
    obs, actions, next_obs, dones = x[:, :OBS_DIM], x[:, OBS_DIM : OBS_DIM + ACT_DIM], x_next[:, :OBS_DIM], 1 - not_done
    with torch.no_grad():
        next_v = reference.vf(next_obs)
        target_q = reference.q_target(obs, actions)
    advantage = target_q - reference.vf(obs)
    value_loss = expectile_loss(advantage, cfg.expectile)
    q1, q2 = reference.qf.both(obs, actions)
    q_loss = twin_q_loss(q1, q2, rewards + (1 - dones) * cfg.discount * next_v)
    weights = advantage_weights(advantage, cfg.beta, cfg.exp_adv_max)
    actor_loss = awr_actor_loss(weights, reference.actor.bc_loss(obs, actions))
    for module in (reference.qf, reference.vf, reference.actor):
        module.zero_grad()
    (value_loss + q_loss + actor_loss).backward()  # the three losses share no parameters
    return torch.stack([value_loss, q_loss, actor_loss]).detach(), _named(reference, grad=True)


_NETS = {2: lambda r: r.qf.q1, 3: lambda r: r.qf.q2, 4: lambda r: r.vf.v, 5: lambda r: r.actor.net}
"""FastIQL's trained slots and the reference network each one holds."""


def _named(reference: ReferenceIQL, grad: bool = False) -> dict[str, torch.Tensor]:
    """The reference's weights and biases (or their gradients), named slot.layer."""
    out = {}
    for slot, net in _NETS.items():
        linears = [m for m in net(reference) if isinstance(m, torch.nn.Linear)]
        for i, linear in enumerate(linears):
            out[f"{slot}.w{i}"] = (linear.weight.grad if grad else linear.weight).detach().clone()
            out[f"{slot}.b{i}"] = (linear.bias.grad if grad else linear.bias).detach().clone()
    if reference.actor.log_std is not None:
        out["log_std"] = (reference.actor.log_std.grad if grad else reference.actor.log_std).detach().clone()
    return out


def _fast_named(fast: FastIQL, source: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """FastIQL's parameters or gradients (``source`` = fast.params or fast.grads) under the same
    names: each layer is [weight | bias column]; heads [slot, A, H + 1] use row 0 for Q and V."""
    out, L = {}, fast.config.n_hidden
    for slot in _NETS:
        layers = [source[f"w{i}"][slot] for i in range(L)]
        layers.append(source["heads"][slot] if slot == 5 else source["heads"][slot, :1])
        for i, layer in enumerate(layers):
            in_features = OBS_DIM if (i == 0 and slot >= 4) else layer.shape[1] - 1
            out[f"{slot}.w{i}"], out[f"{slot}.b{i}"] = layer[:, :in_features], layer[:, -1]
    if fast.config.actor == "gaussian":
        out["log_std"] = source["log_std"]
    return out


@pytest.mark.parametrize(
    "config",
    [
        IQLConfig(hidden_dim=32, matmul_precision="float32", compile="never"),
        IQLConfig(hidden_dim=32, matmul_precision="float32", compile="never", actor="deterministic"),
        IQLConfig(hidden_dim=16, n_hidden=1, matmul_precision="float32", compile="never"),
        IQLConfig(hidden_dim=16, n_hidden=3, matmul_precision="float32", compile="never", beta=10.0),
    ],
    ids=["gaussian", "deterministic", "one-hidden", "three-hidden"],
)
def test_fast_gradients_equal_autograd_of_the_reference(config):
    reference, fast = _pair(config)
    batch = _batch()
    ref_losses, ref_grads = _reference_gradients(reference, batch)
    fast_losses = fast.compute_gradients(batch)
    torch.testing.assert_close(fast_losses, ref_losses, rtol=1e-5, atol=1e-6)
    fast_grads = _fast_named(fast, fast.grads)
    assert set(fast_grads) == set(ref_grads)
    for name, expected in ref_grads.items():
        torch.testing.assert_close(fast_grads[name], expected, rtol=1e-4, atol=1e-6, msg=f"gradient of {name}")
    # V and the actor must not depend on the action: their action-column gradients stay zero,
    # and so do the unused rows of the one-output heads.
    assert not fast.grads["w0"][4:6, :, OBS_DIM : OBS_DIM + ACT_DIM].any()
    assert not fast.grads["heads"][2:5, 1:].any()


def test_fast_steps_equal_reference_steps():
    config = IQLConfig(hidden_dim=32, matmul_precision="float32", num_updates=10)
    reference, fast = _pair(config)
    for step in range(5):
        batch = _batch(seed=step)
        ref_losses = reference.update(batch)
        fast_losses = fast.update(batch)
        torch.testing.assert_close(fast_losses, ref_losses, rtol=1e-4, atol=1e-6)
    ref_params, fast_params = _named(reference), _fast_named(fast, fast.params)
    for name, expected in ref_params.items():
        torch.testing.assert_close(fast_params[name], expected, rtol=1e-4, atol=1e-5, msg=f"parameter {name}")
    # Polyak targets moved the same way, and the actor's learning rate followed the cosine schedule.
    ref_target = [m for m in reference.q_target.q1 if isinstance(m, torch.nn.Linear)][0]
    torch.testing.assert_close(fast.params["w0"][0, :, :-1], ref_target.weight, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(fast.params["w0"][0, :, -1], ref_target.bias, rtol=1e-4, atol=1e-5)
    assert fast.optimizer.groups[-1]["lr"] == pytest.approx(reference.actor_optimizer.param_groups[0]["lr"])
    assert fast.optimizer.groups[0]["lr"] == pytest.approx(config.critic_lr)


def test_forced_bf16_gradients_point_the_same_way():
    config = IQLConfig(hidden_dim=64, matmul_precision="bfloat16", compile="never")
    reference, fast = _pair(config)
    batch = _batch(batch_size=128)
    _, ref_grads = _reference_gradients(reference, batch)
    fast.compute_gradients(batch)
    assert fast.matmul_dtype == torch.bfloat16
    for name, grad in _fast_named(fast, fast.grads).items():
        cosine = torch.nn.functional.cosine_similarity(grad.flatten(), ref_grads[name].flatten(), dim=0)
        assert cosine > 0.99, name


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_fast_gradients_equal_the_reference_on_cuda():
    config = IQLConfig(hidden_dim=32, compile="never")  # auto precision: fp32 on CUDA
    reference = ReferenceIQL(OBS_DIM, ACT_DIM, config, seed=1, device="cuda")
    fast = FastIQL(OBS_DIM, ACT_DIM, config, device="cuda")
    fast.load_reference(reference)
    assert fast.matmul_dtype == torch.float32
    batch = _batch().cuda()
    ref_losses, ref_grads = _reference_gradients(reference, batch)
    torch.testing.assert_close(fast.compute_gradients(batch), ref_losses, rtol=1e-4, atol=1e-5)
    for name, grad in _fast_named(fast, fast.grads).items():
        torch.testing.assert_close(grad, ref_grads[name], rtol=1e-3, atol=1e-5, msg=f"gradient of {name}")
    fast.update(batch)  # fused Adam and Polyak on CUDA


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # raised inside torch.compile's imports
def test_compiled_losses_give_the_same_update():
    """The torch.compile'd loss kernel (used for long runs) matches the eager one."""
    eager_config = IQLConfig(hidden_dim=32, matmul_precision="float32", compile="never")
    reference, eager = _pair(eager_config)
    compiled = FastIQL(OBS_DIM, ACT_DIM, IQLConfig(hidden_dim=32, matmul_precision="float32", compile="always"))
    compiled.load_reference(reference)
    for step in range(3):
        batch = _batch(seed=step)
        torch.testing.assert_close(compiled.update(batch), eager.update(batch), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(compiled.flat, eager.flat, rtol=1e-4, atol=1e-6)


def test_auto_precision_is_fp32_off_cpu_and_explicit_choices_are_kept():
    assert resolve_matmul_dtype("auto", "cuda") == torch.float32
    assert resolve_matmul_dtype("float32", "cpu") == torch.float32
    assert resolve_matmul_dtype("bfloat16", "cpu") == torch.bfloat16


# ---- training loop -------------------------------------------------------------------------------


def _toy_dataset(n: int = 2000, seed: int = 0) -> dict[str, np.ndarray]:
    """A 1-step-dynamics toy: reward prefers actions aligned with the first state dimensions."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, OBS_DIM)).astype(np.float32)
    actions = np.clip(np.tanh(obs[:, :ACT_DIM]) + 0.5 * rng.normal(size=(n, ACT_DIM)), -1, 1).astype(np.float32)
    rewards = (1.0 - np.abs(actions - np.tanh(obs[:, :ACT_DIM])).mean(1)).astype(np.float32)
    next_obs = (0.9 * obs + 0.1 * rng.normal(size=obs.shape)).astype(np.float32)
    return dict(observations=obs, actions=actions, rewards=rewards, next_observations=next_obs, terminals=np.zeros(n, bool))


@pytest.mark.parametrize("actor", ["deterministic", "gaussian"])
def test_a_few_hundred_updates_reduce_all_losses(actor):
    config = IQLConfig(
        hidden_dim=64, batch_size=128, num_updates=400, log_every=50, discount=0.5, eval_every=200, actor=actor
    )
    calls = []
    result = train_iql(
        **_toy_dataset(),
        config=config,
        seed=0,
        evaluate=lambda act, step: calls.append(step) or float(step),
        on_eval=lambda step, score, losses: calls.append(("on_eval", step, score, tuple(losses))),
        progress=False,
    )
    first, last = result.loss_history[0][1], result.loss_history[-1][1]
    for name in LOSS_NAMES:
        if name == "actor_loss" and actor == "gaussian":
            # The Gaussian NLL has a floor of A (log(2 pi) / 2 + log std) ~ 2.76 that log std
            # leaves slowly at lr 3e-4: require the fitted part to shrink instead.
            assert last[name] < first[name] - 0.25, (first[name], last[name])
        else:
            assert last[name] < 0.7 * first[name], (name, first[name], last[name])
    assert [s for s, _ in result.loss_history] == list(range(50, 401, 50))
    assert result.curve == [(200, 200.0), (400, 400.0)]
    assert calls[0] == 200 and calls[1] == ("on_eval", 200, 200.0, LOSS_NAMES)
    assert result.losses == result.loss_history[-1][1]
    assert result.updates_per_s > 0


def test_training_is_deterministic_for_a_seed_and_depends_on_it():
    config = IQLConfig(hidden_dim=32, batch_size=64, num_updates=30, log_every=10)
    data = _toy_dataset(500)
    a = train_iql(**data, config=config, seed=3, progress=False)
    b = train_iql(**data, config=config, seed=3, progress=False)
    c = train_iql(**data, config=config, seed=4, progress=False)
    assert a.loss_history == b.loss_history
    assert a.loss_history != c.loss_history
    obs = data["observations"][:5]
    np.testing.assert_array_equal(a.policy.act(obs), b.policy.act(obs))


def test_policy_acts_on_raw_observations_with_normalisation_inside():
    config = IQLConfig(hidden_dim=16, batch_size=32, num_updates=5)
    data = _toy_dataset(300)
    data["observations"] = data["observations"] * 50.0 + 10.0  # far from normalised
    data["next_observations"] = data["next_observations"] * 50.0 + 10.0
    result = train_iql(**data, config=config, progress=False)
    policy = result.policy
    obs = data["observations"][:4]
    mean, std = state_normalizer(data["observations"], config.state_norm_eps)
    h = torch.as_tensor((obs - mean) / std)
    for i, (w, b) in enumerate(policy.layers):
        h = h @ w.T + b
        h = torch.relu(h) if i < len(policy.layers) - 1 else torch.tanh(h)
    np.testing.assert_allclose(policy.act(obs), h.numpy(), rtol=1e-5, atol=1e-6)
    assert policy.act(obs[0]).shape == (ACT_DIM,)
    assert np.all(np.abs(policy.act(obs * 1e3)) <= 1.0)
    restored = IQLPolicy.from_state_dict(policy.state_dict())
    np.testing.assert_array_equal(restored.act(obs), policy.act(obs))


def test_reference_implementation_runs_through_train_iql():
    config = IQLConfig(hidden_dim=16, batch_size=32, num_updates=20, log_every=10)
    result = train_iql(**_toy_dataset(300), config=config, progress=False, implementation="reference")
    assert len(result.loss_history) == 2 and all(np.isfinite(v) for v in result.losses.values())


def test_sampler_is_seeded():
    data = torch.arange(100.0).reshape(50, 2)
    a = TransitionSampler(data, 8, torch.Generator().manual_seed(0)).sample()
    b = TransitionSampler(data, 8, torch.Generator().manual_seed(0)).sample()
    assert torch.equal(a, b) and a.shape == (8, 2)


def test_bad_inputs_raise_clarify_errors():
    data = _toy_dataset(100)
    with pytest.raises(ClarifyError, match="rewards"):
        train_iql(**{**data, "rewards": data["rewards"][:50]}, config=IQLConfig(num_updates=1), progress=False)
    bad = data["observations"].copy()
    bad[3, 2] = np.nan
    with pytest.raises(ClarifyError, match="NaN"):
        train_iql(**{**data, "observations": bad}, config=IQLConfig(num_updates=1), progress=False)
    with pytest.raises(ClarifyError, match="expectile"):
        IQLConfig(expectile=1.5)
