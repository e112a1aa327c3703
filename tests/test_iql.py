"""IQL: the loss functions, the fast update against its specification (the plain CORL one), the
fast learner's initialisation, precision and checkpoint layout, the training loop and its exact
resume."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import clarify.nets.precision
import clarify.policy.iql
from clarify.errors import ClarifyError
from clarify.policy.iql import (
    LOSS_NAMES,
    NEXT_VALUE,
    VALUE,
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
    iql_losses,
    make_learner,
    state_normalizer,
    train_iql,
    twin_q_loss,
    unpack_transitions,
)
from conftest import assert_same_state, random_iql_batch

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


# ---- the fast update against its specification, the plain one -----------------------------------


def _batch(batch_size: int = 64, seed: int = 0) -> torch.Tensor:
    return random_iql_batch(batch_size, OBS_DIM, ACT_DIM, seed)


def _pair(config: IQLConfig, seed: int = 1) -> tuple[ReferenceIQL, FastIQL]:
    reference = ReferenceIQL(OBS_DIM, ACT_DIM, config, seed=seed)
    learner = make_learner(OBS_DIM, ACT_DIM, config)
    learner.load_reference(reference)
    return reference, learner


def _autograd_gradients(learner: FastIQL, batch: torch.Tensor, losses=iql_losses) -> tuple[torch.Tensor, dict]:
    """``losses`` and their autograd gradients on the fast learner's own stacked networks (its
    ``StackedMLP`` forward by autograd instead of ``ManualPass``), named as ``learner.grads``."""
    x, x_next, rewards, not_done = unpack_transitions(batch, OBS_DIM, ACT_DIM)
    leaves = {name: value.detach().clone().requires_grad_() for name, value in learner.params.items()}
    layers = {f"layers.{i}": leaves[name] for i, name in enumerate(learner.grads) if name != "log_std"}
    net = lambda inputs, **kw: torch.func.functional_call(learner.net, layers, (inputs,), kw)  # noqa: E731
    outputs = torch.cat([net(x[:, :-1]), net(x_next[:, :-1], stacks=[VALUE])]).transpose(1, 2)
    assert outputs.shape[0] == NEXT_VALUE + 1
    kw = {k: getattr(learner.config, k) for k in ("expectile", "beta", "discount", "exp_adv_max")}
    values = torch.stack(losses(outputs, leaves.get("log_std"), rewards, not_done, x[:, OBS_DIM:-1], **kw))
    values.sum().backward()
    grads = {name: leaf.grad for name, leaf in leaves.items()}
    grads["w0"][4:6, :, OBS_DIM : OBS_DIM + ACT_DIM] = 0.0  # V and the actor do not see the action
    return values.detach(), grads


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
"""The fast learner's trained slots and the reference network each one holds."""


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


def _stacked_named(learner: FastIQL, source: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The fast learner's parameters or gradients (``source`` = .params or .grads) under the same
    names: each layer is [weight | bias column]; heads [slot, A, H + 1] use row 0 for Q and V."""
    out, L = {}, learner.config.n_hidden
    for slot in _NETS:
        layers = [source[f"w{i}"][slot] for i in range(L)]
        layers.append(source["heads"][slot] if slot == 5 else source["heads"][slot, :1])
        for i, layer in enumerate(layers):
            in_features = OBS_DIM if (i == 0 and slot >= 4) else layer.shape[1] - 1
            out[f"{slot}.w{i}"], out[f"{slot}.b{i}"] = layer[:, :in_features], layer[:, -1]
    if learner.config.actor == "gaussian":
        out["log_std"] = source["log_std"]
    return out


def test_iql_losses_on_the_reference_networks_are_corls_losses():
    """``iql_losses`` fed the reference networks' outputs, laid out as the stacked slots, gives
    the losses of CORL's three sequential steps."""
    config = IQLConfig(hidden_dim=32)
    reference = ReferenceIQL(OBS_DIM, ACT_DIM, config, seed=1)
    batch = _batch()
    x, x_next, rewards, not_done = unpack_transitions(batch, OBS_DIM, ACT_DIM)
    obs, actions, next_obs = x[:, :OBS_DIM], x[:, OBS_DIM : OBS_DIM + ACT_DIM], x_next[:, :OBS_DIM]
    with torch.no_grad():
        scalars = [*reference.q_target.both(obs, actions), *reference.qf.both(obs, actions), reference.vf(obs)]
        outputs = torch.zeros(7, ACT_DIM, len(batch))
        for slot, value in enumerate(scalars):
            outputs[slot, 0] = value
        outputs[5] = torch.atanh(reference.actor(obs).clamp(-1 + 1e-6, 1 - 1e-6)).t()
        outputs[6, 0] = reference.vf(next_obs)
        kw = {k: getattr(config, k) for k in ("expectile", "beta", "discount", "exp_adv_max")}
        losses = torch.stack(iql_losses(outputs, reference.actor.log_std, rewards, not_done, actions, **kw))
    torch.testing.assert_close(losses, reference.update(batch), rtol=1e-5, atol=1e-5)


_EXACT = dict(matmul_precision="float32", compile="never")
_CONFIGS = [
    IQLConfig(hidden_dim=32, **_EXACT),
    IQLConfig(hidden_dim=32, actor="deterministic", **_EXACT),
    IQLConfig(hidden_dim=16, n_hidden=1, **_EXACT),
    IQLConfig(hidden_dim=16, n_hidden=3, beta=10.0, **_EXACT),
]
_IDS = ["gaussian", "deterministic", "one-hidden", "three-hidden"]


@pytest.mark.parametrize("config", _CONFIGS, ids=_IDS)
def test_gradients_equal_autograd_of_the_reference(config):
    reference, learner = _pair(config)
    batch = _batch()
    ref_losses, ref_grads = _reference_gradients(reference, batch)
    losses = learner.compute_gradients(batch)
    torch.testing.assert_close(losses, ref_losses, rtol=1e-5, atol=1e-6)
    grads = _stacked_named(learner, learner.grads)
    assert set(grads) == set(ref_grads)
    for name, expected in ref_grads.items():
        torch.testing.assert_close(grads[name], expected, rtol=1e-4, atol=1e-6, msg=f"gradient of {name}")
    # V and the actor must not depend on the action: their action-column gradients stay zero,
    # and so do the unused rows of the one-output heads.
    assert not learner.grads["w0"][4:6, :, OBS_DIM : OBS_DIM + ACT_DIM].any()
    assert not learner.grads["heads"][2:5, 1:].any()


_UPDATES = 10
_ATOL, _RTOL = 1e-6, 1e-5


def _with_targets(named: dict[str, torch.Tensor], reference: ReferenceIQL) -> dict[str, torch.Tensor]:
    """The reference's named parameters plus its target critics' (slots 0, 1, as in FastIQL)."""
    targets = {0: reference.q_target.q1, 1: reference.q_target.q2}
    for slot, net in targets.items():
        for i, linear in enumerate(m for m in net if isinstance(m, torch.nn.Linear)):
            named[f"{slot}.w{i}"], named[f"{slot}.b{i}"] = linear.weight.detach().clone(), linear.bias.detach().clone()
    return named


def _fast_named(learner: FastIQL) -> dict[str, torch.Tensor]:
    """``_stacked_named`` of the parameters, plus the target critics (slots 0, 1)."""
    named = _stacked_named(learner, learner.params)
    for slot in (0, 1):
        layers = [learner.params[f"w{i}"][slot] for i in range(learner.config.n_hidden)]
        for i, layer in enumerate([*layers, learner.params["heads"][slot, :1]]):
            named[f"{slot}.w{i}"], named[f"{slot}.b{i}"] = layer[:, :-1].clone(), layer[:, -1].clone()
    return named


@pytest.mark.parametrize(
    "config",
    [
        IQLConfig(hidden_dim=32, num_updates=_UPDATES, **_EXACT),
        IQLConfig(hidden_dim=32, num_updates=_UPDATES, value_lr=1e-3, **_EXACT),
        IQLConfig(
            hidden_dim=32, num_updates=_UPDATES, critic_lr=2e-3, value_lr=2e-3, actor_lr=2e-3,
            target_update_rate=0.2, actor="deterministic", **_EXACT,
        ),
    ],
    ids=["shared-critic-value-group", "own-value-group", "fast-moving"],
)
def test_fast_updates_equal_the_reference_updates(config):
    """From the same initial weights, on the same batches, ``_UPDATES`` fast updates (what
    ``train_iql`` runs) leave every parameter, the target critics included, where the reference's
    (CORL's eager autograd, three optimisers) leave it; the losses and the actor's cosine learning
    rate agree at every step.

    Tolerance (fp32): the two compute the same maths in different orders (one stacked matmul with
    the bias as a column against nn.Linear's addmm; the hand-written backward against autograd's),
    so their gradients differ by rounding, ~1e-6 relative. Adam normalises each step to at most
    about lr and a relative error in a gradient changes its step by as much, so after N updates
    the parameters differ by about an ulp (measured: at most 1.2e-7 after 10 updates), inside
    atol 1e-6 / rtol 1e-5 with an 8-fold margin. A different update does not fit: every parameter
    tensor must also have moved from its initial value by more than 20 times atol (the least
    moved, a target critic's bias at Polyak rate 0.005, moves 7.8e-5), so a missing or
    misordered step, a wrong learning rate or Polyak rate, or a group stepped twice is seen.
    """
    reference, fast = _pair(config)
    initial = _with_targets(_named(reference), reference)
    assert set(_fast_named(fast)) == set(initial)
    for name, value in _fast_named(fast).items():
        torch.testing.assert_close(value, initial[name], rtol=0, atol=0, msg=f"initial {name}")
    for step in range(_UPDATES):
        batch = _batch(seed=step)
        ref_losses = reference.update(batch)
        torch.testing.assert_close(fast.update(batch), ref_losses, rtol=_RTOL, atol=1e-6, msg=f"losses at {step}")
        assert fast.optimizer.param_groups[-1]["lr"] == pytest.approx(reference.actor_optimizer.param_groups[0]["lr"])
    expected, params = _with_targets(_named(reference), reference), _fast_named(fast)
    for name, value in params.items():
        torch.testing.assert_close(value, expected[name], rtol=_RTOL, atol=_ATOL, msg=f"parameter {name}")
        moved = (expected[name] - initial[name]).abs().max()
        assert moved > 20 * _ATOL, f"{name} hardly moved: the test is blind to it"
    assert fast.optimizer.param_groups[0]["lr"] == config.critic_lr


def test_a_new_loss_is_a_forward_only_edit(monkeypatch):
    """Replace ``iql_losses`` by a variant (Huber TD errors, a penalty on V): the fast learner's
    gradients follow, equal to autograd's through its own networks. No gradient is written by hand."""
    original = clarify.policy.iql.iql_losses

    def variant(outputs, log_std, rewards, not_done, actions, **kw):
        value_loss, _, actor_loss = original(outputs, log_std, rewards, not_done, actions, **kw)
        target = rewards + not_done * kw["discount"] * outputs[6, 0].detach()
        q_loss = (F.huber_loss(outputs[2, 0], target) + F.huber_loss(outputs[3, 0], target)) / 2
        return value_loss + 0.1 * outputs[4, 0].square().mean(), q_loss, actor_loss

    config, batch = IQLConfig(hidden_dim=32, **_EXACT), _batch()
    plain = make_learner(OBS_DIM, ACT_DIM, config)
    plain.compute_gradients(batch)
    monkeypatch.setattr(clarify.policy.iql, "iql_losses", variant)
    fast = make_learner(OBS_DIM, ACT_DIM, config)  # the same initial weights
    losses, grads = _autograd_gradients(fast, batch, variant)
    torch.testing.assert_close(fast.compute_gradients(batch), losses)
    for name in fast.grads:
        torch.testing.assert_close(fast.grads[name], grads[name], rtol=1e-5, atol=1e-7, msg=name)
    assert not torch.allclose(fast.grads["w0"][2:5], plain.grads["w0"][2:5])  # the critics' and V's changed
    torch.testing.assert_close(fast.grads["w0"][5], plain.grads["w0"][5])  # the actor's did not


def test_learner_state_keeps_the_layout_of_the_checkpoints_already_written(tmp_path):
    """``FastIQL.state_dict`` is the ``learner`` entry of every ``clarify.iql.v1`` checkpoint
    (``checkpoints/policy_state.pt``): Adam's state is one step count and, per parameter group,
    its lr and the moments of its parameters, as runs wrote it before Adam was torch.optim.Adam.
    A state in that layout loads and continues exactly."""
    config = IQLConfig(hidden_dim=8, n_hidden=2, value_lr=1e-3, **_EXACT)  # three groups
    learner = make_learner(OBS_DIM, ACT_DIM, config)
    for step in range(3):
        learner.update(_batch(seed=step))
    state = learner.state_dict()
    H, A, D = 8, ACT_DIM, OBS_DIM
    shapes = {"w0": (6, H, D + A + 1), "w1": (6, H, H + 1), "heads": (6, A, H + 1), "log_std": (A,)}
    assert set(state) == {"params", "optimizer", "num_updates"} and state["num_updates"] == 3
    assert {k: tuple(v.shape) for k, v in state["params"].items()} == shapes
    assert set(state["optimizer"]) == {"step", "groups"} and state["optimizer"]["step"] == 3
    critic, value, actor = state["optimizer"]["groups"]
    layer_rows = [(k, shapes[k][1:]) for k in ("w0", "w1", "heads")]
    for group, rows, lr in ((critic, 2, 3e-4), (value, None, 1e-3), (actor, None, None)):
        assert set(group) == {"lr", "exp_avgs", "exp_avg_sqs"}
        expected = [((rows,) if rows else ()) + shape for _, shape in layer_rows]
        expected += [(A,)] if group is actor else []
        for key in ("exp_avgs", "exp_avg_sqs"):
            assert [tuple(t.shape) for t in group[key]] == expected, key
        assert lr is None or group["lr"] == lr
    assert actor["lr"] < 3e-4  # the cosine schedule has moved it
    restored = make_learner(OBS_DIM, ACT_DIM, config, seed=9)
    torch.save(state, tmp_path / "learner.pt")
    restored.load_state_dict(torch.load(tmp_path / "learner.pt", weights_only=True))
    assert_same_state(restored.state_dict(), state)
    batch = _batch(seed=3)
    assert torch.equal(restored.update(batch), learner.update(batch))
    assert_same_state(restored.state_dict(), learner.state_dict())


def test_forced_bf16_gradients_point_the_same_way():
    config = IQLConfig(hidden_dim=64, matmul_precision="bfloat16", compile="never")
    reference, fast = _pair(config)
    batch = _batch(batch_size=128)
    _, ref_grads = _reference_gradients(reference, batch)
    fast.compute_gradients(batch)
    assert fast.matmul_dtype == torch.bfloat16
    for name, grad in _stacked_named(fast, fast.grads).items():
        cosine = torch.nn.functional.cosine_similarity(grad.flatten(), ref_grads[name].flatten(), dim=0)
        assert cosine > 0.99, name


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_fast_gradients_equal_the_reference_on_cuda():
    config = IQLConfig(hidden_dim=32, compile="never", matmul_precision="auto")  # auto: fp32 on CUDA
    reference = ReferenceIQL(OBS_DIM, ACT_DIM, config, seed=1, device="cuda")
    fast = FastIQL(OBS_DIM, ACT_DIM, config, device="cuda")
    fast.load_reference(reference)
    assert fast.matmul_dtype == torch.float32
    batch = _batch().cuda()
    ref_losses, ref_grads = _reference_gradients(reference, batch)
    torch.testing.assert_close(fast.compute_gradients(batch), ref_losses, rtol=1e-4, atol=1e-5)
    for name, grad in _stacked_named(fast, fast.grads).items():
        torch.testing.assert_close(grad, ref_grads[name], rtol=1e-3, atol=1e-5, msg=f"gradient of {name}")
    fast.update(batch)  # fused Adam and Polyak on CUDA


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::DeprecationWarning")  # raised inside torch.compile's imports
def test_compiled_losses_give_the_same_update():
    """The torch.compile'd loss gradients (used for long runs) match the eager ones."""
    reference, eager = _pair(IQLConfig(hidden_dim=32, **_EXACT))
    compiled = FastIQL(OBS_DIM, ACT_DIM, IQLConfig(hidden_dim=32, matmul_precision="float32", compile="always"))
    compiled.load_reference(reference)
    for step in range(3):
        batch = _batch(seed=step)
        torch.testing.assert_close(compiled.update(batch), eager.update(batch), rtol=1e-5, atol=1e-6)
    assert compiled._loss_gradients.compiled is not None  # it did not fall back to eager
    # The one-off compilation is timed at the first compiled call, for summary.json["cost"].
    assert compiled.compile_s == compiled._loss_gradients.first_call_s > 0 and eager.compile_s == 0.0
    for name, value in compiled.params.items():
        torch.testing.assert_close(value, eager.params[name], rtol=1e-4, atol=1e-6, msg=name)


# ---- the fast learner's own initialisation and precision ---------------------------------------


def test_fast_learner_starts_as_corls_networks_would():
    """Every network of FastIQL starts as nn.Linear's default init of the reference's layer shapes
    (V and the actor have fan-in obs_dim: they never see the action), targets equal the critics."""
    config = IQLConfig(hidden_dim=512)
    global_state = torch.get_rng_state()
    fast = make_learner(OBS_DIM, ACT_DIM, config, seed=0)
    assert type(fast) is FastIQL and torch.equal(torch.get_rng_state(), global_state)
    reference = ReferenceIQL(OBS_DIM, ACT_DIM, config, seed=0)
    params, ref_params = _stacked_named(fast, fast.params), _named(reference)
    assert {n: p.shape for n, p in params.items()} == {n: p.shape for n, p in ref_params.items()}
    for name, value in params.items():
        if name == "log_std":
            assert not value.any()
            continue
        slot, layer = name.split(".")
        bound = 1 / math.sqrt(ref_params[name.replace(".b", ".w")].shape[1])  # 1 / sqrt(fan_in)
        assert value.abs().max() <= bound, name
        if value.numel() >= 500:  # U(-bound, bound): the extremes are reached and the spread is right
            assert value.abs().max() > 0.97 * bound, name
            assert value.std().item() == pytest.approx(bound / math.sqrt(3), rel=0.05), name
            assert value.std().item() == pytest.approx(ref_params[name].std().item(), rel=0.1), name
    w0, heads = fast.params["w0"], fast.params["heads"]
    assert not w0[4:6, :, OBS_DIM : OBS_DIM + ACT_DIM].any()  # V and the actor ignore the action
    assert not heads[:5, 1:].any()  # the critic and value heads have one output
    for name in ("w0", "w1", "heads"):
        assert torch.equal(fast.params[name][0:2], fast.params[name][2:4])  # targets = critics
    assert not torch.equal(w0[2], w0[3]) and not torch.equal(w0[4], w0[5])  # independent draws
    same, other = make_learner(OBS_DIM, ACT_DIM, config, seed=0), make_learner(OBS_DIM, ACT_DIM, config, seed=1)
    assert all(torch.equal(fast.params[k], same.params[k]) for k in fast.params)
    assert not torch.equal(fast.params["w1"], other.params["w1"])


def test_auto_precision_is_bf16_only_on_a_native_cpu_and_float32_is_exact(monkeypatch):
    """``auto`` follows the project's one bf16 probe; ``float32`` computes exactly what autograd
    computes on the same networks, even on a CPU with native bf16."""
    batch = _batch()
    for support in (None, "amx_bf16"):
        monkeypatch.setattr(clarify.nets.precision, "cpu_bf16_support", lambda support=support: support)
        auto = make_learner(OBS_DIM, ACT_DIM, IQLConfig(hidden_dim=32, matmul_precision="auto", compile="never"))
        exact = make_learner(OBS_DIM, ACT_DIM, IQLConfig(hidden_dim=32, **_EXACT))
        assert auto.matmul_dtype == (torch.float32 if support is None else torch.bfloat16)
        assert exact.matmul_dtype == torch.float32
        for learner in (auto, exact):
            learner.compute_gradients(batch)
        _, autograd = _autograd_gradients(exact, batch)
        for name in exact.grads:
            torch.testing.assert_close(exact.grads[name], autograd[name], rtol=1e-5, atol=1e-7)
        differs = any(not torch.equal(auto.grads[n], exact.grads[n]) for n in exact.grads)
        assert differs == (support is not None), support


def test_the_default_config_trains_in_float32_on_a_bf16_cpu(monkeypatch):
    monkeypatch.setattr(clarify.nets.precision, "cpu_bf16_support", lambda: "amx_bf16")
    config = IQLConfig(hidden_dim=16, batch_size=32, num_updates=3)
    assert train_iql(**_toy_dataset(200), config=config, progress=False).matmul_dtype == "float32"
    forced = IQLConfig(hidden_dim=16, batch_size=32, num_updates=3, matmul_precision="auto")
    assert train_iql(**_toy_dataset(200), config=forced, progress=False).matmul_dtype == "bfloat16"


# ---- training loop -------------------------------------------------------------------------------


def _toy_dataset(n: int = 2000, seed: int = 0) -> dict[str, np.ndarray]:
    """A 1-step-dynamics toy: reward prefers actions aligned with the first state dimensions."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, OBS_DIM)).astype(np.float32)
    actions = np.clip(np.tanh(obs[:, :ACT_DIM]) + 0.5 * rng.normal(size=(n, ACT_DIM)), -1, 1).astype(np.float32)
    rewards = (1.0 - np.abs(actions - np.tanh(obs[:, :ACT_DIM])).mean(1)).astype(np.float32)
    next_obs = (0.9 * obs + 0.1 * rng.normal(size=obs.shape)).astype(np.float32)
    terminals = np.zeros(n, bool)
    return dict(observations=obs, actions=actions, rewards=rewards, next_observations=next_obs, terminals=terminals)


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


def test_policy_normalises_raw_observations_itself(tmp_path):
    """Observations rescaled and shifted (x -> 50 x + 10) train the same policy, which acts on the
    raw observations of its own dataset; the policy saves and loads with weights_only=True."""
    config = IQLConfig(hidden_dim=16, batch_size=32, num_updates=20, state_norm_eps=0.0)
    data = _toy_dataset(300)
    scaled = {**data, "observations": data["observations"] * 50.0 + 10.0}
    scaled["next_observations"] = data["next_observations"] * 50.0 + 10.0
    policy = train_iql(**data, config=config, progress=False).policy
    scaled_policy = train_iql(**scaled, config=config, progress=False).policy
    obs, scaled_obs = data["observations"][:64], scaled["observations"][:64]
    np.testing.assert_allclose(scaled_policy.act(scaled_obs), policy.act(obs), atol=1e-4)
    assert np.abs(scaled_policy.act(obs) - policy.act(obs)).max() > 0.01  # raw inputs really differ
    assert scaled_policy.act(scaled_obs[0]).shape == (ACT_DIM,)
    assert np.all(np.abs(scaled_policy.act(scaled_obs * 1e3)) <= 1.0)

    torch.save(scaled_policy.state_dict(), tmp_path / "policy.pt")
    restored = IQLPolicy.from_state_dict(torch.load(tmp_path / "policy.pt", weights_only=True))
    np.testing.assert_array_equal(restored.act(scaled_obs), scaled_policy.act(scaled_obs))
    with pytest.raises(ClarifyError, match="not an IQL policy"):
        IQLPolicy.from_state_dict({"obs_mean": torch.zeros(OBS_DIM)})


def test_a_live_policy_saves_only_the_actor():
    """The policy of a running learner views the stacked networks; its state holds the actor only."""
    learner = make_learner(OBS_DIM, ACT_DIM, IQLConfig(hidden_dim=32))
    state = IQLPolicy(learner.actor_layers(), torch.zeros(OBS_DIM), torch.ones(OBS_DIM)).state_dict()
    actor_size = (OBS_DIM + 1) * 32 + 33 * 32 + 33 * ACT_DIM + 2 * OBS_DIM
    assert sum(t.untyped_storage().nbytes() for t in state.values()) == 4 * actor_size


@pytest.mark.parametrize("implementation", ["fast", "reference"])
def test_implementations_run_through_train_iql(implementation):
    config = IQLConfig(hidden_dim=16, batch_size=32, num_updates=20, log_every=10)
    result = train_iql(**_toy_dataset(300), config=config, progress=False, implementation=implementation)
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


# ---- resuming ------------------------------------------------------------------------------------


_RESUME_CONFIG = IQLConfig(hidden_dim=32, batch_size=64, num_updates=40, eval_every=10, log_every=7, compile="never")


def _resume_run(implementation, **kwargs):
    data = _toy_dataset(500)
    probe = data["observations"][:8]
    states: list[dict] = []
    evals: list[int] = []
    result = train_iql(
        **data, config=kwargs.pop("config", _RESUME_CONFIG), seed=5, progress=False, implementation=implementation,
        evaluate=lambda act, step: float(act(probe).sum()),  # depends on every actor parameter
        on_eval=lambda step, score, losses: evals.append(step), on_checkpoint=states.append, **kwargs,
    )
    return result, states, evals


@pytest.mark.parametrize("implementation", ["fast", "reference"])
def test_a_resumed_run_equals_an_uninterrupted_one(tmp_path, implementation):
    full, states, evals = _resume_run(implementation)
    assert [s["step"] for s in states] == [10, 20, 30, 40] and evals == [10, 20, 30, 40]
    torch.save(states[1], tmp_path / "iql.pt")
    halfway = torch.load(tmp_path / "iql.pt", weights_only=True)  # plain tensors, dicts and lists only

    resumed, resumed_states, resumed_evals = _resume_run(implementation, resume=halfway)
    assert resumed_evals == [30, 40]  # evaluations before the resume point are not re-issued
    assert resumed.resumed_from == 20
    assert resumed.curve == full.curve and len(full.curve) == 4
    assert resumed.loss_history == full.loss_history and resumed.losses == full.losses
    assert_same_state(resumed.policy.state_dict(), full.policy.state_dict(), "policy")
    assert_same_state(resumed_states[-1], states[-1])  # networks, targets, optimisers, sampler, logs


def test_resuming_a_finished_run_trains_nothing_and_other_runs_are_refused():
    full, states, _ = _resume_run("fast")
    again, _, evals = _resume_run("fast", resume=states[-1])
    assert evals == [] and again.curve == full.curve
    assert_same_state(again.policy.state_dict(), full.policy.state_dict())
    other_config = IQLConfig(**{**_RESUME_CONFIG.__dict__, "beta": 1.0})
    with pytest.raises(ClarifyError, match="iql.beta"):
        _resume_run("fast", resume=states[0], config=other_config)
    with pytest.raises(ClarifyError, match="implementation"):
        _resume_run("reference", resume=states[0])
    with pytest.raises(ClarifyError, match="unknown IQL implementation 'stacked'; use 'fast' or 'reference'"):
        _resume_run("stacked")
    with pytest.raises(ClarifyError, match="not an IQL checkpoint"):
        _resume_run("fast", resume={"step": 10})
