"""Implicit Q-Learning (Kostrikov et al., 2022), CORL-style, with a fast fused update.

IQL learns three things from a fixed dataset of transitions (s, a, r, s', done):

* a value function V(s), by expectile regression towards the target critic min(Q1', Q2')(s, a);
* twin critics Q1, Q2, by regression towards r + gamma (1 - done) V(s');
* a policy, by advantage-weighted regression (AWR): behaviour cloning weighted by
  exp(beta (Q'(s, a) - V(s))), clamped at 100.

``train_iql`` is the entry point (and resumes from the states it hands to ``on_checkpoint``).
The losses are written once, forward only: the pure functions below, composed by ``iql_losses``.
Two implementations run the same update:

``ReferenceIQL``
    The specification: a port of CORL's ``algorithms/offline/iql.py``, read top to bottom. One
    ``nn.Module`` per network, three ``torch.optim.Adam`` optimisers, CORL's three sequential
    steps (value, critics and Polyak targets, actor) by autograd in eager mode.

``FastIQL``
    What ``train_iql`` runs. tests/test_iql.py holds it to ReferenceIQL: from the same initial
    weights on the same batches, the same losses, gradients and parameters after several updates.

    1. One forward pass gives all three losses. This is exactly CORL's order, not an
       approximation: its V step reads the target critic, its Q step reads V(s') computed *before*
       the V step, and its actor reads the advantage from that same pre-update V, so no loss sees
       a network updated earlier in the same step.
    2. The six networks (target Q1, Q2, Q1, Q2, V, actor) are one ``clarify.nets.StackedMLP``:
       each hidden layer is one [6, H, in + 1] tensor and one matmul. V and the actor read [s, a]
       too, through first-layer weights on the action columns that are zero and stay zero (their
       gradient is masked), so they compute exactly V(s) and pi(s); a seventh matmul slot
       evaluates V on s'.
    3. The networks' forward and backward are ``clarify.nets.stacked.ManualPass`` (hand-written, no
       autograd; gradcheck'd in tests/test_stacked.py). The gradients of the losses w.r.t. the
       network outputs come from ``torch.func.grad_and_value`` of ``iql_losses``, compiled with
       ``torch.compile`` for long runs (``IQLConfig.compile``): no loss gradient is derived by
       hand, and a new IQL-family loss is an edit of ``iql_losses`` alone.
    4. The update runs under ``torch.inference_mode``; per-step buffers are allocated once (on CPU,
       fresh large allocations cost page faults at every step); Adam is
       ``torch.optim.Adam(fused=True)`` with CORL's three optimisers as its parameter groups
       (critic and value share a group when their learning rates are equal); the Polyak update
       is one ``_foreach_lerp_``.
    5. With ``IQLConfig.matmul_precision="auto"`` on a CPU with native bf16 dot products
       (AVX-512-BF16 or AMX-BF16, ``clarify.nets.precision``) the hidden-layer matmuls run in bf16
       with fp32 accumulation; master weights, output layers, losses, gradients handed to Adam and
       Adam stay fp32. ``float32`` (the paper profile's default) computes everything in fp32.

``clarify.policy.iql_seeds.SeedsIQL`` runs ``FastIQL``'s update for several seeds of one dataset
and config at once (their networks stacked too), each seed bit-identical to its run alone.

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
from typing import Any, Callable, Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from clarify.configs import IQLConfig
from clarify.errors import ClarifyError
from clarify.nets.normalize import state_normalizer
from clarify.nets.precision import resolve_matmul_dtype
from clarify.nets.stacked import ManualPass, StackedMLP
from clarify.policy.loop import LoopState, run_updates

__all__ = [
    "FastIQL",
    "IQLConfig",
    "IQLPolicy",
    "IQLResult",
    "ReferenceIQL",
    "TransitionSampler",
    "iql_losses",
    "make_learner",
    "pack_transitions",
    "resolve_matmul_dtype",
    "state_normalizer",
    "train_iql",
]

LOG_STD_MIN = -20.0
"""Lower clamp of the Gaussian actor's log standard deviation (CORL)."""
LOG_STD_MAX = 2.0
"""Upper clamp of the Gaussian actor's log standard deviation (CORL)."""


# ----------------------------------------------------------------------------------------------
# The losses, forward only: CORL's pure functions, and their composition on the stacked outputs.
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
    # validate_args=False: the check is a data-dependent branch that torch.compile cannot trace.
    return -torch.distributions.Normal(mean, std, validate_args=False).log_prob(actions).sum(-1)


def deterministic_bc_loss(mean: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Per-sample squared error of a deterministic actor."""
    return torch.sum((mean - actions) ** 2, dim=-1)


def awr_actor_loss(weights: torch.Tensor, bc_losses: torch.Tensor) -> torch.Tensor:
    """Advantage-weighted behaviour cloning: mean(weights * bc_losses)."""
    return torch.mean(weights * bc_losses)


LOSS_NAMES = ("value_loss", "q_loss", "actor_loss")
"""Order of the losses in the tensor each ``update`` returns."""

SLOTS = ("q1_target", "q2_target", "q1", "q2", "value", "actor", "next_value")
"""The output slots of the stacked networks, in order: the six networks on (s, a) (V and the actor
ignore a), then the value network again on s'. The first six are the stacks of ``FastIQL.net``."""
Q1_TARGET, Q2_TARGET, Q1, Q2, VALUE, ACTOR, NEXT_VALUE = range(len(SLOTS))
NETWORKS = 6
"""Stacked networks (the slots before ``NEXT_VALUE``)."""
TRAINED = slice(Q1, ACTOR + 1)
"""The networks Adam updates: q1, q2, value, actor (the targets move only by Polyak averaging)."""


def iql_losses(
    outputs: torch.Tensor,
    log_std: torch.Tensor | None,
    rewards: torch.Tensor,
    not_done: torch.Tensor,
    actions: torch.Tensor,
    *,
    expectile: float,
    beta: float,
    discount: float,
    exp_adv_max: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(value_loss, q_loss, actor_loss) of one IQL step, from the networks' outputs (forward only).

    ``outputs`` [7, A, B] holds the output layer of every slot in ``SLOTS`` for a batch of B,
    feature-major: the critics' and values' outputs in row 0, the actor's pre-tanh mean in all A
    rows. ``actions`` is [B, A]; ``log_std`` [A] is the Gaussian actor's (None: deterministic).
    Gradients flow as in CORL: none into the target critics, V(s') or the advantage weights.
    ``FastIQL`` differentiates this by ``torch.func``.
    """
    q1_target, q2_target, q1, q2, value = outputs[:ACTOR, 0]
    next_value = outputs[NEXT_VALUE, 0]
    advantage = torch.minimum(q1_target, q2_target).detach() - value
    value_loss = expectile_loss(advantage, expectile)
    q_loss = twin_q_loss(q1, q2, rewards + not_done * discount * next_value.detach())
    weights = advantage_weights(advantage, beta, exp_adv_max)
    mean = torch.tanh(outputs[ACTOR]).t()
    bc = deterministic_bc_loss(mean, actions) if log_std is None else gaussian_bc_loss(mean, log_std, actions)
    return value_loss, q_loss, awr_actor_loss(weights, bc)


def summed_iql_losses(*args: Any, **kwargs: Any) -> tuple[torch.Tensor, torch.Tensor]:
    """The sum of ``iql_losses`` (what is differentiated: the three losses share no parameters, so
    each network's gradient is its own loss's) and the three losses stacked."""
    losses = torch.stack(iql_losses(*args, **kwargs))
    return losses.sum(), losses


def pack_transitions(
    observations: torch.Tensor,
    actions: torch.Tensor,
    rewards: torch.Tensor,
    next_observations: torch.Tensor,
    terminals: torch.Tensor,
) -> torch.Tensor:
    """One float32 row per transition, [s, a, 1, s', a, 1, r, 1 - terminal]: a batch is one gather.

    The stacked networks read [s, a, 1] and [s', a, 1] as matmul operands: the 1 carries each first
    layer's bias, and the action next to s' meets only the value network's zero action weights.
    """
    n = len(observations)
    ones = torch.ones(n, 1, dtype=torch.float32, device=observations.device)
    not_done = 1.0 - terminals.reshape(n, 1).float()
    columns = [observations, actions, ones, next_observations, actions, ones, rewards.reshape(n, 1), not_done]
    return torch.cat([c.float() for c in columns], 1)


def unpack_transitions(batch: torch.Tensor, obs_dim: int, act_dim: int) -> tuple[torch.Tensor, ...]:
    """Views ([s, a, 1], [s', a, 1], r, 1 - terminal) of a packed batch."""
    width = obs_dim + act_dim + 1
    return batch[:, :width], batch[:, width : 2 * width], batch[:, 2 * width], batch[:, 2 * width + 1]


def cpu_copy(state: Any) -> Any:
    """``state`` with every tensor copied to the CPU (nested dicts / lists / tuples): a snapshot."""
    if isinstance(state, torch.Tensor):
        return state.detach().to("cpu", copy=True)
    if isinstance(state, dict):
        return {key: cpu_copy(value) for key, value in state.items()}
    if isinstance(state, (list, tuple)):
        return type(state)(cpu_copy(value) for value in state)
    return state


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

    def __init__(
        self, obs_dim: int, act_dim: int, config: IQLConfig, *, device: str | torch.device = "cpu", seed: int = 0
    ):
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
        D, A = self.obs_dim, self.act_dim
        obs, actions, next_obs = x[:, :D], x[:, D : D + A], x_next[:, :D]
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

    _MODULES = ("qf", "vf", "actor", "q_target")
    _OPTIMIZERS = ("q_optimizer", "v_optimizer", "actor_optimizer")

    def state_dict(self) -> dict:
        """Networks, targets, optimisers and the learning-rate schedule (a CPU snapshot of plain tensors)."""
        state = {name: getattr(self, name).state_dict() for name in self._MODULES + self._OPTIMIZERS}
        state["actor_lr_schedule"] = None if self.actor_lr_schedule is None else self.actor_lr_schedule.state_dict()
        return cpu_copy(state)

    def load_state_dict(self, state: dict) -> None:
        for name in self._MODULES + self._OPTIMIZERS:
            getattr(self, name).load_state_dict(state[name])
        if self.actor_lr_schedule is not None:
            self.actor_lr_schedule.load_state_dict(state["actor_lr_schedule"])


# ----------------------------------------------------------------------------------------------
# The fast implementation: the same update on the six networks stacked, without autograd.
# ----------------------------------------------------------------------------------------------


@torch.no_grad()
def init_iql_structure(
    params: dict[str, torch.Tensor],
    layers: list[str],
    obs_dim: int,
    hidden_dim: int,
    generator: torch.Generator | None,
    device: torch.device,
) -> None:
    """From a six-stack StackedMLP's nn.Linear init (``params``, named as ``FastIQL.params``) to
    CORL's networks: V and the actor read only s (zero action-column weights; the rest of their
    first layer drawn again as nn.Linear(obs_dim, H) would, fan_in = obs_dim), the critic and value
    heads have one output (row 0), the targets start as copies of the critics."""
    D, p = obs_dim, params
    obs_only = StackedMLP(2, [D, hidden_dim], generator=generator, device=device).layers[0]
    p["w0"][VALUE : ACTOR + 1] = 0.0
    p["w0"][VALUE : ACTOR + 1, :, :D] = obs_only[:, :, :D]
    p["w0"][VALUE : ACTOR + 1, :, -1] = obs_only[:, :, -1]
    p["heads"][: VALUE + 1, 1:] = 0.0
    for k in layers:
        p[k][Q1_TARGET : Q2_TARGET + 1] = p[k][Q1 : Q2 + 1]


AdamView = tuple[str, int | slice]
"""A parameter of ``FastIQL.params`` by name, and the networks (rows) of it an Adam group holds."""


def adam_group_views(config: IQLConfig, layers: list[str]) -> list[tuple[list[AdamView], float]]:
    """CORL's three Adam optimisers as (parameter views, lr) of one optimiser's groups: critic and
    value share a group when their learning rates are equal; the actor's group is last (the cosine
    schedule sets its lr) and holds ``log_std`` for a Gaussian actor."""
    def views(networks: int | slice) -> list[AdamView]:
        return [(k, networks) for k in layers]

    actor = views(ACTOR) + ([("log_std", slice(None))] if config.actor == "gaussian" else [])
    if config.critic_lr == config.value_lr:
        groups = [(views(slice(Q1, VALUE + 1)), config.critic_lr)]
    else:
        groups = [(views(slice(Q1, Q2 + 1)), config.critic_lr), (views(VALUE), config.value_lr)]
    return groups + [(actor, config.actor_lr)]


def fused_adam(groups: list[dict], device: torch.device) -> torch.optim.Adam:
    """``torch.optim.Adam(groups, fused=True)`` (the default where this device has no fused Adam),
    its state started at zero here, outside inference mode, so that ``load_state_dict`` may copy
    into it."""
    try:
        optimizer = torch.optim.Adam([dict(g) for g in groups], fused=True)
        step_device = device  # the fused kernel reads its step count on the parameters' device
    except RuntimeError:  # no fused Adam for this device (CPU before torch 2.4): the default
        optimizer, step_device = torch.optim.Adam(groups), torch.device("cpu")
    for group in optimizer.param_groups:
        for param in group["params"]:
            optimizer.state[param] = {
                "step": torch.zeros((), dtype=torch.float32, device=step_device),
                "exp_avg": torch.zeros_like(param, memory_format=torch.preserve_format),
                "exp_avg_sq": torch.zeros_like(param, memory_format=torch.preserve_format),
            }
    return optimizer


def cosine_actor_lr(config: IQLConfig, num_updates: int) -> float:
    """The actor's learning rate after ``num_updates``: CosineAnnealingLR's closed form, eta_min = 0."""
    progress = min(num_updates, config.num_updates) / max(config.num_updates, 1)
    return config.actor_lr * 0.5 * (1.0 + math.cos(math.pi * progress))


class StackedIQLUpdate:
    """The step ``FastIQL`` and ``clarify.policy.iql_seeds.SeedsIQL`` share once a subclass's
    ``compute_gradients`` has written the gradients: one fused Adam step, the Polyak update of the
    target critics, the actor's cosine learning rate."""

    config: IQLConfig
    optimizer: torch.optim.Adam
    num_updates: int
    _targets: list[torch.Tensor]
    _sources: list[torch.Tensor]
    _actor_group: dict
    _loss_gradients: Callable

    def compute_gradients(self, batch: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    @property
    def compile_s(self) -> float:
        """Seconds the one-off ``torch.compile`` of the loss gradients took so far (0 when not compiled)."""
        compiled = self._loss_gradients
        if not isinstance(compiled, CompiledOrEager) or compiled.first_call_s is None:
            return 0.0
        return compiled.first_call_s

    @torch.inference_mode()  # no autograd here: skipping its dispatch bookkeeping saves ~2 us per op
    def update(self, batch: torch.Tensor) -> torch.Tensor:
        """One IQL step on a packed batch (FastIQL: [B, ...]; SeedsIQL: [S, B, ...]); returns the losses
        (value, q, actor), detached ([3], or [S, 3])."""
        cfg = self.config
        losses = self.compute_gradients(batch)
        self.optimizer.step()
        torch._foreach_lerp_(self._targets, self._sources, cfg.target_update_rate)
        self.num_updates += 1
        if cfg.actor_lr_schedule == "cosine":
            self._actor_group["lr"] = cosine_actor_lr(cfg, self.num_updates)
        return losses


class FastIQL(StackedIQLUpdate):
    """ReferenceIQL's update on one ``StackedMLP`` of the six networks, what ``train_iql`` runs.

    ``self.net`` stacks the networks of ``SLOTS[:6]``; its output layer has A rows for every network
    (the critic and value heads use row 0; rows 1: are zero and get zero gradient). ``self.params``
    names its layers ``w{i}`` [6, H, in + 1] (hidden layer i, bias as the last column; in = D + A,
    then H) and ``heads`` [6, A, H + 1], plus the Gaussian actor's ``log_std`` [A]; ``self.grads``
    holds their gradients under the same names (also each parameter's ``.grad``). The value and
    actor networks read [s, a]: their first-layer action columns start at zero and their gradient
    is zeroed, so they compute V(s) and pi(s). ``update`` takes a packed batch
    (``pack_transitions``) and returns (value_loss, q_loss, actor_loss).

    The forward and backward through the networks are ``ManualPass`` (no autograd); the gradients
    of ``iql_losses`` w.r.t. the networks' outputs come from ``torch.func`` (compiled for long
    runs); Adam is ``torch.optim.Adam(fused=True)`` over CORL's three optimisers as parameter
    groups; all of it runs under ``torch.inference_mode``. Hidden layers run in ``matmul_dtype``
    (``IQLConfig.matmul_precision``); heads, losses, the gradients handed to Adam and Adam itself
    are fp32.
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
        L, H = config.n_hidden, config.hidden_dim
        self.net = StackedMLP(NETWORKS, [D + A] + [H] * L + [A], generator=generator, device=self.device)
        self.log_std = nn.Parameter(torch.zeros(A, device=self.device)) if config.actor == "gaussian" else None
        tensors = [*self.net.layers] + ([self.log_std] if self.log_std is not None else [])
        names = [f"w{i}" for i in range(L)] + ["heads"] + (["log_std"] if self.log_std is not None else [])
        self.params = {name: tensor.detach() for name, tensor in zip(names, tensors)}
        self.grads = {name: torch.zeros_like(tensor) for name, tensor in zip(names, tensors)}
        self._layers = names[: L + 1]
        init_iql_structure(self.params, self._layers, D, H, generator, self.device)
        self._action_columns = self.grads["w0"][VALUE : ACTOR + 1, :, D : D + A]
        self._targets = [self.params[k][Q1_TARGET : Q2_TARGET + 1] for k in self._layers]  # Polyak: <- online critics
        self._sources = [self.params[k][Q1 : Q2 + 1] for k in self._layers]
        self.optimizer = self._make_optimizer()
        self._actor_group = self.optimizer.param_groups[-1]
        self.num_updates = 0

        self.matmul_dtype = resolve_matmul_dtype(config.matmul_precision, self.device)
        slot_stacks = list(range(NETWORKS)) + [VALUE]  # the seventh slot: V on s'
        self._pass = ManualPass(
            self.net, [self.grads[k] for k in self._layers], slot_stacks=slot_stacks, group_sizes=(NETWORKS, 1),
            trained=TRAINED, matmul_dtype=self.matmul_dtype,
        )
        loss_options = dict(
            expectile=config.expectile, beta=config.beta, discount=config.discount, exp_adv_max=config.exp_adv_max
        )
        loss = functools.partial(summed_iql_losses, **loss_options)
        argnums = (0, 1) if self.log_std is not None else 0  # d / d outputs (and d / d log std)
        gradients = torch.func.grad_and_value(loss, argnums=argnums, has_aux=True)
        compile_losses = config.compile == "always" or (config.compile == "auto" and config.num_updates >= 10_000)
        self._loss_gradients = CompiledOrEager(gradients) if compile_losses else gradients

    def _make_optimizer(self) -> torch.optim.Adam:
        """CORL's three Adam optimisers as parameter groups of one (``adam_group_views``), each
        parameter a view of the stacked parameters (its networks' rows), each ``.grad`` the same
        view of ``self.grads``."""
        groups = []
        for views, lr in adam_group_views(self.config, self._layers):
            params = [self.params[k][i] for k, i in views]
            for param, (k, i) in zip(params, views):
                param.grad = self.grads[k][i]
            groups.append({"params": params, "lr": lr})
        return fused_adam(groups, self.device)

    def load_reference(self, reference: ReferenceIQL) -> None:
        """Copy the weights of a ``ReferenceIQL`` (for tests and learning-equivalence checks)."""
        qf, q_target = reference.qf, reference.q_target
        nets = [q_target.q1, q_target.q2, qf.q1, qf.q2, reference.vf.v, reference.actor.net]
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

    @torch.inference_mode()
    def compute_gradients(self, batch: torch.Tensor) -> torch.Tensor:
        """Forward pass, the three losses, and their gradients written into ``self.grads``."""
        D, A = self.obs_dim, self.act_dim
        x, x_next, rewards, not_done = unpack_transitions(batch, D, A)  # [s, a, 1], [s', a, 1]
        outputs = self._pass.forward([x, x_next])  # [7, A, B]
        log_std = self.params.get("log_std")
        grads, (_, losses) = self._loss_gradients(outputs, log_std, rewards, not_done, x[:, D : D + A])
        grad_outputs, grad_log_std = grads if log_std is not None else (grads, None)
        if grad_log_std is not None:
            self.grads["log_std"].copy_(grad_log_std)
        self._pass.backward(grad_outputs[TRAINED])
        self._action_columns.zero_()  # V and the actor do not see the action
        return losses

    # -- the actor, for acting; checkpoints ----------------------------------------------------

    def actor_layers(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The actor's layers as (weight [out, in], bias), fp32 views of the live parameters."""
        p, D = self.params, self.obs_dim
        layers = [(p["w0"][ACTOR, :, :D], p["w0"][ACTOR, :, -1])]
        layers += [(p[f"w{i}"][ACTOR, :, :-1], p[f"w{i}"][ACTOR, :, -1]) for i in range(1, self.config.n_hidden)]
        return layers + [(p["heads"][ACTOR, :, :-1], p["heads"][ACTOR, :, -1])]

    def state_dict(self) -> dict:
        """Parameters (targets included), Adam's state and the update count (a CPU snapshot).

        Adam's state is laid out as ``clarify.iql.v1`` checkpoints always held it: one step count
        and, per parameter group, its lr and the moments of its parameters in order."""
        optimizer = self.optimizer
        first = optimizer.param_groups[0]["params"][0]
        groups = [
            {
                "lr": group["lr"],
                "exp_avgs": [optimizer.state[p]["exp_avg"] for p in group["params"]],
                "exp_avg_sqs": [optimizer.state[p]["exp_avg_sq"] for p in group["params"]],
            }
            for group in optimizer.param_groups
        ]
        adam = {"step": int(optimizer.state[first]["step"].item()), "groups": groups}
        return cpu_copy({"params": self.params, "optimizer": adam, "num_updates": self.num_updates})

    @torch.no_grad()
    def load_state_dict(self, state: dict) -> None:
        for name, param in self.params.items():
            param.copy_(state["params"][name])
        adam, optimizer = state["optimizer"], self.optimizer
        for group, saved in zip(optimizer.param_groups, adam["groups"], strict=True):
            group["lr"] = float(saved["lr"])
            moments = zip(group["params"], saved["exp_avgs"], saved["exp_avg_sqs"], strict=True)
            for param, exp_avg, exp_avg_sq in moments:
                optimizer.state[param]["exp_avg"].copy_(exp_avg)
                optimizer.state[param]["exp_avg_sq"].copy_(exp_avg_sq)
                optimizer.state[param]["step"].fill_(float(adam["step"]))
        self.num_updates = int(state["num_updates"])


class CompiledOrEager:
    """``torch.compile(fn)``, falling back to ``fn`` with a warning if compilation fails (no C++
    compiler or Triton, an unsupported build)."""

    def __init__(self, fn: Callable):
        self.fn, self.compiled = fn, torch.compile(fn, dynamic=False)
        self.first_call_s: float | None = None
        """Seconds of the first compiled call: tracing and code generation (plus one call's work, or
        the failed attempt when compilation fails); None before it."""

    def __call__(self, *args, **kwargs):
        if self.compiled is not None:
            first = self.first_call_s is None
            start = time.perf_counter()
            try:
                return self.compiled(*args, **kwargs)
            except Exception as error:  # noqa: BLE001 - any compiler failure: run eagerly instead
                warnings.warn(f"torch.compile failed, running the IQL losses eagerly: {error!r:.300}", stacklevel=2)
                self.compiled = None
            finally:
                if first:
                    self.first_call_s = time.perf_counter() - start
        return self.fn(*args, **kwargs)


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
        return IQLPolicy.from_state_dict(self.state_dict(), device)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Compact CPU copies of the layers and the normalisation (loads with ``weights_only=True``)."""
        state = {"obs_mean": self.obs_mean, "obs_std": self.obs_std}
        for i, (weight, bias) in enumerate(self.layers):
            state[f"layer{i}.weight"], state[f"layer{i}.bias"] = weight, bias
        # A copy of a view holds only the view's elements (not the stacked networks it points into).
        return {key: value.detach().to("cpu", torch.float32, copy=True).contiguous() for key, value in state.items()}

    @classmethod
    def from_state_dict(cls, state: dict[str, torch.Tensor], device: str | torch.device = "cpu") -> IQLPolicy:
        n_layers = sum(1 for k in state if k.startswith("layer") and k.endswith(".weight"))
        expected = {"obs_mean", "obs_std"} | {f"layer{i}.{p}" for i in range(n_layers) for p in ("weight", "bias")}
        if n_layers == 0 or set(state) != expected:
            raise ClarifyError(f"not an IQL policy state: keys {sorted(state)}")
        layers = [(state[f"layer{i}.weight"].to(device), state[f"layer{i}.bias"].to(device)) for i in range(n_layers)]
        return cls(layers, state["obs_mean"].to(device), state["obs_std"].to(device))


class TransitionSampler:
    """Uniform minibatches (with replacement, as CORL) of packed transitions, from a seeded generator."""

    def __init__(self, transitions: torch.Tensor, batch_size: int, generator: torch.Generator):
        self.transitions, self.batch_size, self.generator = transitions, batch_size, generator

    def sample(self) -> torch.Tensor:
        n, device = len(self.transitions), self.transitions.device
        idx = torch.randint(n, (self.batch_size,), generator=self.generator, device=device)
        return self.transitions.index_select(0, idx)


Implementation = Literal["fast", "reference"]
Learner = FastIQL | ReferenceIQL


def make_learner(
    obs_dim: int,
    act_dim: int,
    config: IQLConfig,
    *,
    implementation: Implementation = "fast",
    device: str | torch.device = "cpu",
    seed: int = 0,
) -> Learner:
    """The IQL learner ``train_iql`` uses (``fast``) or its specification, CORL's (``reference``)."""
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
    """(update, score) of every evaluation, in order (those before a resume point included)."""
    losses: dict[str, float]
    """The three losses averaged over the last ``log_every`` updates."""
    loss_history: list[tuple[int, dict[str, float]]] = field(default_factory=list)
    """(update, losses averaged over the preceding ``log_every`` updates)."""
    updates_per_s: float = float("nan")
    """Training throughput of this call, evaluation time excluded (a one-off ``torch.compile`` included)."""
    train_time_s: float = 0.0
    eval_time_s: float = 0.0
    compile_time_s: float = 0.0
    """Seconds of this call's one-off ``torch.compile`` (its first compiled update; inside ``train_time_s``)."""
    matmul_dtype: str = "float32"
    """Hidden-layer matmul precision the learner ran with: "float32" or "bfloat16"."""
    resumed_from: int = 0
    """The update a resumed run continued after (0: trained from scratch)."""


CHECKPOINT_FORMAT = "clarify.iql.v1"
"""Tag of the states ``train_iql`` hands to ``on_checkpoint``."""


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
    resume: dict | None = None,
    on_checkpoint: Callable[[dict], None] | None = None,
) -> IQLResult:
    """Train IQL on a fixed dataset (rewards already scaled by the caller).

    ``evaluate(policy_fn, step) -> score`` is called every ``config.eval_every`` updates and after
    the last one, with ``policy_fn`` acting on raw observation batches; ``on_eval(step, score,
    losses)`` is told each result. ``implementation`` picks the learner (``make_learner``).

    After each evaluation point (and its ``on_eval``), ``on_checkpoint(state)`` receives everything
    needed to continue: networks, targets, optimiser state, the sampler's generator state, the
    step, the curve and the loss log so far, as plain CPU tensors, dicts, lists, numbers and
    strings (``torch.load(path, weights_only=True)`` reads it back). ``resume=state`` continues
    after ``state["step"]`` with the same data, config, seed and implementation: the curve and
    the final parameters equal an uninterrupted run's bit for bit, and ``on_eval`` is called only
    for the evaluations after the resume point.
    """
    config = config or IQLConfig()
    device = torch.device(device)
    transitions, obs_mean, obs_std = prepare_transitions(
        observations, actions, rewards, next_observations, terminals, config, device
    )
    obs_dim, act_dim = len(obs_mean), np.shape(actions)[1]  # validated: 2-D

    learner = make_learner(obs_dim, act_dim, config, implementation=implementation, device=device, seed=seed)
    sampler = TransitionSampler(transitions, config.batch_size, torch.Generator(device=device).manual_seed(seed + 1))
    policy = IQLPolicy(learner.actor_layers(), obs_mean, obs_std)
    identity = checkpoint_identity(implementation, obs_dim, act_dim, seed, config)

    loop = LoopState(LOSS_NAMES)
    if resume is not None:
        check_resumable(resume, identity, config.num_updates)
        learner.load_state_dict(resume["learner"])
        sampler.generator.set_state(resume["sampler"])
        loop = loop_state_of_checkpoint(resume, device)
    start = loop.step

    def checkpoint(loop: LoopState) -> dict:
        return iql_checkpoint(identity, loop, learner.state_dict(), sampler.generator.get_state())

    def evaluate_policy(step: int) -> float:
        assert evaluate is not None
        return evaluate(policy.act, step)

    times = run_updates(
        lambda: learner.update(sampler.sample()), loop,
        num_updates=config.num_updates, eval_every=config.eval_every, log_every=config.log_every, device=device,
        evaluate=None if evaluate is None else evaluate_policy, on_eval=on_eval,
        checkpoint=checkpoint, on_checkpoint=on_checkpoint, name="iql", progress=progress,
    )
    trained = config.num_updates - start
    return IQLResult(
        policy=policy.snapshot("cpu"),
        curve=loop.curve,
        losses=loop.last_losses,
        loss_history=loop.loss_history,
        updates_per_s=trained / times.train_s if trained > 0 and times.train_s > 0 else float("nan"),
        train_time_s=times.train_s,
        eval_time_s=times.eval_s,
        compile_time_s=float(getattr(learner, "compile_s", 0.0)),
        matmul_dtype=str(getattr(learner, "matmul_dtype", torch.float32)).removeprefix("torch."),
        resumed_from=start,
    )


def prepare_transitions(
    observations: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    next_observations: np.ndarray,
    terminals: np.ndarray,
    config: IQLConfig,
    device: torch.device,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The dataset validated, its states normalised (``config.normalize_states``) and packed
    (``pack_transitions``) on ``device``; and the normalisation's mean and std."""
    obs, act, rew, next_obs, term = _validate(observations, actions, rewards, next_observations, terminals)
    obs_dim = obs.shape[1]
    if config.normalize_states:
        mean, std = state_normalizer(obs, config.state_norm_eps)
    else:
        mean, std = np.zeros(obs_dim, np.float32), np.ones(obs_dim, np.float32)
    as_tensor = lambda a: torch.as_tensor(a, dtype=torch.float32, device=device)  # noqa: E731
    obs_mean, obs_std = as_tensor(mean), as_tensor(std)
    normalized = lambda o: (as_tensor(o) - obs_mean) / obs_std  # noqa: E731
    states, next_states = normalized(obs), normalized(next_obs)
    return pack_transitions(states, as_tensor(act), as_tensor(rew), next_states, as_tensor(term)), obs_mean, obs_std


def checkpoint_identity(implementation: str, obs_dim: int, act_dim: int, seed: int, config: IQLConfig) -> dict:
    """What a ``clarify.iql.v1`` checkpoint says about the run that wrote it (``check_resumable``)."""
    return {"format": CHECKPOINT_FORMAT, "implementation": implementation, "obs_dim": obs_dim, "act_dim": act_dim,
            "seed": seed, "config": asdict(config)}


def iql_checkpoint(identity: dict, loop: LoopState, learner_state: dict, sampler_state: torch.Tensor) -> dict:
    """A ``clarify.iql.v1`` checkpoint: the run's identity, the learner's and sampler's states, the loop's."""
    assert loop.loss_sum is not None
    return {
        **identity,
        "step": loop.step,
        "learner": learner_state,
        "sampler": sampler_state,
        "curve": [[s, v] for s, v in loop.curve],
        "loss_history": [[s, dict(losses)] for s, losses in loop.loss_history],
        "last_losses": dict(loop.last_losses),
        "loss_sum": loop.loss_sum.detach().to("cpu", copy=True),
        "loss_count": loop.loss_count,
    }


def loop_state_of_checkpoint(state: dict, device: torch.device) -> LoopState:
    """The loop of a ``clarify.iql.v1`` checkpoint, to continue it."""
    return LoopState(
        LOSS_NAMES,
        step=int(state["step"]),
        curve=[(int(s), float(v)) for s, v in state["curve"]],
        loss_history=[(int(s), {k: float(v) for k, v in losses.items()}) for s, losses in state["loss_history"]],
        last_losses={k: float(v) for k, v in state["last_losses"].items()},
        loss_sum=state["loss_sum"].to(device, copy=True),
        loss_count=int(state["loss_count"]),
    )


def check_resumable(state: dict, identity: dict, num_updates: int) -> None:
    """Refuse, in one line, a state that another run (data shape, config, seed, implementation) wrote."""
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ClarifyError(f"not an IQL checkpoint (expected format {CHECKPOINT_FORMAT!r})")
    for key in ("implementation", "obs_dim", "act_dim", "seed"):
        if state.get(key) != identity[key]:
            raise ClarifyError(f"IQL checkpoint is from another run: {key} {state.get(key)!r} != {identity[key]!r}")
    saved = state.get("config") or {}
    changed = sorted(k for k in identity["config"] if saved.get(k) != identity["config"][k])
    if changed:
        raise ClarifyError(f"IQL checkpoint was written with another config: {', '.join(f'iql.{k}' for k in changed)}")
    if not 0 <= int(state["step"]) <= num_updates:
        raise ClarifyError(f"IQL checkpoint step {state['step']} is outside [0, {num_updates}]")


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
        shapes = arrays["next_observations"].shape, arrays["observations"].shape
        raise ClarifyError(f"train_iql: next_observations {shapes[0]} != observations {shapes[1]}")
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
