"""IQL with S seeds batched: S independent ``FastIQL`` runs (one dataset and config, S seeds) in one
process, their networks stacked so that each layer is one matmul over every seed's networks.

``SeedsIQL`` is ``FastIQL`` (``clarify.policy.iql``) with a seed dimension, and nothing else:

* one ``StackedMLP`` of 6 S networks. Its stacks are laid out [target critics of every seed
  (2 each), then the online critics, V and actor of every seed (4 each)], so the networks Adam
  updates are one consecutive run of stacks and ``ManualPass`` differentiates them in one pass;
  a last slot per seed evaluates that seed's V on s'. Each hidden layer and the output layer is
  one ``bmm`` over all 7 S slots; the first layer is one ``mm`` per seed and input (each seed
  reads its own batch);
* the losses are ``summed_iql_losses``, differentiated by the same ``torch.func.grad_and_value``
  and mapped over seeds by ``torch.func.vmap``;
* one fused Adam whose groups are CORL's three optimisers (``adam_group_views``), each holding
  every seed's views of the same shapes as ``FastIQL``'s; the Polyak update is one
  ``_foreach_lerp_`` over the same views;
* seed s's networks start exactly as ``make_learner(..., seed=s)`` draws them (its own
  generator), and ``train_iql_seeds`` samples its batches from its own generator, seeded
  ``s + 1`` as ``train_iql`` seeds it.

Every seed's run is bit-identical to its ``FastIQL`` run alone (``train_iql(..., seed=s)``), in
fp32 with eager losses: parameters, Adam's state and losses, ``torch.equal``
(tests/test_iql_seeds.py). It holds because every operation acts on one seed's numbers exactly as
the single run does: GEMMs of per-matrix shapes equal to ``FastIQL``'s (a ``bmm`` over more
matrices computes each matrix as before; the first layer's ``mm`` of the online networks has 4 H
rows where ``FastIQL``'s has 6 H, and a row of a GEMM does not depend on how many rows are
computed with it on this CPU's BLAS), per-seed reductions of the same length and layout under
``vmap``, and elementwise Adam and Polyak steps on tensors of the same shapes. On another BLAS
(CUDA, say) a GEMM may pick another blocking for another shape; the test then shows it.
With ``IQLConfig.compile`` the vmapped loss gradients compile to other kernels than the single
run's: each seed's gradients, parameters and Adam's state still equal its compiled run's alone
(tested), but the actor loss it reports may differ by fp32 rounding (measured: up to 1.2e-6),
because inductor's kernel over [S, B] reduces the AWR-weighted NLL's value over the batch in
another order than the single run's kernel over [B]; the test bounds it.

``train_iql_seeds`` hands each seed's ``on_checkpoint`` the ``clarify.iql.v1`` state its own
``train_iql`` run writes, so a seed continues alone or batched (``resume``).
"""

from __future__ import annotations

import functools
from typing import Callable, Sequence

import numpy as np
import torch

from clarify.configs import IQLConfig
from clarify.errors import ClarifyError
from clarify.nets.precision import resolve_matmul_dtype
from clarify.nets.stacked import ManualPass, StackedMLP
from clarify.policy.iql import (
    ACTOR,
    LOSS_NAMES,
    NETWORKS,
    Q1,
    Q2,
    Q2_TARGET,
    TRAINED,
    VALUE,
    CompiledOrEager,
    IQLPolicy,
    IQLResult,
    StackedIQLUpdate,
    TransitionSampler,
    adam_group_views,
    check_resumable,
    checkpoint_identity,
    cpu_copy,
    fused_adam,
    init_iql_structure,
    iql_checkpoint,
    loop_state_of_checkpoint,
    prepare_transitions,
    summed_iql_losses,
)
from clarify.policy.loop import LoopState, run_updates

__all__ = ["SeedsIQL", "train_iql_seeds"]

TARGETS_PER_SEED = Q2_TARGET + 1
"""The target critics of one seed (its first ``FastIQL`` networks)."""
ONLINE_PER_SEED = NETWORKS - TARGETS_PER_SEED
"""The networks Adam updates of one seed: q1, q2, value, actor (``TRAINED``)."""


class SeedsIQL(StackedIQLUpdate):
    """``FastIQL``'s update for ``len(seeds)`` independent runs at once (see the module docstring).

    ``update`` takes S packed batches as one [S, B, width] tensor (seed s's batch at row s) and
    returns the losses [S, 3] (``LOSS_NAMES``). ``seed_state_dict(i)`` is seed ``seeds[i]``'s
    ``FastIQL.state_dict`` (the same layout, the same numbers as its run alone) and
    ``actor_layers(i)`` its actor, as ``FastIQL.actor_layers``.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        config: IQLConfig,
        seeds: Sequence[int],
        *,
        device: str | torch.device = "cpu",
    ):
        seeds = [int(s) for s in seeds]
        if not seeds or len(set(seeds)) != len(seeds):
            raise ClarifyError(f"SeedsIQL needs at least one seed and distinct seeds, got {seeds}")
        self.config, self.seeds = config, seeds
        self.obs_dim, self.act_dim = D, A = obs_dim, act_dim
        self.device = torch.device(device)
        S, L, H = len(seeds), config.n_hidden, config.hidden_dim
        self.n_seeds = S
        # Overwritten by every seed's own draws (_init_from_seeds); seeded only not to read the global RNG.
        placeholder = torch.Generator(device=self.device).manual_seed(0)
        self.net = StackedMLP(NETWORKS * S, [D + A] + [H] * L + [A], generator=placeholder, device=self.device)
        self._layers = [f"w{i}" for i in range(L)] + ["heads"]
        gaussian = config.actor == "gaussian"
        self.params = {k: layer.detach() for k, layer in zip(self._layers, self.net.layers)}
        if gaussian:
            self.params["log_std"] = torch.zeros(S, A, device=self.device)
        self.grads = {name: torch.zeros_like(tensor) for name, tensor in self.params.items()}
        self._init_from_seeds()

        online = slice(TARGETS_PER_SEED * S, NETWORKS * S)
        per_seed_w0 = self.grads["w0"][online].view(S, ONLINE_PER_SEED, H, D + A + 1)
        self._action_columns = per_seed_w0[:, VALUE - Q1 : ACTOR - Q1 + 1, :, D : D + A]
        self._targets = [self._view(k, slice(0, Q2_TARGET + 1), i) for i in range(S) for k in self._layers]
        self._sources = [self._view(k, slice(Q1, Q2 + 1), i) for i in range(S) for k in self._layers]
        self.optimizer, self._seed_groups = self._make_optimizer()
        self._actor_group = self.optimizer.param_groups[-1]
        self.num_updates = 0

        self.matmul_dtype = resolve_matmul_dtype(config.matmul_precision, self.device)
        next_value = [self._stack(VALUE, i) for i in range(S)]
        self._pass = ManualPass(
            self.net, [self.grads[k] for k in self._layers], slot_stacks=list(range(NETWORKS * S)) + next_value,
            group_sizes=[TARGETS_PER_SEED] * S + [ONLINE_PER_SEED] * S + [1] * S, trained=online,
            matmul_dtype=self.matmul_dtype,
        )
        loss_options = dict(
            expectile=config.expectile, beta=config.beta, discount=config.discount, exp_adv_max=config.exp_adv_max
        )
        loss = functools.partial(summed_iql_losses, **loss_options)
        gradients = torch.func.grad_and_value(loss, argnums=(0, 1) if gaussian else 0, has_aux=True)
        per_seed = torch.func.vmap(gradients, in_dims=(0, 0 if gaussian else None, 0, 0, 0))
        compile_losses = config.compile == "always" or (config.compile == "auto" and config.num_updates >= 10_000)
        self._loss_gradients = CompiledOrEager(per_seed) if compile_losses else per_seed

    # -- layout ----------------------------------------------------------------------------------

    def _stack(self, network: int, i: int) -> int:
        """The stack of ``FastIQL`` network ``network`` (``SLOTS`` numbering) of the i-th seed."""
        if network <= Q2_TARGET:
            return TARGETS_PER_SEED * i + network
        return TARGETS_PER_SEED * self.n_seeds + ONLINE_PER_SEED * i + network - Q1

    def _view(self, name: str, networks: int | slice, i: int, source: dict | None = None) -> torch.Tensor:
        """The i-th seed's view of ``FastIQL``'s ``params[name][networks]`` (or of ``source``'s)."""
        tensor = (self.params if source is None else source)[name]
        if name == "log_std":
            return tensor[i][networks]
        if isinstance(networks, int):
            return tensor[self._stack(networks, i)]
        first, last = self._stack(networks.start, i), self._stack(networks.stop - 1, i)
        assert last - first == networks.stop - 1 - networks.start, "a view spanning targets and online networks"
        return tensor[first : last + 1]

    @torch.no_grad()
    def _init_from_seeds(self) -> None:
        """Every seed's networks drawn from its own generator exactly as ``make_learner(seed=s)``
        draws ``FastIQL``'s: a six-stack StackedMLP, then ``init_iql_structure``."""
        D, A, cfg = self.obs_dim, self.act_dim, self.config
        dims = [D + A] + [cfg.hidden_dim] * cfg.n_hidden + [A]
        for i, seed in enumerate(self.seeds):
            generator = torch.Generator(device=self.device).manual_seed(seed)
            one = StackedMLP(NETWORKS, dims, generator=generator, device=self.device)
            params = {k: layer.detach() for k, layer in zip(self._layers, one.layers)}
            init_iql_structure(params, self._layers, D, cfg.hidden_dim, generator, self.device)
            for k in self._layers:
                self._view(k, slice(0, Q2_TARGET + 1), i).copy_(params[k][: Q2_TARGET + 1])
                self._view(k, TRAINED, i).copy_(params[k][TRAINED])

    def _make_optimizer(self) -> tuple[torch.optim.Adam, list[list[list[torch.Tensor]]]]:
        """``FastIQL``'s optimiser with every seed's views in each group; and each seed's
        parameters of each group, in ``FastIQL``'s order (``seed_state_dict``)."""
        groups: list[dict] = []
        per_seed: list[list[list[torch.Tensor]]] = [[] for _ in self.seeds]
        for views, lr in adam_group_views(self.config, self._layers):
            params = []
            for i in range(self.n_seeds):
                mine = [self._view(k, networks, i) for k, networks in views]
                for param, (k, networks) in zip(mine, views):
                    param.grad = self._view(k, networks, i, self.grads)
                params += mine
                per_seed[i].append(mine)
            groups.append({"params": params, "lr": lr})
        return fused_adam(groups, self.device), per_seed

    # -- the update ------------------------------------------------------------------------------

    @torch.inference_mode()
    def compute_gradients(self, batches: torch.Tensor) -> torch.Tensor:
        """Forward pass, every seed's three losses [S, 3], their gradients written into ``self.grads``."""
        D, A, S = self.obs_dim, self.act_dim, self.n_seeds
        width = D + A + 1
        x, x_next = batches[:, :, :width], batches[:, :, width : 2 * width]  # [S, B, width] each
        outputs = self._pass.forward([*x, *x, *x_next])  # [7 S, A, B] in the stacks' layout
        B = outputs.shape[-1]
        online = TARGETS_PER_SEED * S
        per_seed = torch.cat(  # [S, 7, A, B]: each seed's slots in SLOTS order
            [
                outputs[:online].view(S, TARGETS_PER_SEED, A, B),
                outputs[online : NETWORKS * S].view(S, ONLINE_PER_SEED, A, B),
                outputs[NETWORKS * S :].view(S, 1, A, B),
            ],
            1,
        )
        rewards, not_done = batches[:, :, 2 * width], batches[:, :, 2 * width + 1]  # as unpack_transitions
        log_std = self.params.get("log_std")
        grads, (_, losses) = self._loss_gradients(per_seed, log_std, rewards, not_done, x[:, :, D : D + A])
        grad_outputs, grad_log_std = grads if log_std is not None else (grads, None)
        if grad_log_std is not None:
            self.grads["log_std"].copy_(grad_log_std)
        self._pass.backward(grad_outputs[:, TRAINED].reshape(S * ONLINE_PER_SEED, A, B))
        self._action_columns.zero_()  # V and the actor do not see the action
        return losses

    # -- one seed's actor and state --------------------------------------------------------------

    def actor_layers(self, i: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The i-th seed's actor as (weight [out, in], bias), fp32 views of the live parameters."""
        actor = {k: self._view(k, ACTOR, i) for k in self._layers}
        layers = [(actor["w0"][:, : self.obs_dim], actor["w0"][:, -1])]
        layers += [(actor[f"w{j}"][:, :-1], actor[f"w{j}"][:, -1]) for j in range(1, self.config.n_hidden)]
        return layers + [(actor["heads"][:, :-1], actor["heads"][:, -1])]

    def seed_state_dict(self, i: int) -> dict:
        """The i-th seed's ``FastIQL.state_dict``: its six networks, Adam's state, the update count."""
        params = {
            k: torch.cat([self._view(k, slice(0, Q2_TARGET + 1), i), self._view(k, TRAINED, i)])
            for k in self._layers
        }
        if "log_std" in self.params:
            params["log_std"] = self.params["log_std"][i]
        optimizer = self.optimizer
        groups = [
            {
                "lr": group["lr"],
                "exp_avgs": [optimizer.state[p]["exp_avg"] for p in mine],
                "exp_avg_sqs": [optimizer.state[p]["exp_avg_sq"] for p in mine],
            }
            for group, mine in zip(optimizer.param_groups, self._seed_groups[i])
        ]
        step = int(optimizer.state[self._seed_groups[i][0][0]]["step"].item())
        return cpu_copy({"params": params, "optimizer": {"step": step, "groups": groups},
                          "num_updates": self.num_updates})

    @torch.no_grad()
    def load_seed_state_dict(self, i: int, state: dict) -> None:
        """Load a ``FastIQL.state_dict`` (``seed_state_dict``'s layout) into the i-th seed. The
        learning rates and the update count are shared by all seeds: each seed's state sets them."""
        for k in self._layers:
            self._view(k, slice(0, Q2_TARGET + 1), i).copy_(state["params"][k][: Q2_TARGET + 1])
            self._view(k, TRAINED, i).copy_(state["params"][k][TRAINED])
        if "log_std" in self.params:
            self.params["log_std"][i].copy_(state["params"]["log_std"])
        adam, optimizer = state["optimizer"], self.optimizer
        for group, mine, saved in zip(optimizer.param_groups, self._seed_groups[i], adam["groups"], strict=True):
            group["lr"] = float(saved["lr"])
            for param, exp_avg, exp_avg_sq in zip(mine, saved["exp_avgs"], saved["exp_avg_sqs"], strict=True):
                optimizer.state[param]["exp_avg"].copy_(exp_avg)
                optimizer.state[param]["exp_avg_sq"].copy_(exp_avg_sq)
                optimizer.state[param]["step"].fill_(float(adam["step"]))
        self.num_updates = int(state["num_updates"])


def train_iql_seeds(
    observations: np.ndarray,
    actions: np.ndarray,
    rewards: np.ndarray,
    next_observations: np.ndarray,
    terminals: np.ndarray,
    config: IQLConfig | None = None,
    *,
    seeds: Sequence[int],
    device: str | torch.device = "cpu",
    evaluate: Sequence[Callable[[Callable[[np.ndarray], np.ndarray], int], float]] | None = None,
    on_eval: Sequence[Callable[[int, float, dict[str, float]], None]] | None = None,
    progress: bool = True,
    resume: Sequence[dict] | None = None,
    on_checkpoint: Sequence[Callable[[dict], None]] | None = None,
) -> list[IQLResult]:
    """``train_iql(..., seed=s)`` for every seed of ``seeds`` at once (``SeedsIQL``): one
    ``IQLResult`` per seed, in order, each equal to its run alone (see the module docstring).

    ``evaluate[i]``, ``on_eval[i]`` and ``on_checkpoint[i]`` are the i-th seed's ``train_iql``
    callbacks, called at the same points with its own policy, losses and checkpoint: the
    ``clarify.iql.v1`` state its ``train_iql`` run would write (``implementation`` "fast"), so
    ``train_iql(seed=s, resume=...)`` continues it, and ``resume`` (one state per seed, all at one
    step) continues the seeds here from their own runs' states. Timings are the batched run's
    (every seed's ``train_time_s`` is the time of all seeds' updates together).
    """
    config = config or IQLConfig()
    device = torch.device(device)
    seeds = [int(s) for s in seeds]
    given = (("evaluate", evaluate), ("on_eval", on_eval), ("on_checkpoint", on_checkpoint), ("resume", resume))
    for name, per_seed in given:
        if per_seed is not None and len(per_seed) != len(seeds):
            raise ClarifyError(f"train_iql_seeds: {len(per_seed)} {name} entries for {len(seeds)} seeds")
    transitions, obs_mean, obs_std = prepare_transitions(
        observations, actions, rewards, next_observations, terminals, config, device
    )
    obs_dim, act_dim = len(obs_mean), np.shape(actions)[1]
    learner = SeedsIQL(obs_dim, act_dim, config, seeds, device=device)
    samplers = [
        TransitionSampler(transitions, config.batch_size, torch.Generator(device=device).manual_seed(seed + 1))
        for seed in seeds
    ]
    policies = [IQLPolicy(learner.actor_layers(i), obs_mean, obs_std) for i in range(len(seeds))]
    identities = [checkpoint_identity("fast", obs_dim, act_dim, seed, config) for seed in seeds]
    # The loop averages 3 S losses; seed i's are columns 3 i .. 3 i + 2, the same fp32 sums as its own.
    loop = LoopState(tuple(f"{i}.{name}" for i in range(len(seeds)) for name in LOSS_NAMES))
    curves: list[list[tuple[int, float]]] = [[] for _ in seeds]
    if resume is not None:
        own_loops = []
        for i, state in enumerate(resume):
            check_resumable(state, identities[i], config.num_updates)
            learner.load_seed_state_dict(i, state["learner"])
            samplers[i].generator.set_state(state["sampler"])
            own_loops.append(loop_state_of_checkpoint(state, device))
        loop = _merged(own_loops, loop.loss_names)
        curves = [own.curve for own in own_loops]
    start = loop.step

    def seed_losses(losses: dict[str, float], i: int) -> dict[str, float]:
        return {name: losses[f"{i}.{name}"] for name in LOSS_NAMES}

    def seed_loop(i: int) -> LoopState:
        """The i-th seed's part of the loop, as its own run's loop would stand."""
        assert loop.loss_sum is not None
        return LoopState(
            LOSS_NAMES, step=loop.step, curve=curves[i],
            loss_history=[(step, seed_losses(losses, i)) for step, losses in loop.loss_history],
            last_losses=seed_losses(loop.last_losses, i), loss_sum=loop.loss_sum[3 * i : 3 * i + 3],
            loss_count=loop.loss_count,
        )

    def at_evaluation_point(point: dict) -> None:
        """At every evaluation point (the loop's checkpoint hook, timed as evaluation), each seed's
        evaluation, ``on_eval`` and checkpoint, in ``train_iql``'s order."""
        for i, policy in enumerate(policies):
            if evaluate is not None:
                score = float(evaluate[i](policy.act, point["step"]))
                curves[i].append((point["step"], score))
                if on_eval is not None:
                    on_eval[i](point["step"], score, seed_losses(loop.last_losses, i))
            if on_checkpoint is not None:
                state = learner.seed_state_dict(i), samplers[i].generator.get_state()
                on_checkpoint[i](iql_checkpoint(identities[i], seed_loop(i), *state))

    def update() -> torch.Tensor:
        return learner.update(torch.stack([sampler.sample() for sampler in samplers])).flatten()

    times = run_updates(
        update, loop, num_updates=config.num_updates, eval_every=config.eval_every, log_every=config.log_every,
        device=device, evaluate=None, on_eval=None, checkpoint=lambda state: {"step": state.step},
        on_checkpoint=at_evaluation_point, name=f"iql x{len(seeds)} seeds", progress=progress,
    )
    trained = config.num_updates - start
    return [
        IQLResult(
            policy=policy.snapshot("cpu"),
            curve=curves[i],
            losses=seed_losses(loop.last_losses, i),
            loss_history=[(step, seed_losses(losses, i)) for step, losses in loop.loss_history],
            updates_per_s=trained / times.train_s if trained > 0 and times.train_s > 0 else float("nan"),
            train_time_s=times.train_s,
            eval_time_s=times.eval_s,
            compile_time_s=learner.compile_s,
            matmul_dtype=str(learner.matmul_dtype).removeprefix("torch."),
            resumed_from=start,
        )
        for i, policy in enumerate(policies)
    ]


def _merged(loops: list[LoopState], names: tuple[str, ...]) -> LoopState:
    """One loop over every seed's losses (``names``: "i.loss") from the seeds' own loops."""
    first = loops[0]
    if any((own.step, own.loss_count) != (first.step, first.loss_count) for own in loops):
        steps = sorted({own.step for own in loops})
        raise ClarifyError(f"train_iql_seeds: the seeds' checkpoints are at different steps {steps}")
    history = [
        (step, {f"{i}.{k}": own.loss_history[row][1][k] for i, own in enumerate(loops) for k in LOSS_NAMES})
        for row, (step, _) in enumerate(first.loss_history)
    ]
    assert all(own.loss_sum is not None for own in loops)
    return LoopState(
        names, step=first.step, loss_history=history,
        last_losses={f"{i}.{k}": own.last_losses[k] for i, own in enumerate(loops) for k in LOSS_NAMES},
        loss_sum=torch.cat([own.loss_sum for own in loops if own.loss_sum is not None]),
        loss_count=first.loss_count,
    )
