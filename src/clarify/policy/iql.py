"""Implicit Q-Learning (Kostrikov et al., 2022), CORL-style, with a fast fused update.

IQL learns three things from a fixed dataset of transitions (s, a, r, s', done):

* a value function V(s), by expectile regression towards the target critic min(Q1', Q2')(s, a);
* twin critics Q1, Q2, by regression towards r + gamma (1 - done) V(s');
* a policy, by advantage-weighted regression (AWR): behaviour cloning weighted by
  exp(beta (Q'(s, a) - V(s))), clamped at 100.

``train_iql`` is the entry point. This module holds two implementations of the same update:

``ReferenceIQL``
    The conventional one, a port of CORL's ``algorithms/offline/iql.py``: one ``nn.Module`` per
    network, three Adam optimisers, autograd in eager mode. It is the specification; the tests and
    ``benchmarks/iql_throughput.py`` compare the fast one against it.

``FastIQL``
    What ``train_iql`` uses: the same step, computed with far fewer and larger operations.

    1. One forward pass gives all three losses. This is exactly CORL's order, not an
       approximation: its V step reads the target critic, its Q step reads V(s') computed *before*
       the V step, and its actor reads the advantage from that same pre-update V, so no loss sees
       a network updated earlier in the same step.
    2. The six networks (target Q1, Q2, Q1, Q2, V, actor) are stacked: each hidden layer of all
       six is one [6, H, in + 1] tensor and one matmul. V and the actor read [s, a] too, through
       first-layer weights on the action columns that are zero and stay zero (their gradient is
       masked), so they compute exactly V(s) and pi(s); a seventh matmul slot evaluates V on s'.
       Each layer's bias is its weight's last column and activations carry a row of ones, so
       weight gradients include the bias gradients. Activations are feature-major
       ([slot, feature, batch]) so no matmul operand needs a hidden copy.
    3. The backward pass is written by hand (a ReLU MLP's gradients are a few matmuls), without
       autograd; the tests check it against autograd on the reference.
    4. The losses and their gradients w.r.t. the network outputs are one small pure function
       (``iql_head_losses``), compiled with ``torch.compile`` for long runs (``IQLConfig.compile``).
    5. The update runs under ``torch.inference_mode``; per-step buffers are allocated once (on CPU,
       fresh large allocations cost page faults at every step); Adam is the fused kernel called once
       per parameter group (CORL's three optimisers; critic and value share a call when their
       learning rates are equal); the Polyak update is one ``_foreach_lerp_``.
    6. On CPUs with native bf16 dot products (AVX-512-BF16 or AMX-BF16, detected at run time) the
       hidden-layer matmuls run in bf16 with fp32 accumulation; master weights, output layers,
       losses, gradients handed to Adam and Adam stay fp32 (``IQLConfig.matmul_precision``). On
       CUDA and other CPUs everything is fp32.

The only differences from CORL are numerical: summation order, bf16 rounding in the hidden
layers where it is enabled, and the actor's cosine learning-rate schedule in closed form.
States are normalised by the dataset mean and std (eps 1e-3), as in CORL and the CLARIFY code.
Rewards arrive already scaled by the caller. There is no special terminal handling: the
dataset's ``terminals`` mask the bootstrap, and they are all False on Metaworld.
"""

from __future__ import annotations

import copy
import functools
import math
import time
import warnings
from dataclasses import asdict, dataclass, field
from typing import Callable, Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from clarify.errors import ClarifyError
from clarify.configs import IQLConfig

LOG_STD_MIN = -20.0
"""Lower clamp of the Gaussian actor's log standard deviation (CORL)."""
LOG_STD_MAX = 2.0
"""Upper clamp of the Gaussian actor's log standard deviation (CORL)."""


# ----------------------------------------------------------------------------------------------
# The losses as small pure functions: CORL's (used by the reference), and the fast path's kernel.
# ----------------------------------------------------------------------------------------------


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """Asymmetric L2 of the value step: mean(|tau - 1[diff < 0]| * diff^2), diff = Q'(s,a) - V(s)."""
    weight = torch.abs(expectile - (diff < 0).float())
    return torch.mean(weight * diff**2)


def twin_q_loss(q1: torch.Tensor, q2: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean of the two critics' MSE to the TD target r + gamma (1 - done) V(s')."""
    return (F.mse_loss(q1, target) + F.mse_loss(q2, target)) / 2


def advantage_weights(advantage: torch.Tensor, beta: float, max_weight: float) -> torch.Tensor:
    """AWR weights exp(beta * A), clamped above at ``max_weight`` (no gradient flows through A)."""
    return torch.exp(beta * advantage.detach()).clamp(max=max_weight)


def gaussian_bc_loss(mean: torch.Tensor, log_std: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Per-sample negative log-likelihood of ``actions`` under N(mean, exp(clamped log_std))."""
    std = torch.exp(log_std.clamp(LOG_STD_MIN, LOG_STD_MAX))
    return -torch.distributions.Normal(mean, std).log_prob(actions).sum(-1)


def deterministic_bc_loss(mean: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Per-sample squared error of a deterministic actor."""
    return torch.sum((mean - actions) ** 2, dim=-1)


def awr_actor_loss(weights: torch.Tensor, bc_losses: torch.Tensor) -> torch.Tensor:
    """Advantage-weighted behaviour cloning: mean(weights * bc_losses)."""
    return torch.mean(weights * bc_losses)


LOSS_NAMES = ("value_loss", "q_loss", "actor_loss")
"""Order of the losses in the tensor each ``update`` returns."""


def iql_head_losses(
    heads: torch.Tensor,
    rewards: torch.Tensor,
    not_done: torch.Tensor,
    actions: torch.Tensor,
    log_std: torch.Tensor | None,
    *,
    expectile: float,
    beta: float,
    discount: float,
    exp_adv_max: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """The three IQL losses from the networks' outputs, with their gradients w.r.t. those outputs.

    ``heads`` [7, A, B] holds, per slot of ``FastIQL``, the output layer's values for a batch of B:
    target Q1, target Q2, Q1, Q2, V(s) (row 0 each), the actor's pre-tanh mean (A rows) and V(s')
    (row 0). ``actions`` is [A, B]; ``log_std`` [A] is the Gaussian actor's (None: deterministic).
    Returns (value_loss, q_loss, actor_loss), the gradient [4, A, B] w.r.t. the heads of Q1, Q2,
    V and the actor (zero rows beyond the first for the scalar heads), and d actor_loss / d log_std.
    The losses are exactly ``expectile_loss``, ``twin_q_loss`` and ``awr_actor_loss``.
    """
    B = heads.shape[-1]
    q, v, next_v = heads[:4, 0], heads[4, 0], heads[6, 0]
    mean = torch.tanh(heads[5])

    advantage = torch.minimum(q[0], q[1]) - v  # Q'(s, a) - V(s)
    expectile_weight = torch.where(advantage < 0, 1.0 - expectile, expectile)
    value_loss = torch.mean(expectile_weight * advantage.square())
    grad_v = expectile_weight * advantage * (-2.0 / B)

    q_error = q[2:4] - (rewards + discount * not_done * next_v)  # [2, B]
    q_loss = q_error.square().mean()  # = (MSE(q1) + MSE(q2)) / 2
    grad_q = q_error / B

    weights = torch.exp(beta * advantage).clamp(max=exp_adv_max)  # no gradient flows into A
    diff = mean - actions
    if log_std is not None:
        clamped = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        inv_var = torch.exp(-2.0 * clamped).unsqueeze(1)
        z2 = diff.square() * inv_var  # ((a - mean) / std)^2
        nll = 0.5 * z2.sum(0) + clamped.sum() + 0.5 * mean.shape[0] * math.log(2 * math.pi)
        actor_loss = torch.mean(weights * nll)
        grad_mean = diff * inv_var * (weights / B)
        # d/d log_std_j = mean_b w_b (1 - z2_jb); no gradient where the clamp is active
        grad_log_std = (weights.sum() - (z2 * weights).sum(1)) / B * (clamped == log_std)
    else:
        actor_loss = torch.mean(weights * diff.square().sum(0))
        grad_mean = diff * (weights * (2.0 / B))
        grad_log_std = None
    grad_actor = grad_mean * (1.0 - mean.square())  # through the tanh

    scalar_grads = torch.stack([grad_q[0], grad_q[1], grad_v]).unsqueeze(1)  # [3, 1, B]
    scalar_grads = F.pad(scalar_grads, (0, 0, 0, heads.shape[1] - 1))  # rows 1: of scalar heads: 0
    grad_heads = torch.cat([scalar_grads, grad_actor.unsqueeze(0)])
    return torch.stack([value_loss, q_loss, actor_loss]), grad_heads, grad_log_std


def state_normalizer(observations: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """Dataset mean and std + eps per state dimension (CORL's ``compute_mean_std``)."""
    observations = np.asarray(observations, dtype=np.float64)
    return observations.mean(0).astype(np.float32), (observations.std(0) + eps).astype(np.float32)


def bf16_matmul_is_native() -> bool:
    """Whether this CPU has native bf16 dot products (AVX-512-BF16 or AMX-BF16) usable by oneDNN."""
    try:
        capability = torch.backends.cpu.get_cpu_capability()  # "AVX512", "AVX2", ...
        flags = torch._C._cpu._get_cpu_capability()  # per-feature dict, e.g. {"avx512_bf16": True}
        return (
            torch.backends.mkldnn.is_available()
            and capability.startswith("AVX512")
            and bool(flags.get("avx512_bf16") or flags.get("amx_bf16"))
        )
    except (AttributeError, RuntimeError):  # an older or unusual build: stay in fp32
        return False


def resolve_matmul_dtype(precision: str, device: torch.device | str) -> torch.dtype:
    """The hidden-layer matmul dtype of ``FastIQL`` for ``IQLConfig.matmul_precision``."""
    device = torch.device(device)
    if precision == "float32":
        return torch.float32
    if precision == "bfloat16":
        return torch.bfloat16
    return torch.bfloat16 if device.type == "cpu" and bf16_matmul_is_native() else torch.float32


def pack_transitions(
    observations: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor, next_observations: torch.Tensor, terminals: torch.Tensor
) -> torch.Tensor:
    """One float32 row per transition, [s, a, 1, s', a, 1, r, 1 - terminal]: a batch is one gather.

    ``FastIQL`` reads [s, a, 1] and [s', a, 1] as matmul operands: the 1 carries each first
    layer's bias, and the action next to s' meets only the value network's zero action weights.
    """
    n = len(observations)
    ones = torch.ones(n, 1, dtype=torch.float32, device=observations.device)
    columns = [observations, actions, ones, next_observations, actions, ones, rewards.reshape(n, 1), 1.0 - terminals.reshape(n, 1).float()]
    return torch.cat([c.float() for c in columns], 1)


def unpack_transitions(batch: torch.Tensor, obs_dim: int, act_dim: int) -> tuple[torch.Tensor, ...]:
    """Views ([s, a, 1], [s', a, 1], r, 1 - terminal) of a packed batch."""
    width = obs_dim + act_dim + 1
    return batch[:, :width], batch[:, width : 2 * width], batch[:, 2 * width], batch[:, 2 * width + 1]


# ----------------------------------------------------------------------------------------------
# Reference implementation: CORL's networks and update, eager PyTorch.
# ----------------------------------------------------------------------------------------------


def _mlp(dims: list[int], output_activation: type[nn.Module] | None = None) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(dims) - 2):
        layers += [nn.Linear(dims[i], dims[i + 1]), nn.ReLU()]
    layers.append(nn.Linear(dims[-2], dims[-1]))
    if output_activation is not None:
        layers.append(output_activation())
    return nn.Sequential(*layers)


class TwinQ(nn.Module):
    """Two critics Q(s, a) with identical shapes (CORL's ``TwinQ``)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden_dim: int = 256, n_hidden: int = 2):
        super().__init__()
        dims = [obs_dim + act_dim, *([hidden_dim] * n_hidden), 1]
        self.q1, self.q2 = _mlp(dims), _mlp(dims)

    def both(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        sa = torch.cat([obs, actions], 1)
        return self.q1(sa).squeeze(-1), self.q2(sa).squeeze(-1)

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return torch.min(*self.both(obs, actions))


class ValueFunction(nn.Module):
    """V(s) (CORL's ``ValueFunction``)."""

    def __init__(self, obs_dim: int, hidden_dim: int = 256, n_hidden: int = 2):
        super().__init__()
        self.v = _mlp([obs_dim, *([hidden_dim] * n_hidden), 1])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.v(obs).squeeze(-1)


class Actor(nn.Module):
    """CORL's ``GaussianPolicy`` (``gaussian``) or ``DeterministicPolicy`` (``deterministic``).

    ``forward`` returns the tanh mean; the Gaussian one also owns a state-independent log std.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden_dim: int = 256, n_hidden: int = 2, kind: str = "gaussian"):
        super().__init__()
        self.kind = kind
        self.net = _mlp([obs_dim, *([hidden_dim] * n_hidden), act_dim], output_activation=nn.Tanh)
        self.log_std = nn.Parameter(torch.zeros(act_dim)) if kind == "gaussian" else None

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)

    def bc_loss(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        mean = self(obs)
        if self.log_std is not None:
            return gaussian_bc_loss(mean, self.log_std, actions)
        return deterministic_bc_loss(mean, actions)


class ReferenceIQL:
    """The conventional IQL update of CORL: three modules, three Adam optimisers, autograd.

    ``update`` takes a packed batch of normalised transitions (``pack_transitions``) and returns
    (value_loss, q_loss, actor_loss); ``update_tensors`` is CORL's ``train`` on separate tensors.
    """

    def __init__(self, obs_dim: int, act_dim: int, config: IQLConfig, *, device: str | torch.device = "cpu", seed: int = 0):
        self.config = config
        self.device = torch.device(device)
        with torch.random.fork_rng(devices=[]):  # seeded nn.Linear init; the global CPU RNG is restored
            torch.default_generator.manual_seed(seed)
            self.qf = TwinQ(obs_dim, act_dim, config.hidden_dim, config.n_hidden).to(self.device)
            self.vf = ValueFunction(obs_dim, config.hidden_dim, config.n_hidden).to(self.device)
            self.actor = Actor(obs_dim, act_dim, config.hidden_dim, config.n_hidden, config.actor).to(self.device)
        self.q_target = copy.deepcopy(self.qf).requires_grad_(False)
        self.q_optimizer = torch.optim.Adam(self.qf.parameters(), lr=config.critic_lr)
        self.v_optimizer = torch.optim.Adam(self.vf.parameters(), lr=config.value_lr)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr)
        self.actor_lr_schedule = (
            torch.optim.lr_scheduler.CosineAnnealingLR(self.actor_optimizer, max(config.num_updates, 1))
            if config.actor_lr_schedule == "cosine"
            else None
        )
        self.obs_dim, self.act_dim = obs_dim, act_dim

    def update(self, batch: torch.Tensor) -> torch.Tensor:
        x, x_next, rewards, not_done = unpack_transitions(batch, self.obs_dim, self.act_dim)
        obs, actions, next_obs = x[:, : self.obs_dim], x[:, self.obs_dim : self.obs_dim + self.act_dim], x_next[:, : self.obs_dim]
        return self.update_tensors(obs, actions, rewards, next_obs, 1.0 - not_done)

    def update_tensors(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        rewards: torch.Tensor,
        next_obs: torch.Tensor,
        dones: torch.Tensor,
    ) -> torch.Tensor:
        cfg = self.config
        with torch.no_grad():
            next_v = self.vf(next_obs)

        # Value step: expectile regression towards the target critic.
        with torch.no_grad():
            target_q = self.q_target(obs, actions)
        advantage = target_q - self.vf(obs)
        value_loss = expectile_loss(advantage, cfg.expectile)
        self.v_optimizer.zero_grad()
        value_loss.backward()
        self.v_optimizer.step()

        # Critic step: TD regression towards r + gamma (1 - done) V(s'), then Polyak targets.
        targets = rewards + (1.0 - dones) * cfg.discount * next_v
        q1, q2 = self.qf.both(obs, actions)
        q_loss = twin_q_loss(q1, q2, targets)
        self.q_optimizer.zero_grad()
        q_loss.backward()
        self.q_optimizer.step()
        with torch.no_grad():
            for target_param, param in zip(self.q_target.parameters(), self.qf.parameters()):
                target_param.copy_((1 - cfg.target_update_rate) * target_param + cfg.target_update_rate * param)

        # Actor step: advantage-weighted behaviour cloning.
        weights = advantage_weights(advantage, cfg.beta, cfg.exp_adv_max)
        actor_loss = awr_actor_loss(weights, self.actor.bc_loss(obs, actions))
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        self.actor_optimizer.step()
        if self.actor_lr_schedule is not None:
            self.actor_lr_schedule.step()
        return torch.stack([value_loss, q_loss, actor_loss]).detach()

    def actor_layers(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The actor's layers as (weight [out, in], bias), views of the live parameters."""
        return [(m.weight.detach(), m.bias.detach()) for m in self.actor.net if isinstance(m, nn.Linear)]


# ----------------------------------------------------------------------------------------------
# Fast implementation: one stacked network, one forward, hand-written backward, fused Adam.
# ----------------------------------------------------------------------------------------------

SLOTS = ("q1_target", "q2_target", "q1", "q2", "value", "actor")
"""The six networks of ``FastIQL``, stacked in this order. Every slot reads x = [s, a, 1]; the
value and actor slots have all-zero first-layer weights on the action columns (kept at zero by
masking their gradient), so they compute exactly V(s) and pi(s). A seventh matmul slot evaluates
the value network on s' (a copy of its hidden weights in the matmul operands)."""
TRAINED = slice(2, 6)
"""The slots Adam updates: q1, q2, value, actor (the targets move only by Polyak averaging)."""
VALUE, ACTOR, NEXT_VALUE = 4, 5, 6


def _relu_backward(grad: torch.Tensor, activation: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """Gradient through a ReLU: ``grad`` where ``activation > 0``, else 0 (``activation`` may be
    the ReLU's input or its output)."""
    return torch.ops.aten.threshold_backward.grad_input(grad, activation, 0, grad_input=out)


class _CompiledOrEager:
    """``torch.compile(fn)``, falling back to ``fn`` with a warning if compilation fails (no C++
    compiler or Triton, an unsupported build)."""

    def __init__(self, fn: Callable):
        self.fn, self.compiled = fn, torch.compile(fn, dynamic=False)

    def __call__(self, *args, **kwargs):
        if self.compiled is not None:
            try:
                return self.compiled(*args, **kwargs)
            except Exception as error:  # noqa: BLE001 - any compiler failure: run eagerly instead
                warnings.warn(f"torch.compile failed, running the IQL losses eagerly: {error!r:.300}", stacklevel=2)
                self.compiled = None
        return self.fn(*args, **kwargs)


class _FusedAdam:
    """Adam with torch.optim.Adam's defaults (betas 0.9/0.999, eps 1e-8, no weight decay) over fixed
    groups of tensors, one fused kernel call per group.

    ``torch.optim.Adam(fused=True)`` runs the same kernel, but its per-step Python bookkeeping
    (grouping, state lookup, a step counter per tensor) costs more than the kernel at this size.
    Where the fused kernel is missing (old torch on CPU) this falls back to ``torch.optim.Adam``.
    """

    def __init__(self, groups: list[dict], device: torch.device):
        """``groups``: dicts with ``params``, ``grads`` (lists of same-shaped tensors) and ``lr``."""
        self.groups = groups
        for group in groups:
            group["exp_avgs"] = [torch.zeros_like(t) for t in group["params"]]
            group["exp_avg_sqs"] = [torch.zeros_like(t) for t in group["params"]]
        self.step_count = torch.zeros((), dtype=torch.float32, device=device)
        self._fallback: torch.optim.Adam | None = None
        if not self._fused_kernel_available(device):
            for group in groups:
                for param, grad in zip(group["params"], group["grads"]):
                    param.grad = grad
            self._fallback = torch.optim.Adam([{"params": g["params"], "lr": g["lr"]} for g in groups])

    @staticmethod
    def _fused_kernel_available(device: torch.device) -> bool:
        probe = [torch.zeros(1, device=device) for _ in range(4)]
        try:
            torch._fused_adam_(
                [probe[0]], [probe[1]], [probe[2]], [probe[3]], [], [torch.ones((), device=device)],
                lr=0.0, beta1=0.9, beta2=0.999, weight_decay=0.0, eps=1e-8, amsgrad=False, maximize=False,
            )
            return True
        except (AttributeError, RuntimeError, NotImplementedError):
            return False

    def step(self) -> None:
        if self._fallback is not None:
            for group, torch_group in zip(self.groups, self._fallback.param_groups):
                torch_group["lr"] = group["lr"]
            self._fallback.step()
            return
        self.step_count += 1
        for group in self.groups:
            params = group["params"]
            torch._fused_adam_(
                params, group["grads"], group["exp_avgs"], group["exp_avg_sqs"], [], [self.step_count] * len(params),
                lr=group["lr"], beta1=0.9, beta2=0.999, weight_decay=0.0, eps=1e-8, amsgrad=False, maximize=False,
            )


class _Workspace:
    """Per-step buffers for one batch size B, allocated once (fresh large CPU allocations cost page
    faults on every step), with the views ``compute_gradients`` uses. Activations are feature-major:
    [slot, features (+ a row of ones), batch]; slots are ``SLOTS`` plus V on s' (slot 6)."""

    def __init__(self, H: int, A: int, B: int, L: int, dtype: torch.dtype, device: torch.device):
        def with_ones_row(dtype: torch.dtype) -> torch.Tensor:
            t = torch.empty(7, H + 1, B, dtype=dtype, device=device)
            t[:, H] = 1.0
            return t

        self.batch_size = B
        self.pre = torch.empty(7, H, B, dtype=dtype, device=device)  # current layer's pre-activations
        self.hidden = [with_ones_row(dtype) for _ in range(L - 1)]  # ReLU outputs below the last layer
        self.last = with_ones_row(torch.float32)  # fp32 ReLU output of the last hidden layer
        self.heads = torch.empty(7, A, B, device=device)  # head outputs (Q and V use row 0)
        self.grad_last = torch.empty(4, H + 1, B, device=device)  # fp32 d loss / d last, trained slots
        self.grad_z = torch.empty(4, H, B, dtype=dtype, device=device)  # d loss / d pre-activations
        self.grad_h = torch.empty(4, H + 1, B, dtype=dtype, device=device)  # d loss / d a hidden output

        self.pre_six = self.pre[:NEXT_VALUE].view(-1, B)  # layer 0 output of the six slots on x
        self.pre_next_value, self.pre_trained = self.pre[NEXT_VALUE], self.pre[TRAINED]
        self.hidden_relu = [h[:, :H] for h in self.hidden]
        self.hidden_trained_t = [h[TRAINED].transpose(1, 2) for h in self.hidden]
        self.hidden_trained_relu = [h[TRAINED, :H] for h in self.hidden]
        self.last_relu = self.last[:, :H]
        self.last_trained_t = self.last[TRAINED].transpose(1, 2)
        self.grad_last_relu, self.grad_h_relu = self.grad_last[:, :H], self.grad_h[:, :H]
        self.grad_z_flat = self.grad_z.view(-1, B)


class FastIQL:
    """The IQL step of ``ReferenceIQL``, computed on one stacked network with a manual backward.

    Parameters live in one flat fp32 buffer (``self.flat``; gradients in ``self.grad_flat``)
    with named views. Every layer keeps its bias as the last column of its weight and every
    activation carries a row of ones, so a layer is one matmul and its weight gradient includes
    the bias gradient:

    * ``w{i}`` [6, H, in + 1] - hidden layer i of every slot in ``SLOTS`` (in = D + A, then H);
    * ``heads`` [6, A, H + 1] - the output layers; the critic and value heads use row 0 only
      (rows 1: are zero and get zero gradient);
    * ``log_std`` [A] - the Gaussian actor's state-independent log standard deviation.

    Activations are feature-major, so every matmul operand is contiguous or a plain transpose,
    and a hidden layer of all seven slots (with V on s') is one ``bmm``. Hidden layers run in
    ``matmul_dtype``; their operands are copies of the fp32 weights refreshed at each step (bf16
    where chosen), and in bf16 their weight gradients come back in one copy. Heads, losses, the
    gradients handed to Adam and Adam itself are fp32. ``update`` takes a packed batch
    (``pack_transitions``) and returns the three losses.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        config: IQLConfig,
        *,
        device: str | torch.device = "cpu",
        generator: torch.Generator | None = None,
    ):
        self.config = config
        self.obs_dim, self.act_dim = D, A = obs_dim, act_dim
        self.device = torch.device(device)
        self.matmul_dtype = low = resolve_matmul_dtype(config.matmul_precision, self.device)
        H, L, n = config.hidden_dim, config.n_hidden, len(SLOTS)
        self._hidden = [f"w{i}" for i in range(L)]

        # Parameters and gradients: named views of two flat fp32 buffers.
        in_dims = [D + A + 1] + [H + 1] * (L - 1)
        shapes = {f"w{i}": (n, H, in_dims[i]) for i in range(L)}
        shapes.update({"heads": (n, A, H + 1), "log_std": (A,)})
        self.flat, self.params = _flat_views(shapes, self.device)
        self.grad_flat, self.grads = _flat_views(shapes, self.device)
        self._init_parameters(generator)

        # The matmul operands, refreshed from the parameters at every step: layer 0 of the six
        # slots (in the matmul dtype), deeper layers and heads of seven (slot 6 repeats the value
        # network, for V(s')). In fp32, layer 0 reads the parameters themselves.
        operand_shapes = {f"w{i}": (n if i == 0 else n + 1, H, in_dims[i]) for i in range(L)}
        if low == torch.float32:
            deeper = {k: shape for k, shape in operand_shapes.items() if k != "w0"}
            self._mm = {"w0": self.params["w0"], **_flat_views(deeper, self.device)[1]}
            self._refresh_dst, self._refresh_src = [], []
        else:
            self._mm = _flat_views(operand_shapes, self.device, low)[1]
            self._refresh_dst, self._refresh_src = [self._mm["w0"]], [self.params["w0"]]
        self._heads_mm = torch.empty(n + 1, A, H + 1, device=self.device)
        for k, operand in [(k, self._mm[k]) for k in self._hidden[1:]] + [("heads", self._heads_mm)]:
            self._refresh_dst += [operand[:n], operand[NEXT_VALUE]]
            self._refresh_src += [self.params[k], self.params[k][VALUE]]
        # Where the hidden layers' weight gradients are written: the fp32 gradients, or bf16
        # buffers copied into them in one call.
        if low == torch.float32:
            self._mm_grads = {k: self.grads[k][TRAINED] for k in self._hidden}
        else:
            self._mm_grads = {k: torch.empty_like(self._mm[k][TRAINED]) for k in self._hidden}
        self._grad_copy = ([self.grads[k][TRAINED] for k in self._hidden], [self._mm_grads[k] for k in self._hidden])
        self._workspace: _Workspace | None = None
        # Views used at every step.
        self._w0_six, self._w0_value = self._mm["w0"].view(-1, D + A + 1), self._mm["w0"][VALUE]
        self._w_trained_t = {k: self._mm[k][TRAINED].transpose(1, 2) for k in self._hidden}
        self._dw0 = self._mm_grads["w0"].view(-1, D + A + 1)
        self._heads_trained_t = self.params["heads"][TRAINED].transpose(1, 2)
        self._grad_heads_trained = self.grads["heads"][TRAINED]
        self._action_columns = self.grads["w0"][VALUE : ACTOR + 1, :, D : D + A]

        # The losses and their output gradients: one pure function, compiled for long runs.
        losses = functools.partial(
            iql_head_losses,
            expectile=config.expectile, beta=config.beta, discount=config.discount, exp_adv_max=config.exp_adv_max,
        )
        compile_losses = config.compile == "always" or (config.compile == "auto" and config.num_updates >= 10_000)
        self._head_losses = _CompiledOrEager(losses) if compile_losses else losses

        # Adam over the trained slots: CORL's three optimisers as groups of one fused Adam (the
        # critic and value groups share a kernel call when their learning rates are equal).
        trained = self._hidden + ["heads"]
        critic = [(k, slice(2, 4)) for k in trained]
        value = [(k, VALUE) for k in trained]
        actor = [(k, ACTOR) for k in trained] + ([("log_std", slice(None))] if config.actor == "gaussian" else [])
        if config.critic_lr == config.value_lr:
            group_views = [(critic + value, config.critic_lr), (actor, config.actor_lr)]
        else:
            group_views = [(critic, config.critic_lr), (value, config.value_lr), (actor, config.actor_lr)]
        groups = [
            {"params": [self.params[k][i] for k, i in views], "grads": [self.grads[k][i] for k, i in views], "lr": lr}
            for views, lr in group_views
        ]
        self.optimizer = _FusedAdam(groups, self.device)
        self._actor_group = groups[-1]
        self._targets = [self.params[k][0:2] for k in trained]  # Polyak: targets <- online critics
        self._sources = [self.params[k][2:4] for k in trained]
        self.num_updates = 0

    # -- construction helpers ------------------------------------------------------------------

    def _init_parameters(self, generator: torch.Generator | None) -> None:
        """nn.Linear's default init U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weights and biases,
        drawn from ``generator``; targets start as copies, log std at 0, and the value/actor
        weights on the action columns at 0."""
        D, A, H, p = self.obs_dim, self.act_dim, self.config.hidden_dim, self.params

        def linear(out_features: int, in_features: int) -> torch.Tensor:
            """[out, in + 1]: the weight and bias column of one nn.Linear."""
            u = torch.rand((out_features, in_features + 1), generator=generator, device=self.device)
            return (u * 2 - 1) / math.sqrt(in_features)

        for k in range(TRAINED.start, TRAINED.stop):
            for i in range(self.config.n_hidden):
                fan_in = H if i > 0 else (D + A if SLOTS[k] in ("q1", "q2") else D)
                layer = linear(H, fan_in)
                p[f"w{i}"][k, :, :fan_in] = layer[:, :-1]
                p[f"w{i}"][k, :, -1] = layer[:, -1]
            rows = A if k == ACTOR else 1
            p["heads"][k, :rows] = linear(rows, H)
        for name in self._hidden + ["heads"]:
            p[name][0:2] = p[name][2:4]

    def load_reference(self, reference: ReferenceIQL) -> None:
        """Copy the weights of a ``ReferenceIQL`` (for tests and learning-equivalence checks)."""
        nets = [reference.q_target.q1, reference.q_target.q2, reference.qf.q1, reference.qf.q2, reference.vf.v, reference.actor.net]
        with torch.no_grad():
            self.params["heads"].zero_()
            for k, net in enumerate(nets):
                linears = [m for m in net if isinstance(m, nn.Linear)]
                layers = [self.params[f"w{i}"][k] for i in range(len(linears) - 1)]
                layers.append(self.params["heads"][k, : linears[-1].out_features])
                for layer, linear in zip(layers, linears):
                    layer.zero_()
                    layer[:, : linear.in_features] = linear.weight
                    layer[:, -1] = linear.bias
            if reference.actor.log_std is not None:
                self.params["log_std"].copy_(reference.actor.log_std)

    # -- the update ----------------------------------------------------------------------------

    @torch.inference_mode()  # no autograd here: skipping its dispatch bookkeeping saves ~2 us per op
    def update(self, batch: torch.Tensor) -> torch.Tensor:
        """One IQL step on a packed batch; returns (value_loss, q_loss, actor_loss), detached."""
        cfg = self.config
        losses = self.compute_gradients(batch)
        self.optimizer.step()
        torch._foreach_lerp_(self._targets, self._sources, cfg.target_update_rate)
        self.num_updates += 1
        if cfg.actor_lr_schedule == "cosine":  # CosineAnnealingLR's closed form with eta_min = 0
            progress = min(self.num_updates, cfg.num_updates) / max(cfg.num_updates, 1)
            self._actor_group["lr"] = cfg.actor_lr * 0.5 * (1.0 + math.cos(math.pi * progress))
        return losses

    @torch.inference_mode()
    def compute_gradients(self, batch: torch.Tensor) -> torch.Tensor:
        """Forward pass, the three losses, and their gradients written into ``self.grads``."""
        cfg, p, g, mm = self.config, self.params, self.grads, self._mm
        D, A, L, B = self.obs_dim, self.act_dim, cfg.n_hidden, batch.shape[0]
        f32, low = torch.float32, self.matmul_dtype
        ws = self._workspace
        if ws is None or ws.batch_size != B:
            ws = self._workspace = _Workspace(cfg.hidden_dim, A, B, L, low, self.device)
        torch._foreach_copy_(self._refresh_dst, self._refresh_src)  # the matmul operands follow the weights
        x, x_next, rewards, not_done = unpack_transitions(batch, D, A)  # [s, a, 1], [s', a, 1]
        x_mm, x_next_mm = x.to(low), x_next.to(low)

        # ---- forward: the six slots on x and V on x_next, one matmul per layer
        torch.mm(self._w0_six, x_mm.t(), out=ws.pre_six)
        torch.mm(self._w0_value, x_next_mm.t(), out=ws.pre_next_value)
        for i in range(1, L):
            torch.clamp_min(ws.pre, 0, out=ws.hidden_relu[i - 1])
            torch.bmm(mm[f"w{i}"], ws.hidden[i - 1], out=ws.pre)
        if low == f32:
            torch.clamp_min(ws.pre, 0, out=ws.last_relu)
        else:
            ws.last_relu.copy_(ws.pre).relu_()
        torch.bmm(self._heads_mm, ws.last, out=ws.heads)  # [7, A, B]

        # ---- the three losses and their gradients w.r.t. the head outputs (fp32)
        log_std = p["log_std"] if cfg.actor == "gaussian" else None
        losses, grad_heads, grad_log_std = self._head_losses(ws.heads, rewards, not_done, x[:, D : D + A].t(), log_std)
        if grad_log_std is not None:
            g["log_std"].copy_(grad_log_std)

        # ---- backward: heads (fp32; weight gradients include the bias column), then hidden layers
        torch.bmm(grad_heads, ws.last_trained_t, out=self._grad_heads_trained)
        torch.bmm(self._heads_trained_t, grad_heads, out=ws.grad_last)
        grad_z = _relu_backward(ws.grad_last_relu, ws.pre_trained, out=ws.grad_z)  # fp32 in, matmul dtype out
        for i in range(L - 1, 0, -1):
            torch.bmm(grad_z, ws.hidden_trained_t[i - 1], out=self._mm_grads[f"w{i}"])
            # The full transpose (bias column included) is a plain view; its last row is unused.
            torch.bmm(self._w_trained_t[f"w{i}"], grad_z, out=ws.grad_h)
            grad_z = _relu_backward(ws.grad_h_relu, ws.hidden_trained_relu[i - 1], out=ws.grad_z)
        torch.mm(ws.grad_z_flat, x_mm, out=self._dw0)
        if low != f32:
            torch._foreach_copy_(*self._grad_copy)
        self._action_columns.zero_()  # V and the actor do not see the action
        return losses

    # -- the actor, for acting -----------------------------------------------------------------

    def actor_layers(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The actor's layers as (weight [out, in], bias), fp32 views of the live parameters."""
        p, D = self.params, self.obs_dim
        layers = [(p["w0"][ACTOR, :, :D], p["w0"][ACTOR, :, -1])]
        layers += [(p[f"w{i}"][ACTOR, :, :-1], p[f"w{i}"][ACTOR, :, -1]) for i in range(1, self.config.n_hidden)]
        return layers + [(p["heads"][ACTOR, :, :-1], p["heads"][ACTOR, :, -1])]


def _flat_views(
    shapes: dict[str, tuple[int, ...]], device: torch.device, dtype: torch.dtype = torch.float32
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """One flat zero buffer and a named, contiguous view into it per shape (in order)."""
    sizes = [math.prod(s) for s in shapes.values()]
    flat = torch.zeros(sum(sizes), device=device, dtype=dtype)
    views, offset = {}, 0
    for (name, shape), size in zip(shapes.items(), sizes):
        views[name] = flat[offset : offset + size].view(shape)
        offset += size
    return flat, views


# ----------------------------------------------------------------------------------------------
# The trained policy, and the training loop.
# ----------------------------------------------------------------------------------------------


class IQLPolicy:
    """The deterministic IQL actor on raw observations: a = clip(tanh(MLP((s - mean) / std)), -1, 1).

    ``act`` takes a batch [N, obs_dim] (or one observation [obs_dim]) as a numpy array and returns
    float32 actions of the same leading shape. Normalisation happens inside.
    """

    def __init__(self, layers: list[tuple[torch.Tensor, torch.Tensor]], obs_mean: torch.Tensor, obs_std: torch.Tensor):
        self.layers = layers
        self.obs_mean, self.obs_std = obs_mean, obs_std
        self.device = obs_mean.device

    @torch.no_grad()
    def act(self, observations: np.ndarray) -> np.ndarray:
        obs = torch.as_tensor(np.asarray(observations, dtype=np.float32), device=self.device)
        single = obs.dim() == 1
        h = (obs.reshape(-1, obs.shape[-1]) - self.obs_mean) / self.obs_std
        for i, (weight, bias) in enumerate(self.layers):
            h = torch.addmm(bias, h, weight.t())
            h = h.relu_() if i < len(self.layers) - 1 else h.tanh_()
        actions = h.clamp_(-1.0, 1.0).cpu().numpy()
        return actions[0] if single else actions

    __call__ = act

    def snapshot(self, device: str | torch.device = "cpu") -> IQLPolicy:
        """A copy that no longer follows training (on ``device``)."""
        layers = [(w.detach().to(device, torch.float32, copy=True), b.detach().to(device, torch.float32, copy=True)) for w, b in self.layers]
        return IQLPolicy(layers, self.obs_mean.to(device, copy=True), self.obs_std.to(device, copy=True))

    def state_dict(self) -> dict[str, torch.Tensor]:
        state = {"obs_mean": self.obs_mean.cpu(), "obs_std": self.obs_std.cpu()}
        for i, (weight, bias) in enumerate(self.layers):
            state[f"layer{i}.weight"], state[f"layer{i}.bias"] = weight.detach().cpu(), bias.detach().cpu()
        return state

    @classmethod
    def from_state_dict(cls, state: dict[str, torch.Tensor], device: str | torch.device = "cpu") -> IQLPolicy:
        n_layers = sum(1 for k in state if k.endswith(".weight"))
        layers = [(state[f"layer{i}.weight"].to(device), state[f"layer{i}.bias"].to(device)) for i in range(n_layers)]
        return cls(layers, state["obs_mean"].to(device), state["obs_std"].to(device))


class TransitionSampler:
    """Uniform minibatches (with replacement, as CORL) of packed transitions, from a seeded generator."""

    def __init__(self, transitions: torch.Tensor, batch_size: int, generator: torch.Generator):
        self.transitions, self.batch_size, self.generator = transitions, batch_size, generator

    def sample(self) -> torch.Tensor:
        idx = torch.randint(len(self.transitions), (self.batch_size,), generator=self.generator, device=self.transitions.device)
        return self.transitions.index_select(0, idx)


Implementation = Literal["fast", "reference"]


def make_learner(
    obs_dim: int,
    act_dim: int,
    config: IQLConfig,
    *,
    implementation: Implementation = "fast",
    device: str | torch.device = "cpu",
    seed: int = 0,
) -> FastIQL | ReferenceIQL:
    """The IQL learner ``train_iql`` uses (``fast``), or the plain CORL one (``reference``)."""
    if implementation == "fast":
        generator = torch.Generator(device=torch.device(device)).manual_seed(seed)
        return FastIQL(obs_dim, act_dim, config, device=device, generator=generator)
    if implementation == "reference":
        return ReferenceIQL(obs_dim, act_dim, config, device=device, seed=seed)
    raise ClarifyError(f"unknown IQL implementation {implementation!r}; use 'fast' or 'reference'")


@dataclass
class IQLResult:
    """What ``train_iql`` returns."""

    policy: IQLPolicy
    """The final deterministic actor on raw observations (a CPU snapshot)."""
    curve: list[tuple[int, float]]
    """(update, score) of every evaluation, in order."""
    losses: dict[str, float]
    """The three losses averaged over the last ``log_every`` updates."""
    loss_history: list[tuple[int, dict[str, float]]] = field(default_factory=list)
    """(update, losses averaged over the preceding ``log_every`` updates)."""
    updates_per_s: float = float("nan")
    """Training throughput, evaluation time excluded (a one-off ``torch.compile`` included)."""
    train_time_s: float = 0.0
    eval_time_s: float = 0.0
    matmul_dtype: str = "float32"
    """Hidden-layer matmul precision the learner ran with."""


def train_iql(
    observations: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    next_observations: np.ndarray,
    terminals: np.ndarray,
    config: IQLConfig | None = None,
    *,
    device: str | torch.device = "cpu",
    seed: int = 0,
    evaluate: Callable[[Callable[[np.ndarray], np.ndarray], int], float] | None = None,
    on_eval: Callable[[int, float, dict[str, float]], None] | None = None,
    progress: bool = True,
    implementation: Implementation = "fast",
) -> IQLResult:
    """Train IQL on a fixed dataset (rewards already scaled by the caller).

    ``evaluate(policy_fn, step) -> score`` is called every ``config.eval_every`` updates and after
    the last one, with ``policy_fn`` acting on raw observation batches; ``on_eval(step, score,
    losses)`` is told each result. ``implementation="reference"`` runs the plain CORL update
    instead of the fast one (same interface; for checks and benchmarks).
    """
    config = config or IQLConfig()
    device = torch.device(device)
    obs, act, rew, next_obs, term = _validate(observations, actions, rewards, next_observations, terminals)
    obs_dim, act_dim = obs.shape[1], act.shape[1]
    if config.normalize_states:
        mean, std = state_normalizer(obs, config.state_norm_eps)
    else:
        mean, std = np.zeros(obs_dim, np.float32), np.ones(obs_dim, np.float32)
    as_tensor = lambda a: torch.as_tensor(a, dtype=torch.float32, device=device)  # noqa: E731
    obs_mean, obs_std = as_tensor(mean), as_tensor(std)
    transitions = pack_transitions(
        (as_tensor(obs) - obs_mean) / obs_std, as_tensor(act), as_tensor(rew), (as_tensor(next_obs) - obs_mean) / obs_std, as_tensor(term)
    )

    learner = make_learner(obs_dim, act_dim, config, implementation=implementation, device=device, seed=seed)
    sampler = TransitionSampler(transitions, config.batch_size, torch.Generator(device=device).manual_seed(seed + 1))
    policy = IQLPolicy(learner.actor_layers(), obs_mean, obs_std)

    bar = _progress_bar(config.num_updates, progress)
    curve: list[tuple[int, float]] = []
    history: list[tuple[int, dict[str, float]]] = []
    loss_sum, loss_count = torch.zeros(3, device=device), 0
    last_losses = dict.fromkeys(LOSS_NAMES, float("nan"))
    train_time = eval_time = 0.0
    tick = time.perf_counter()
    for step in range(1, config.num_updates + 1):
        loss_sum += learner.update(sampler.sample())
        loss_count += 1
        is_last = step == config.num_updates
        if step % config.log_every == 0 or is_last:
            last_losses = dict(zip(LOSS_NAMES, (loss_sum / loss_count).tolist()))
            history.append((step, last_losses))
            loss_sum.zero_()
            loss_count = 0
            if bar is not None:
                bar.set_postfix({k.removesuffix("_loss"): f"{v:.3g}" for k, v in last_losses.items()}, refresh=False)
        if bar is not None:
            bar.update(1)
        if step % config.eval_every == 0 or is_last:
            score = None
            if evaluate is not None:
                _synchronize(device)
                now = time.perf_counter()
                train_time += now - tick
                score = float(evaluate(policy.act, step))
                curve.append((step, score))
                if on_eval is not None:
                    on_eval(step, score, last_losses)
                tick = time.perf_counter()
                eval_time += tick - now
            if bar is None and progress:  # not a terminal: plain log lines
                line = f"iql update {step}/{config.num_updates}" + ("" if score is None else f" score {score:.4g}")
                print(line + "".join(f" {k} {v:.4g}" for k, v in last_losses.items()), flush=True)
    _synchronize(device)
    train_time += time.perf_counter() - tick
    if bar is not None:
        bar.close()
    return IQLResult(
        policy=policy.snapshot("cpu"),
        curve=curve,
        losses=last_losses,
        loss_history=history,
        updates_per_s=config.num_updates / train_time if train_time > 0 else float("nan"),
        train_time_s=train_time,
        eval_time_s=eval_time,
        matmul_dtype=str(getattr(learner, "matmul_dtype", torch.float32)).removeprefix("torch."),
    )


def _validate(observations, actions, rewards, next_observations, terminals) -> tuple[np.ndarray, ...]:
    arrays = {
        "observations": np.asarray(observations),
        "actions": np.asarray(actions),
        "rewards": np.asarray(rewards),
        "next_observations": np.asarray(next_observations),
        "terminals": np.asarray(terminals),
    }
    n = len(arrays["observations"])
    if n == 0 or arrays["observations"].ndim != 2 or arrays["actions"].ndim != 2:
        raise ClarifyError("train_iql: observations and actions must be non-empty 2-D arrays")
    if arrays["next_observations"].shape != arrays["observations"].shape:
        raise ClarifyError(
            f"train_iql: next_observations {arrays['next_observations'].shape} != observations {arrays['observations'].shape}"
        )
    for name, array in arrays.items():
        if len(array) != n:
            raise ClarifyError(f"train_iql: {name} has {len(array)} rows, observations has {n}")
        if name in ("rewards", "terminals") and array.reshape(n, -1).shape[1] != 1:
            raise ClarifyError(f"train_iql: {name} must hold one value per transition, got shape {array.shape}")
        if name != "terminals" and not np.all(np.isfinite(array)):
            raise ClarifyError(f"train_iql: {name} contains NaN or infinite values")
    return (
        arrays["observations"],
        arrays["actions"],
        arrays["rewards"].reshape(n),
        arrays["next_observations"],
        arrays["terminals"].reshape(n).astype(np.float32),
    )


def _progress_bar(total: int, progress: bool):
    import sys

    if not progress or not sys.stderr.isatty():
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="iql", unit="upd", mininterval=1.0)


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
