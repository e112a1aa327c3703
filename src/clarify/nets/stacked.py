"""Stacked MLPs: S independent ReLU MLPs of one shape, evaluated as one batched network.

Layer i of all S stacks is one parameter ``layers[i]`` of shape [S, out_i, in_i + 1]: the stacked
weights with each bias as the last column. A StackedMLP is differentiated one of two ways:

* by autograd: ``StackedMLP.forward`` (batch-major, one ``baddbmm`` per layer). The reward
  ensemble (``clarify.reward.ensemble.EnsembleMLP``) trains so.
* by hand: ``ManualPass``, a forward and a hand-written backward with no autograd, for hot loops
  that run many small steps (``clarify.policy.iql.FastIQL``). A ReLU MLP's gradients are a few
  matmuls; tests/test_stacked.py checks them with ``torch.autograd.gradcheck`` in float64.
"""

from __future__ import annotations

import itertools
import math
from typing import Literal, Sequence

import torch
import torch.nn.functional as F
from torch import nn

OutputActivation = Literal["identity", "tanh"]
HiddenActivation = Literal["relu", "leaky_relu"]


class StackedMLP(nn.Module):
    """``n_stacks`` MLPs ``dims[0] -> dims[1] -> ... -> dims[-1]`` with independent weights.

    The hidden layers have a ReLU or, with ``hidden="leaky_relu"`` (``forward`` only, not
    ``ManualPass``), PyTorch's default LeakyReLU (slope 0.01); the output layer has no activation
    (``output="identity"``) or a tanh. Weights and biases start at nn.Linear's default,
    U(-1/sqrt(fan_in), 1/sqrt(fan_in)), drawn from ``generator`` layer by layer (the weights of all
    stacks as [S, in, out], then the biases as [S, 1, out]).
    """

    def __init__(
        self,
        n_stacks: int,
        dims: Sequence[int],
        output: OutputActivation = "identity",
        *,
        hidden: HiddenActivation = "relu",
        generator: torch.Generator | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ):
        super().__init__()
        if n_stacks < 1 or len(dims) < 2 or min(dims) < 1:
            raise ValueError(f"StackedMLP needs n_stacks >= 1 and >= 2 positive dims, got {n_stacks}, {list(dims)}")
        if output not in ("identity", "tanh"):
            raise ValueError(f"unknown output activation {output!r}")
        if hidden not in ("relu", "leaky_relu"):
            raise ValueError(f"unknown hidden activation {hidden!r}")
        self.n_stacks, self.dims, self.output, self.hidden = n_stacks, tuple(dims), output, hidden
        self.layers = nn.ParameterList(
            nn.Parameter(torch.empty(n_stacks, fan_out, fan_in + 1, device=device, dtype=dtype))
            for fan_in, fan_out in zip(dims[:-1], dims[1:])
        )
        self.reset_parameters(generator)

    @torch.no_grad()
    def reset_parameters(self, generator: torch.Generator | None = None) -> None:
        """nn.Linear's default init for every stack and layer, drawn from ``generator``."""
        for layer in self.layers:
            n, fan_out, fan_in = layer.shape[0], layer.shape[1], layer.shape[2] - 1
            bound = 1.0 / math.sqrt(fan_in)
            draw = dict(generator=generator, dtype=layer.dtype, device=generator.device if generator else layer.device)
            weight = (torch.rand(n, fan_in, fan_out, **draw) * 2 - 1) * bound
            bias = (torch.rand(n, 1, fan_out, **draw) * 2 - 1) * bound
            layer[:, :, :-1] = weight.transpose(1, 2)
            layer[:, :, -1] = bias[:, 0]

    def weight(self, i: int) -> torch.Tensor:
        """Layer ``i``'s weights as [S, in, out] (a differentiable view of the parameter)."""
        return self.layers[i][:, :, :-1].transpose(1, 2)

    def bias(self, i: int) -> torch.Tensor:
        """Layer ``i``'s biases as [S, 1, out] (a differentiable view of the parameter)."""
        return self.layers[i][:, :, -1:].transpose(1, 2)

    def forward(self, x: torch.Tensor, stacks: Sequence[int] | torch.Tensor | None = None) -> torch.Tensor:
        """Batch-major forward for autograd: ``x`` [N, in] (read by every slot) or [K, N, in] -> [K, N, out].

        Slot k evaluates stack ``stacks[k]`` (default: every stack once, in order).
        """
        index = None if stacks is None else torch.as_tensor(stacks, dtype=torch.long, device=self.layers[0].device)
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.n_stacks if index is None else len(index), -1, -1)
        last = len(self.layers) - 1
        for i in range(len(self.layers)):
            weight, bias = self.weight(i), self.bias(i)
            if index is not None:
                weight, bias = weight[index], bias[index]
            x = torch.baddbmm(bias, x, weight)
            if i < last:
                x = F.relu(x) if self.hidden == "relu" else F.leaky_relu(x)
            elif self.output == "tanh":
                x = torch.tanh(x)
        return x


def relu_backward(grad: torch.Tensor, activation: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """Gradient through a ReLU into ``out``: ``grad`` where ``activation > 0``, else 0 (``activation``
    may be the ReLU's input or its output)."""
    return torch.ops.aten.threshold_backward.grad_input(grad, activation, 0, grad_input=out)


def _runs(slot_stacks: Sequence[int]) -> list[tuple[int, int, int]]:
    """(first slot, end slot, first stack) of each maximal run of slots evaluating consecutive stacks."""
    runs: list[tuple[int, int, int]] = []
    for slot, stack in enumerate(slot_stacks):
        if runs and stack == runs[-1][2] + slot - runs[-1][0]:
            runs[-1] = (runs[-1][0], slot + 1, runs[-1][2])
        else:
            runs.append((slot, slot + 1, stack))
    return runs


class _Workspace:
    """Per-step buffers of ``ManualPass`` for one batch size B, allocated once (fresh large CPU
    allocations cost page faults at every step), and the views it uses. Activations are
    feature-major, [slot, features (+ a row of ones), batch], so each matmul operand is contiguous
    or a plain transpose and each layer's weight gradient includes its bias column."""

    def __init__(self, plan: ManualPass, B: int):
        K, T, H, L = plan.n_slots, plan.n_trained, plan.width, plan.n_hidden
        low, full, device, trained = plan.low, plan.full, plan.device, plan.trained

        def with_ones_row(dtype: torch.dtype) -> torch.Tensor:
            t = torch.empty(K, H + 1, B, dtype=dtype, device=device)
            t[:, H] = 1.0
            return t

        self.batch_size = B
        self.pre = torch.empty(K, H, B, dtype=low, device=device)  # the current hidden layer's pre-activations
        self.hidden = [with_ones_row(low) for _ in range(L - 1)]  # ReLU outputs below the last hidden layer
        self.last = with_ones_row(full)  # ReLU output of the last hidden layer, in the output layer's dtype
        self.outputs = torch.empty(K, plan.out_dim, B, dtype=full, device=device)
        self.grad_last = torch.empty(T, H + 1, B, dtype=full, device=device)  # d loss / d last, trained slots
        self.grad_z = torch.empty(T, H, B, dtype=low, device=device)  # d loss / d pre-activations
        self.grad_h = torch.empty(T, H + 1, B, dtype=low, device=device)  # d loss / d a hidden layer's output

        self.pre_groups = [self.pre[g].view(-1, B) for g in plan.groups]  # layer 0 output of each input group
        self.pre_trained = self.pre[trained]
        self.hidden_relu = [h[:, :H] for h in self.hidden]
        self.hidden_trained_t = [h[trained].transpose(1, 2) for h in self.hidden]
        self.hidden_trained_relu = [h[trained, :H] for h in self.hidden]
        self.last_relu = self.last[:, :H]
        self.last_trained_t = self.last[trained].transpose(1, 2)
        self.grad_last_relu, self.grad_h_relu = self.grad_last[:, :H], self.grad_h[:, :H]
        self.grad_z_parts_flat = [self.grad_z[part].view(-1, B) for _, part in plan.trained_parts]


class ManualPass:
    """The forward and hand-written backward of a ``StackedMLP``, without autograd.

    The pass evaluates K *slots*: slot k runs stack ``slot_stacks[k]``, so a stack can be evaluated
    on two inputs (IQL's value network on s and on s'). Consecutive slots form *input groups*
    (``group_sizes``) that read one first-layer input each; a group's slots must evaluate
    consecutive stacks, so its first layer is one matmul. Only the ``trained`` slots (consecutive,
    evaluating consecutive stacks) are differentiated: ``backward`` writes the weight gradients of
    their stacks (bias columns included) into ``grads`` (tensors shaped like ``mlp.layers``) and
    leaves the other stacks' gradients alone. The trained slots may span several input groups
    (``clarify.policy.iql_seeds``: every seed's networks on its own batch); their first-layer
    gradient is then one matmul per group.

    Every hidden layer has the same width. Hidden layers run in ``matmul_dtype`` (bf16 with fp32
    accumulation, say); the output layer, its input and the gradients written to ``grads`` stay in
    the parameters' dtype. Matmul operands are copies of the parameters refreshed at each
    ``forward`` (where the dtype or the slot layout requires), so the parameters may be updated in
    place between steps. Inputs carry a trailing column of ones (the first layer's bias).
    """

    def __init__(
        self,
        mlp: StackedMLP,
        grads: Sequence[torch.Tensor],
        *,
        slot_stacks: Sequence[int],
        group_sizes: Sequence[int],
        trained: slice,
        matmul_dtype: torch.dtype | None = None,
    ):
        if mlp.hidden != "relu":
            raise ValueError(f"ManualPass: its backward is a ReLU's, the MLP's hidden layers are {mlp.hidden}")
        layers = [layer.detach() for layer in mlp.layers]
        slot_stacks = list(slot_stacks)
        bounds = [0, *itertools.accumulate(group_sizes)]
        self.groups = [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:])]
        trained_stacks = slot_stacks[trained]
        if (
            len(layers) < 2
            or len(set(mlp.dims[1:-1])) != 1
            or bounds[-1] != len(slot_stacks)
            or not all(0 <= s < mlp.n_stacks for s in slot_stacks)
            or any(len(_runs(slot_stacks[g])) != 1 for g in self.groups)
            or len(_runs(trained_stacks)) != 1
        ):
            raise ValueError(
                f"ManualPass: needs >= 1 hidden layer of equal widths (dims {mlp.dims}), input groups "
                f"{list(group_sizes)} of consecutive stacks for slots {slot_stacks}, trained slots {trained} "
                "evaluating consecutive stacks"
            )
        self.full, self.device = layers[0].dtype, layers[0].device
        self.low = low = self.full if matmul_dtype is None else matmul_dtype
        self.n_slots, self.n_hidden = len(slot_stacks), len(layers) - 1
        self.width, self.out_dim = mlp.dims[1], mlp.dims[-1]
        self.trained, self.n_trained = trained, len(trained_stacks)
        # (input group, its trained slots counted from trained.start) of each group holding trained slots
        self.trained_parts = [
            (i, slice(max(g.start, trained.start) - trained.start, min(g.stop, trained.stop) - trained.start))
            for i, g in enumerate(self.groups)
            if max(g.start, trained.start) < min(g.stop, trained.stop)
        ]
        stacks = slice(trained_stacks[0], trained_stacks[-1] + 1)  # the trained slots' stacks
        L = self.n_hidden

        # Matmul operands. The first layer is indexed by stack (an input group reads a run of
        # consecutive stacks: one mm); deeper layers and the output layer by slot (one bmm over all
        # slots). Where neither the dtype nor the layout differs, an operand is the parameter itself.
        self._copy_dst: list[torch.Tensor] = []
        self._copy_src: list[torch.Tensor] = []
        first = layers[0] if low == self.full else self._operand(layers[0], low)
        first_stacks = [slice(slot_stacks[g.start], slot_stacks[g.start] + g.stop - g.start) for g in self.groups]
        self._first_groups = [first[run].reshape(-1, first.shape[-1]) for run in first_stacks]
        per_stack = slot_stacks == list(range(mlp.n_stacks))  # slot k evaluates stack k: no re-layout
        self._hidden = [
            layer if per_stack and low == self.full else self._operand(layer, low, slot_stacks) for layer in layers[1:L]
        ]
        self._output = layers[L] if per_stack else self._operand(layers[L], self.full, slot_stacks)

        # Backward views: the trained slots' operands (transposed) and where their gradients go. In
        # a low matmul dtype, hidden-layer weight gradients land in low buffers copied at the end.
        self._hidden_trained_t = [w[trained].transpose(1, 2) for w in self._hidden]
        self._output_trained_t = layers[L][stacks].transpose(1, 2)
        self._grad_output = grads[L][stacks]
        hidden_grads = [g[stacks] for g in grads[:L]]
        self._mm_grads = hidden_grads if low == self.full else [torch.empty_like(g, dtype=low) for g in hidden_grads]
        self._grad_copy = (hidden_grads, self._mm_grads)
        first_width = layers[0].shape[-1]
        self._first_grads_flat = [self._mm_grads[0][part].view(-1, first_width) for _, part in self.trained_parts]
        self._workspace: _Workspace | None = None
        self._inputs: list[torch.Tensor] | None = None

    def _operand(self, layer: torch.Tensor, dtype: torch.dtype, slot_stacks: list[int] | None = None) -> torch.Tensor:
        """A buffer refreshed from ``layer`` at every forward: per stack, or per slot (``slot_stacks``)."""
        if slot_stacks is None:
            operand = torch.empty_like(layer, dtype=dtype)
            self._copy_dst.append(operand)
            self._copy_src.append(layer)
            return operand
        operand = torch.empty(len(slot_stacks), *layer.shape[1:], dtype=dtype, device=layer.device)
        for start, stop, stack in _runs(slot_stacks):
            self._copy_dst.append(operand[start:stop])
            self._copy_src.append(layer[stack : stack + stop - start])
        return operand

    def forward(self, inputs: Sequence[torch.Tensor]) -> torch.Tensor:
        """Outputs [K, out, B] (before ``mlp.output``'s activation) of every slot; ``inputs`` holds each
        input group's [B, in + 1] batch. The result is a buffer reused by the next call."""
        B, L = inputs[0].shape[0], self.n_hidden
        ws = self._workspace
        if ws is None or ws.batch_size != B:
            ws = self._workspace = _Workspace(self, B)
        if self._copy_dst:
            torch._foreach_copy_(self._copy_dst, self._copy_src)
        inputs = self._inputs = [x.to(self.low) for x in inputs]

        for weight, x, out in zip(self._first_groups, inputs, ws.pre_groups):
            torch.mm(weight, x.t(), out=out)
        for i in range(1, L):
            torch.clamp_min(ws.pre, 0, out=ws.hidden_relu[i - 1])
            torch.bmm(self._hidden[i - 1], ws.hidden[i - 1], out=ws.pre)
        if self.low == self.full:
            torch.clamp_min(ws.pre, 0, out=ws.last_relu)
        else:
            ws.last_relu.copy_(ws.pre).relu_()
        torch.bmm(self._output, ws.last, out=ws.outputs)
        return ws.outputs

    def backward(self, grad_outputs: torch.Tensor) -> None:
        """Weight gradients of the trained stacks for d loss / d outputs of the trained slots
        (``grad_outputs`` [T, out, B], of the last ``forward``), written into ``grads``."""
        ws, L = self._workspace, self.n_hidden
        assert ws is not None and self._inputs is not None, "ManualPass.backward before forward"
        torch.bmm(grad_outputs, ws.last_trained_t, out=self._grad_output)
        torch.bmm(self._output_trained_t, grad_outputs, out=ws.grad_last)
        grad_z = relu_backward(ws.grad_last_relu, ws.pre_trained, out=ws.grad_z)  # full in, matmul dtype out
        for i in range(L - 1, 0, -1):
            torch.bmm(grad_z, ws.hidden_trained_t[i - 1], out=self._mm_grads[i])
            # The full transpose (bias column included) is a plain view; its last row is unused.
            torch.bmm(self._hidden_trained_t[i - 1], grad_z, out=ws.grad_h)
            grad_z = relu_backward(ws.grad_h_relu, ws.hidden_trained_relu[i - 1], out=ws.grad_z)
        for grad_z_flat, (group, _), out in zip(ws.grad_z_parts_flat, self.trained_parts, self._first_grads_flat):
            torch.mm(grad_z_flat, self._inputs[group], out=out)
        if self.low != self.full:
            torch._foreach_copy_(*self._grad_copy)
