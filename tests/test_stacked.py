"""StackedMLP: its autograd forward against nn.Linear, its init, and the hand-written ManualPass
against autograd (gradcheck in float64, equality in float32, closeness in bf16)."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from clarify.nets.stacked import ManualPass, StackedMLP

# Four slots over three stacks: stacks 0-2 on the first input, stack 1 again on a second input;
# slots 1 and 2 (stacks 1 and 2) are differentiated. This is the shape of IQL's use (six networks,
# the value network also on s', four trained) at a size gradcheck can afford.
SLOTS, GROUPS, TRAINED = (0, 1, 2, 1), (3, 1), slice(1, 3)


def _with_ones(x: torch.Tensor) -> torch.Tensor:
    return torch.cat([x, torch.ones(len(x), 1, dtype=x.dtype)], 1)


def _linear_mlp(mlp: StackedMLP, stack: int) -> nn.Sequential:
    """Stack ``stack`` of ``mlp`` as an ordinary nn.Sequential of nn.Linear and ReLU."""
    modules: list[nn.Module] = []
    for i, layer in enumerate(mlp.layers):
        linear = nn.Linear(layer.shape[2] - 1, layer.shape[1], dtype=layer.dtype)
        linear.weight.data = layer[stack, :, :-1].detach().clone()
        linear.bias.data = layer[stack, :, -1].detach().clone()
        last_activation = nn.Tanh() if mlp.output == "tanh" else nn.Identity()
        modules += [linear, nn.ReLU() if i < len(mlp.layers) - 1 else last_activation]
    return nn.Sequential(*modules)


@pytest.mark.parametrize("output", ["identity", "tanh"])
def test_forward_equals_independent_linear_mlps(output):
    mlp = StackedMLP(3, [5, 8, 8, 2], output, generator=torch.Generator().manual_seed(0))
    shared, per_slot = torch.randn(6, 5), torch.randn(4, 6, 5)
    out_shared, out_slots = mlp(shared), mlp(per_slot, stacks=SLOTS)
    assert out_shared.shape == (3, 6, 2) and out_slots.shape == (4, 6, 2)
    for k in range(3):
        torch.testing.assert_close(out_shared[k], _linear_mlp(mlp, k)(shared))
    for slot, stack in enumerate(SLOTS):
        torch.testing.assert_close(out_slots[slot], _linear_mlp(mlp, stack)(per_slot[slot]))


def test_init_is_nn_linear_default_drawn_from_the_generator():
    global_state = torch.get_rng_state()
    a = StackedMLP(4, [64, 300, 200], generator=torch.Generator().manual_seed(1))
    b = StackedMLP(4, [64, 300, 200], generator=torch.Generator().manual_seed(1))
    c = StackedMLP(4, [64, 300, 200], generator=torch.Generator().manual_seed(2))
    assert torch.equal(torch.get_rng_state(), global_state)  # the global RNG is not read
    assert all(torch.equal(x, y) for x, y in zip(a.layers, b.layers))
    assert not torch.equal(a.layers[0], c.layers[0])
    assert not torch.equal(a.layers[0][0], a.layers[0][1])  # stacks are independent draws
    for layer, fan_in in zip(a.layers, (64, 300)):
        bound = 1 / math.sqrt(fan_in)
        for values in (layer[:, :, :-1], layer[:, :, -1]):  # weights and biases: U(-bound, bound)
            assert values.abs().max() <= bound
            assert values.abs().max() > 0.95 * bound
            assert values.std().item() == pytest.approx(bound / math.sqrt(3), rel=0.1)
            assert abs(values.mean().item()) < 0.1 * bound


def test_autograd_forward_passes_gradcheck():
    mlp = StackedMLP(3, [3, 4, 4, 2], "tanh", generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    x = torch.randn(4, 5, 3, dtype=torch.float64, requires_grad=True)
    layers = tuple(layer.detach().clone().requires_grad_() for layer in mlp.layers)

    def forward(x, *layers):
        params = {f"layers.{i}": layer for i, layer in enumerate(layers)}
        return torch.func.functional_call(mlp, params, (x,), {"stacks": SLOTS})

    assert torch.autograd.gradcheck(forward, (x, *layers))


class _ManualFunction(torch.autograd.Function):
    """A ManualPass as an autograd function of the parameters (outputs of the trained slots), so
    that gradcheck can compare its hand-written backward with finite differences."""

    @staticmethod
    def forward(ctx, manual, mlp, grads, inputs, *layers):
        ctx.manual, ctx.mlp, ctx.grads, ctx.inputs = manual, mlp, grads, inputs
        ctx.save_for_backward(*layers)
        return _ManualFunction.run(mlp, manual, inputs, layers)[TRAINED].clone()

    @staticmethod
    def run(mlp, manual, inputs, layers):
        with torch.no_grad():
            for parameter, layer in zip(mlp.layers, layers):
                parameter.copy_(layer)
        return manual.forward(inputs)

    @staticmethod
    def backward(ctx, grad_outputs):
        # gradcheck's last forward ran on perturbed parameters: recompute the activations first
        _ManualFunction.run(ctx.mlp, ctx.manual, ctx.inputs, ctx.saved_tensors)
        for grad in ctx.grads:
            grad.zero_()
        ctx.manual.backward(grad_outputs.contiguous())
        return (None, None, None, None, *(grad.clone() for grad in ctx.grads))


def _manual(dims, dtype=torch.float64, matmul_dtype=None, seed=0):
    mlp = StackedMLP(3, dims, generator=torch.Generator().manual_seed(seed), dtype=dtype)
    grads = [torch.zeros_like(layer) for layer in mlp.layers]
    manual = ManualPass(mlp, grads, slot_stacks=SLOTS, group_sizes=GROUPS, trained=TRAINED, matmul_dtype=matmul_dtype)
    g = torch.Generator().manual_seed(seed + 1)
    inputs = [_with_ones(torch.randn(5, dims[0], generator=g, dtype=dtype)) for _ in GROUPS]
    return mlp, grads, manual, inputs


@pytest.mark.parametrize("dims", [[3, 4, 2], [3, 4, 4, 2], [3, 4, 4, 4, 2]], ids=["1-hidden", "2-hidden", "3-hidden"])
def test_manual_backward_passes_gradcheck(dims):
    mlp, grads, manual, inputs = _manual(dims)
    layers = tuple(layer.detach().clone().requires_grad_() for layer in mlp.layers)
    assert torch.autograd.gradcheck(lambda *ls: _ManualFunction.apply(manual, mlp, grads, inputs, *ls), layers)


def _autograd_reference(mlp, inputs, grad_outputs):
    """Outputs [K, out, B] of every slot and the autograd gradients of sum(outputs[TRAINED] * grad_outputs)."""
    per_slot = torch.stack([inputs[0][:, :-1]] * GROUPS[0] + [inputs[1][:, :-1]] * GROUPS[1])
    mlp.zero_grad()
    outputs = mlp(per_slot, stacks=SLOTS).transpose(1, 2)
    (outputs[TRAINED] * grad_outputs).sum().backward()
    return outputs.detach(), [layer.grad.clone() for layer in mlp.layers]


@pytest.mark.parametrize("dims", [[6, 16, 3], [6, 16, 16, 3], [6, 16, 16, 16, 3]])
def test_manual_pass_equals_autograd_and_touches_only_trained_stacks(dims):
    mlp, grads, manual, inputs = _manual(dims, dtype=torch.float32)
    grad_outputs = torch.randn(2, dims[-1], 5, generator=torch.Generator().manual_seed(9))
    for step in range(2):  # the second step sees parameters updated in place after the first
        expected_outputs, expected_grads = _autograd_reference(mlp, inputs, grad_outputs)
        for grad in grads:
            grad.fill_(float("nan"))
        outputs = manual.forward(inputs)
        torch.testing.assert_close(outputs, expected_outputs)
        manual.backward(grad_outputs)
        for grad, expected in zip(grads, expected_grads):
            torch.testing.assert_close(grad[1:3], expected[1:3])
            assert grad[0].isnan().all()  # stack 0 is not trained: its gradient buffer is left alone
        with torch.no_grad():
            for layer in mlp.layers:
                layer.mul_(0.9).add_(0.01)


def test_manual_pass_in_bf16_points_the_same_way():
    mlp, grads, manual, inputs = _manual([6, 64, 64, 3], dtype=torch.float32, matmul_dtype=torch.bfloat16)
    grad_outputs = torch.randn(2, 3, 5, generator=torch.Generator().manual_seed(9))
    expected_outputs, expected_grads = _autograd_reference(mlp, inputs, grad_outputs)
    outputs = manual.forward(inputs)
    assert outputs.dtype == torch.float32 and grads[0].dtype == torch.float32
    torch.testing.assert_close(outputs, expected_outputs, rtol=0.05, atol=0.05)
    manual.backward(grad_outputs)
    for grad, expected in zip(grads, expected_grads):
        cosine = torch.nn.functional.cosine_similarity(grad[1:3].flatten(), expected[1:3].flatten(), dim=0)
        assert cosine > 0.99


@pytest.mark.parametrize(
    "slots, groups, trained",
    [
        ((0, 1, 2, 1), (3, 1), slice(2, 4)),  # trained slots in two input groups
        ((0, 2, 1, 1), (3, 1), slice(0, 1)),  # a group evaluating non-consecutive stacks
        ((0, 1, 2, 1), (2, 1), slice(0, 1)),  # groups that do not cover the slots
        ((0, 1, 2, 3), (4,), slice(0, 1)),  # a stack that does not exist
    ],
)
def test_manual_pass_refuses_layouts_it_cannot_run(slots, groups, trained):
    mlp = StackedMLP(3, [3, 4, 2], generator=torch.Generator().manual_seed(0))
    grads = [torch.zeros_like(p) for p in mlp.layers]
    with pytest.raises(ValueError, match="ManualPass"):
        ManualPass(mlp, grads, slot_stacks=slots, group_sizes=groups, trained=trained)


def test_manual_pass_trains_slots_spanning_input_groups():
    """Trained slots across input groups (as ``SeedsIQL`` has them: every seed's networks on its
    own batch): each group's share of the first-layer gradient reads that group's input."""
    slots, groups, trained = (0, 1, 2, 3, 2), (2, 2, 1), slice(1, 4)  # trained: stack 1 of group 0, 2-3 of group 1
    mlp = StackedMLP(4, [6, 16, 16, 3], generator=torch.Generator().manual_seed(0))
    grads = [torch.full_like(layer, float("nan")) for layer in mlp.layers]
    manual = ManualPass(mlp, grads, slot_stacks=slots, group_sizes=groups, trained=trained)
    g = torch.Generator().manual_seed(1)
    inputs = [_with_ones(torch.randn(5, 6, generator=g)) for _ in groups]
    grad_outputs = torch.randn(3, 3, 5, generator=g)
    per_slot = torch.stack([inputs[0][:, :-1]] * 2 + [inputs[1][:, :-1]] * 2 + [inputs[2][:, :-1]])
    outputs = mlp(per_slot, stacks=slots).transpose(1, 2)
    (outputs[trained] * grad_outputs).sum().backward()
    torch.testing.assert_close(manual.forward(inputs), outputs.detach())
    manual.backward(grad_outputs)
    for grad, layer in zip(grads, mlp.layers):
        torch.testing.assert_close(grad[1:4], layer.grad[1:4])
        assert grad[0].isnan().all()  # stack 0 is not trained
