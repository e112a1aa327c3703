"""SAC replay-buffer datasets, the way LiRE's were made (NOTES.md, "LiRE datasets").

LiRE's data for a task is three SAC runs trained from scratch on the true reward, each run's
replay buffer kept in env-step order (every transition with the env's true s'), the first
``quality x 100,000`` transitions of each run kept and the three concatenated. Training is causal,
so running ``quality x 100,000`` steps and keeping everything is the same as running 1M and
cutting. This module does exactly that, with B-Pref's SAC (rll-research/BPref ``agent/sac.py``):

- a tanh-squashed diagonal Gaussian actor (log std squashed into [-5, 2]) and twin critics,
  orthogonal weights and zero biases, Adam with betas (0.9, 0.999), discount 0.99;
- automatic entropy tuning: alpha starts at 0.1, target entropy -|A|, loss alpha * (-log pi - target);
- critic targets r + gamma (min Q'(s', a') - alpha log pi(a'|s')), a' ~ pi(s'); no terminal
  masking (Metaworld and DMControl episodes end by time limit only; B-Pref bootstraps through it);
- Polyak targets (tau 0.005) every second step; one update per env step after 5,000 uniformly
  random warm-up steps; minibatches drawn uniformly with replacement from all stored transitions;
- sizes per suite from B-Pref's configs (``SAC_SETTINGS``).

The hot path is the update. The three runs step in lockstep (every episode has the task's fixed
horizon) and their networks are *stacked*: the three actors are one ``StackedMLP`` with 3 stacks,
the six critics (two per run) one with 6, so each layer of all runs is one batched matmul, and one
fused Adam steps every parameter. All losses come from one forward pass and one ``backward``:
critic, actor and temperature losses are summed, each detached so that it reaches only its own
parameters (the actor reads the critics through detached weights). The one difference from
B-Pref's sequential update: its actor step reads the critics *after* that step's critic update;
here it reads them before (one Adam step of lag at lr 3e-4).

Generation checkpoints the agents, the RNG and env RNG states and the buffer (as append-only
chunks) into a work directory at episode ends, so a killed generation resumes there and ends
with the same dataset as an uninterrupted one (on the same machine, device and thread count:
float summation order is part of the result).
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal, TypeVar

import numpy as np
import torch
import torch.nn.functional as F

from clarify.data.dataset import RUNS_PER_FILE, OfflineDataset
from clarify.errors import ClarifyError
from clarify.nets.precision import resolve_matmul_dtype
from clarify.nets.stacked import StackedMLP
from clarify.runs import RunLock, load_torch, save_torch
from clarify.tasks import TaskSpec, check_seed, get_task
from clarify.tasks.envs import make_env

TensorOrArray = TypeVar("TensorOrArray", torch.Tensor, np.ndarray)

STEPS_PER_QUALITY = 100_000
"""Quality q keeps the first q x 100,000 transitions of each run."""
MAX_QUALITY = 10.0
"""LiRE's runs have 1M steps."""
STATE_VERSION = 1
"""Version of the work directory's checkpoint layout."""


@dataclass(frozen=True)
class SACSettings:
    """B-Pref's SAC hyperparameters (rll-research/BPref ``config/agent/sac*.yaml`` and ``scripts/``)."""

    hidden_dim: int
    """Width of every hidden layer of the actor and the critics."""
    hidden_depth: int
    """Number of hidden layers."""
    batch_size: int
    actor_lr: float
    critic_lr: float
    alpha_lr: float = 1e-4
    init_temperature: float = 0.1
    discount: float = 0.99
    tau: float = 0.005
    """Polyak rate of the target critics."""
    target_update_every: int = 2
    """Steps between target updates (B-Pref's ``critic_target_update_frequency``)."""
    warmup_steps: int = 5_000
    """Uniformly random actions before the first update (B-Pref's ``num_seed_steps``)."""
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    checkpoint_every: int = 5_000
    """Checkpoint at the first episode end after this many steps per run since the last one."""
    matmul_precision: Literal["auto", "float32", "bfloat16"] = "auto"
    """Hidden-layer matmul dtype: ``auto`` is bf16 on CPUs with native bf16 dot products (AMX or
    AVX-512-BF16; B-Pref's 1024-wide DMControl nets run several times faster) and fp32 elsewhere,
    CUDA included. Parameters, output layers, losses and Adam are fp32 always."""

    def __post_init__(self) -> None:
        positive = {
            "hidden_dim": self.hidden_dim,
            "hidden_depth": self.hidden_depth,
            "batch_size": self.batch_size,
            "target_update_every": self.target_update_every,
            "checkpoint_every": self.checkpoint_every,
        }
        for name, value in positive.items():
            if value < 1:
                raise ClarifyError(f"SAC setting {name} must be >= 1, got {value}")
        if self.warmup_steps < 0:
            raise ClarifyError(f"SAC setting warmup_steps must be >= 0, got {self.warmup_steps}")
        for name in ("actor_lr", "critic_lr", "alpha_lr", "init_temperature"):
            if not getattr(self, name) > 0:
                raise ClarifyError(f"SAC setting {name} must be > 0, got {getattr(self, name)}")
        if self.matmul_precision not in ("auto", "float32", "bfloat16"):
            raise ClarifyError(
                f"SAC setting matmul_precision must be auto, float32 or bfloat16, got {self.matmul_precision!r}"
            )
        if not (0 <= self.discount <= 1 and 0 < self.tau <= 1 and self.log_std_min < self.log_std_max):
            raise ClarifyError("SAC settings: need 0 <= discount <= 1, 0 < tau <= 1 and log_std_min < log_std_max")


SAC_SETTINGS: dict[str, SACSettings] = {
    # config/agent/sac_metaworld.yaml and scripts/{button_press,sweep_into}/run_sac.sh:
    # 3 x 256, batch 512, actor and critic lr 3e-4.
    "metaworld": SACSettings(hidden_dim=256, hidden_depth=3, batch_size=512, actor_lr=3e-4, critic_lr=3e-4),
    # config/agent/sac.yaml (2 x 1024, batch 1024) with scripts/walker_walk/run_sac.sh's lr 5e-4.
    # B-Pref ships no cheetah-run script; it gets walker's DMControl settings (docs/datasets.md).
    "dmc": SACSettings(hidden_dim=1024, hidden_depth=2, batch_size=1024, actor_lr=5e-4, critic_lr=5e-4),
}


def sac_settings(task: str | TaskSpec) -> SACSettings:
    """B-Pref's settings for ``task``'s suite."""
    spec = get_task(task) if isinstance(task, str) else task
    return SAC_SETTINGS[spec.suite]


# ----------------------------------------------------------------------------------------------
# The batched agent
# ----------------------------------------------------------------------------------------------


def stacked_apply(
    layers: Sequence[torch.Tensor], x: torch.Tensor, matmul_dtype: torch.dtype | None = None
) -> torch.Tensor:
    """A ReLU MLP stack ``x`` [S, N, in] -> [S, N, out] on explicit ``StackedMLP``-layout layers
    ([S, out, in + 1], bias last), so the caller may pass detached weights.

    With ``matmul_dtype`` (bf16 on CPUs with native bf16 dot products), the hidden layers multiply
    in that dtype (fp32 accumulation); the output layer, its input and the result stay in the
    weights' dtype, as do the gradients autograd hands to the (fp32) parameters.
    """
    last = len(layers) - 1
    for i, layer in enumerate(layers):
        weight, bias = layer[:, :, :-1].transpose(1, 2), layer[:, :, -1:].transpose(1, 2)
        if i < last and matmul_dtype is not None and matmul_dtype != layer.dtype:
            x = F.relu(torch.baddbmm(bias.to(matmul_dtype), x.to(matmul_dtype), weight.to(matmul_dtype)))
        else:
            x = torch.baddbmm(bias, x.to(layer.dtype), weight)
            if i < last:
                x = F.relu(x)
    return x


def squashed_gaussian_sample(
    head: torch.Tensor, noise: torch.Tensor, log_std_min: float, log_std_max: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """B-Pref's ``DiagGaussianActor`` + ``SquashedNormal``: from the actor's output ``head`` [..., 2A]
    (mean, raw log std) and standard normal ``noise`` [..., A], the action tanh(mean + std * noise)
    and its log-probability [...] (with the tanh correction 2 (log 2 - u - softplus(-2u)))."""
    mean, raw_log_std = head.chunk(2, dim=-1)
    log_std = log_std_min + 0.5 * (log_std_max - log_std_min) * (torch.tanh(raw_log_std) + 1)
    u = mean + log_std.exp() * noise
    log_prob = -0.5 * noise.square() - log_std - 0.5 * math.log(2 * math.pi)
    log_prob = log_prob - 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
    return torch.tanh(u), log_prob.sum(-1)


def _orthogonal_(mlp: StackedMLP, generator: torch.Generator) -> None:
    """B-Pref's ``utils.weight_init``: orthogonal weights, zero biases, every stack drawn in turn."""
    with torch.no_grad():
        for layer in mlp.layers:
            layer.zero_()
            for s in range(layer.shape[0]):
                weight = torch.empty(layer.shape[1], layer.shape[2] - 1, device=generator.device)
                torch.nn.init.orthogonal_(weight, generator=generator)
                layer[s, :, :-1] = weight.to(layer.device)


class BatchedSAC:
    """``n_runs`` independent SAC agents whose networks are stacked and updated together.

    Run r's actor is stack r of ``actor``; its twin critics are stacks 2r and 2r + 1 of ``critic``
    (and of ``critic_target``); its temperature is exp(``log_alpha[r]``). Losses are summed over
    runs, so each run's gradients are exactly its own, and Adam is elementwise: the runs do not
    interact. ``update`` takes a batch [R, B, ...] per run.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        settings: SACSettings,
        *,
        n_runs: int,
        device: torch.device | str,
        generator: torch.Generator,
    ):
        self.settings, self.n_runs, self.device = settings, n_runs, torch.device(device)
        self.obs_dim, self.act_dim = obs_dim, act_dim
        dtype = resolve_matmul_dtype(settings.matmul_precision, self.device)
        self.matmul_dtype = None if dtype == torch.float32 else dtype
        hidden = [settings.hidden_dim] * settings.hidden_depth
        self.actor = StackedMLP(n_runs, [obs_dim, *hidden, 2 * act_dim], device=self.device)
        self.critic = StackedMLP(2 * n_runs, [obs_dim + act_dim, *hidden, 1], device=self.device)
        _orthogonal_(self.actor, generator)
        _orthogonal_(self.critic, generator)
        self.critic_target = StackedMLP(2 * n_runs, [obs_dim + act_dim, *hidden, 1], device=self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.log_alpha = torch.nn.Parameter(
            torch.full((n_runs,), math.log(settings.init_temperature), device=self.device)
        )
        self.target_entropy = -float(act_dim)
        groups = [
            {"params": list(self.actor.parameters()), "lr": settings.actor_lr},
            {"params": list(self.critic.parameters()), "lr": settings.critic_lr},
            {"params": [self.log_alpha], "lr": settings.alpha_lr},
        ]
        self.optimizer = torch.optim.Adam(groups, betas=(0.9, 0.999), fused=True)
        self._target_params: list[torch.Tensor] = list(self.critic_target.parameters())
        self._online_params: list[torch.Tensor] = list(self.critic.parameters())
        self.num_updates = 0

    def _apply(self, mlp: StackedMLP, x: torch.Tensor) -> torch.Tensor:
        return stacked_apply(list(mlp.layers), x, self.matmul_dtype)

    def _critic_input(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """[R, B, D] and [R, B, A] -> [2R, B, D + A]: each run's (s, a) read by both its critics."""
        x = torch.cat([obs, actions], dim=-1)
        return x.unsqueeze(1).expand(-1, 2, -1, -1).reshape(2 * self.n_runs, *x.shape[1:])

    def _twin_min(self, q: torch.Tensor) -> torch.Tensor:
        return q.view(self.n_runs, 2, -1).amin(1)

    def sample_actions(self, obs: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """One action per run from its stochastic policy: ``obs`` [R, D] -> [R, A]."""
        with torch.no_grad():
            head = self._apply(self.actor, obs.unsqueeze(1))
            noise = torch.randn(head.shape[:-1] + (self.act_dim,), generator=generator, device=self.device)
            actions, _ = squashed_gaussian_sample(head, noise, self.settings.log_std_min, self.settings.log_std_max)
        return actions[:, 0].clamp(-1.0, 1.0)

    def losses(self, obs, actions, rewards, next_obs, not_done, noise) -> dict[str, torch.Tensor]:
        """The three SAC losses (summed over runs), each reaching only its own parameters.

        ``noise`` [2, R, B, A] is the standard normal noise of a' ~ pi(s') and of a ~ pi(s).
        """
        cfg = self.settings
        lo, hi = cfg.log_std_min, cfg.log_std_max
        alpha = self.log_alpha.exp().unsqueeze(1)  # [R, 1]
        with torch.no_grad():
            next_actions, next_log_prob = squashed_gaussian_sample(self._apply(self.actor, next_obs), noise[0], lo, hi)
            target_q = self._twin_min(self._apply(self.critic_target, self._critic_input(next_obs, next_actions)))
            target = rewards + not_done * cfg.discount * (target_q - alpha * next_log_prob)
        q = self._apply(self.critic, self._critic_input(obs, actions)).view(self.n_runs, 2, -1)
        critic_loss = (q - target.unsqueeze(1)).square().mean(-1).sum()  # B-Pref: MSE(Q1) + MSE(Q2)

        pi_actions, log_prob = squashed_gaussian_sample(self._apply(self.actor, obs), noise[1], lo, hi)
        frozen_critic = [layer.detach() for layer in self.critic.layers]
        pi_q = self._twin_min(stacked_apply(frozen_critic, self._critic_input(obs, pi_actions), self.matmul_dtype))
        actor_loss = (alpha.detach() * log_prob - pi_q).mean(-1).sum()
        alpha_loss = (alpha * (-log_prob - self.target_entropy).detach()).mean(-1).sum()
        return {"critic": critic_loss, "actor": actor_loss, "alpha": alpha_loss, "entropy": -log_prob.detach().mean()}

    def update(self, batch: torch.Tensor, generator: torch.Generator) -> dict[str, torch.Tensor]:
        """One SAC step of every run on ``batch`` [R, B, 2D + A + 2] (``pack_rows`` layout)."""
        obs, actions, rewards, next_obs, not_done = unpack_rows(batch, self.obs_dim, self.act_dim)
        noise = torch.randn((2,) + actions.shape, generator=generator, device=self.device)
        losses = self.losses(obs, actions, rewards, next_obs, not_done, noise)
        self.optimizer.zero_grad(set_to_none=False)
        (losses["critic"] + losses["actor"] + losses["alpha"]).backward()
        self.optimizer.step()
        self.num_updates += 1
        if self.num_updates % self.settings.target_update_every == 0:
            with torch.no_grad():
                torch._foreach_lerp_(self._target_params, self._online_params, self.settings.tau)
        return {k: v.detach() for k, v in losses.items()}

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "log_alpha": self.log_alpha.detach().cpu(),
            "optimizer": self.optimizer.state_dict(),
            "num_updates": self.num_updates,
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.num_updates = int(state["num_updates"])


def pack_rows(obs, actions, rewards, next_obs, not_done) -> torch.Tensor:
    """One row per transition: [s, a, r, s', 1 - done] (a minibatch is one gather)."""
    return torch.cat([obs, actions, rewards.unsqueeze(-1), next_obs, not_done.unsqueeze(-1)], dim=-1)


def unpack_rows(rows: TensorOrArray, obs_dim: int, act_dim: int) -> tuple[TensorOrArray, ...]:
    """(s, a, r, s', 1 - done) views of ``pack_rows`` rows."""
    D, A = obs_dim, act_dim
    return rows[..., :D], rows[..., D : D + A], rows[..., D + A], rows[..., D + A + 1 : 2 * D + A + 1], rows[..., -1]


# ----------------------------------------------------------------------------------------------
# Env RNG states (resume at an episode boundary: the next reset must draw what it would have)
# ----------------------------------------------------------------------------------------------


def _env_rng_state(env) -> dict:
    """The RNG states an env's next reset reads (plain ints and lists, for ``save_torch``)."""
    inner = getattr(env, "_env", None)
    state: dict = {}
    if hasattr(env, "np_random") and isinstance(env.np_random, np.random.Generator):  # MetaworldEnv
        state["np_random"] = env.np_random.bit_generator.state
        inner_rng = getattr(inner, "_np_random", None)
        if isinstance(inner_rng, np.random.Generator):
            state["inner_np_random"] = inner_rng.bit_generator.state
    task = getattr(inner, "task", None)
    if task is not None and isinstance(getattr(task, "_random", None), np.random.RandomState):  # DMCEnv
        name, keys, pos, has_gauss, cached = task._random.get_state()
        state["dmc_random"] = [str(name), [int(k) for k in keys], int(pos), int(has_gauss), float(cached)]
    return state


def _set_env_rng_state(env, state: dict) -> None:
    inner: Any = getattr(env, "_env", None)
    if "np_random" in state:
        env.np_random.bit_generator.state = state["np_random"]
    if "inner_np_random" in state:
        rng = np.random.default_rng(0)  # its state is replaced at once
        rng.bit_generator.state = state["inner_np_random"]
        inner._np_random = rng
    if "dmc_random" in state:
        name, keys, pos, has_gauss, cached = state["dmc_random"]
        inner.task._random.set_state((name, np.asarray(keys, np.uint32), pos, has_gauss, cached))


# ----------------------------------------------------------------------------------------------
# Generation
# ----------------------------------------------------------------------------------------------


def run_seeds(seed: int, n_runs: int = RUNS_PER_FILE) -> list[int]:
    """The env seed of each run of dataset seed ``seed`` (distinct 32-bit seeds)."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(n_runs)]


def resolve_steps(spec: TaskSpec, quality: float | None, steps: int | None) -> int:
    """Transitions per run: ``steps`` if given, else round(quality x 100,000) (quality defaults to the paper's)."""
    if steps is not None:
        if (
            isinstance(steps, bool)
            or not isinstance(steps, (int, np.integer))
            or not 1 <= steps <= MAX_QUALITY * STEPS_PER_QUALITY
        ):
            raise ClarifyError(
                f"steps must be an integer in [1, {int(MAX_QUALITY * STEPS_PER_QUALITY):,}], got {steps!r}"
            )
        return int(steps)
    quality = spec.paper_quality if quality is None else float(quality)
    if not (np.isfinite(quality) and 0 < quality <= MAX_QUALITY):
        raise ClarifyError(f"quality must be in (0, {MAX_QUALITY:g}] (a run has 1,000,000 steps), got {quality}")
    return max(1, round(quality * STEPS_PER_QUALITY))


class _Progress:
    """tqdm on a terminal (env steps/s and the latest episodes' return / success), plain lines otherwise."""

    def __init__(self, enabled: bool, total: int, done: int, desc: str):
        self.bar = None
        self.enabled, self.total, self.desc = enabled, total, desc
        self.start, self.start_done = time.perf_counter(), done
        if enabled and sys.stderr.isatty():
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, initial=done, desc=desc, unit="step", mininterval=1.0, smoothing=0.05)

    def update(self, n: int) -> None:
        if self.bar is not None:
            self.bar.update(n)

    def episode(self, done: int, returns: np.ndarray, success: np.ndarray | None) -> None:
        text = "return " + "/".join(f"{r:.1f}" for r in returns)
        if success is not None:
            text += " success " + "/".join(str(int(s)) for s in success)
        if self.bar is not None:
            self.bar.set_postfix_str(text, refresh=False)
        elif self.enabled:  # the rate since the previous line (warm-up steps are far faster than the rest)
            now = time.perf_counter()
            rate = (done - self.start_done) / max(now - self.start, 1e-9)
            self.start, self.start_done = now, done
            print(f"{self.desc}: {done:,}/{self.total:,} env steps, {rate:.1f} steps/s, {text}", flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _fingerprint(spec: TaskSpec, seed: int, settings: SACSettings, device: torch.device, n_runs: int) -> dict:
    """What a checkpoint must match to be resumed (the step count is free: generation is causal)."""
    return {
        "version": STATE_VERSION,
        "task": spec.name,
        "seed": seed,
        "n_runs": n_runs,
        "device": device.type,
        "matmul_dtype": str(resolve_matmul_dtype(settings.matmul_precision, device)),
        "settings": asdict(settings),
        "threads": torch.get_num_threads(),
    }


def generate_sac(
    task: str,
    quality: float | None = None,
    steps: int | None = None,
    seed: int = 0,
    device: str = "cpu",
    progress: bool = True,
    work_dir: str | os.PathLike | None = None,
    *,
    settings: SACSettings | None = None,
    n_runs: int = RUNS_PER_FILE,
    on_step: Callable[[int], None] | None = None,
) -> OfflineDataset:
    """Train ``n_runs`` SAC agents on ``task``'s true reward and return their replay buffers.

    Each run keeps ``steps`` transitions (default: round(quality x 100,000), quality defaulting to
    the task's paper quality); the dataset holds run 0's, then run 1's, then run 2's, and records
    ``quality = steps / 100,000``. ``work_dir`` (the CLI uses ``<out>.work/``) receives checkpoints
    at episode ends; a later call with the same arguments resumes from them. ``settings`` defaults
    to B-Pref's for the task's suite. ``on_step(steps_done)`` is called after every env step (for
    tests). The result depends on (task, steps, seed, settings, device type, thread count) only.
    """
    spec = get_task(task)
    n_steps = resolve_steps(spec, quality, steps)
    seed = check_seed(seed)
    settings = settings or sac_settings(spec)
    device_ = torch.device(device)
    if device_.type == "cuda" and not torch.cuda.is_available():
        raise ClarifyError("device 'cuda' requested, but torch sees no CUDA device")
    if n_runs < 1:
        raise ClarifyError(f"n_runs must be >= 1, got {n_runs}")
    work = Path(work_dir) if work_dir is not None else None
    fingerprint = _fingerprint(spec, seed, settings, device_, n_runs)

    D, A, H = spec.obs_dim, spec.act_dim, spec.horizon
    width = 2 * D + A + 2
    rows = torch.empty(n_runs, n_steps, width, device=device_)  # the replay buffers, packed
    extras = {
        "success": np.zeros((n_runs, n_steps), bool),
        "timeouts": np.zeros((n_runs, n_steps), bool),
        "qpos": np.zeros((n_runs, n_steps, spec.nq), np.float64),
        "qvel": np.zeros((n_runs, n_steps, spec.nv), np.float64),
    }
    if spec.suite == "metaworld":
        extras["variation"] = np.zeros((n_runs, n_steps), np.int16)
    resumed = _load_checkpoint(work, fingerprint, rows, extras) if work is not None else None

    envs = [make_env(spec, s) for s in run_seeds(seed, n_runs)]
    generator = torch.Generator(device=device_).manual_seed(seed)
    agent = BatchedSAC(D, A, settings, n_runs=n_runs, device=device_, generator=generator)
    t, saved = 0, 0  # steps done per run; steps covered by the work directory's chunks
    chunks: list[list[int]] = []
    last_returns = np.full(n_runs, np.nan)
    last_success = np.zeros(n_runs, bool) if spec.suite == "metaworld" else None
    if resumed is not None:
        t = saved = min(resumed["t"], n_steps)
        chunks = [list(c) for c in resumed["chunks"]]
        if t < n_steps:
            agent.load_state_dict(resumed["agent"])
            generator.set_state(resumed["generator"])
            for env, state in zip(envs, resumed["envs"]):
                _set_env_rng_state(env, state)
        last_returns = np.asarray(resumed["last_returns"], np.float64)
        if last_success is not None:
            last_success = np.asarray(resumed["last_success"], bool)

    bar = _Progress(progress, n_runs * n_steps, n_runs * t, f"sac {spec.name} seed {seed}")
    obs = np.zeros((n_runs, D), np.float32)
    ep_return = np.zeros(n_runs)
    ep_success = np.zeros(n_runs, bool)
    ep_step = 0
    not_done = torch.ones(n_runs, device=device_)
    run_index = torch.arange(n_runs, device=device_).unsqueeze(1)
    try:
        while t < n_steps:
            if ep_step == 0:
                for r, env in enumerate(envs):
                    obs[r], _ = env.reset()
                ep_return[:], ep_success[:] = 0.0, False
            obs_t = torch.from_numpy(obs).to(device_)
            if t < settings.warmup_steps:
                actions_t = torch.rand(n_runs, A, generator=generator, device=device_) * 2 - 1
            else:
                actions_t = agent.sample_actions(obs_t, generator)
            actions = actions_t.cpu().numpy()
            next_obs = np.empty_like(obs)
            rewards = np.empty(n_runs, np.float32)
            truncated = np.zeros(n_runs, bool)
            for r, env in enumerate(envs):
                extras["qpos"][r, t], extras["qvel"][r, t] = env.physics_state()
                if "variation" in extras:
                    extras["variation"][r, t] = getattr(env, "variation")
                next_obs[r], rewards[r], terminated, truncated[r], info = env.step(actions[r])
                if terminated:
                    raise RuntimeError(
                        f"{spec.name}: unexpected terminal state (the suites here end by time limit only)"
                    )
                extras["success"][r, t] = bool(info.get("success", False))
            rows[:, t] = pack_rows(
                obs_t,
                actions_t,
                torch.from_numpy(rewards).to(device_),
                torch.from_numpy(next_obs).to(device_),
                not_done,
            )
            ep_return += rewards
            ep_success |= extras["success"][:, t]
            obs = next_obs
            ep_step += 1
            t += 1
            if t > settings.warmup_steps:  # one update per step once the warm-up is over
                idx = torch.randint(t, (n_runs, settings.batch_size), generator=generator, device=device_)
                agent.update(rows[run_index, idx], generator)
            episode_over = truncated.all() or ep_step >= H
            if truncated.any() != episode_over:
                raise RuntimeError(
                    f"{spec.name}: runs out of step (episode ends {truncated.tolist()} at step {ep_step})"
                )
            bar.update(n_runs)
            if episode_over:
                extras["timeouts"][:, t - 1] = True
                ep_step = 0
                last_returns = ep_return.copy()
                if last_success is not None:
                    last_success = ep_success.copy()
                bar.episode(n_runs * t, last_returns, last_success)
                if work is not None and (t - saved >= settings.checkpoint_every or t == n_steps):
                    _save_checkpoint(
                        work, fingerprint, chunks, t, rows, extras, agent, generator, envs, last_returns, last_success
                    )
                    saved = t
            if on_step is not None:
                on_step(t)
    finally:
        bar.close()
        for env in envs:
            env.close()

    extras["timeouts"][:, -1] = True  # a run cut mid-episode ends with a truncation
    flat = rows.cpu().numpy().reshape(n_runs * n_steps, width)
    obs_, act_, rew_, next_, _ = (np.ascontiguousarray(a) for a in unpack_rows(flat, D, A))
    flat_extra = {k: v.reshape(n_runs * n_steps, *v.shape[2:]) for k, v in extras.items()}
    return OfflineDataset(
        task=spec.name,
        observations=obs_,
        next_observations=next_,
        actions=act_,
        rewards=rew_,
        terminals=np.zeros(n_runs * n_steps, bool),
        timeouts=flat_extra["timeouts"],
        success=flat_extra["success"] if spec.suite == "metaworld" else None,
        source="sac",
        quality=n_steps / STEPS_PER_QUALITY,
        seed=seed,
        qpos=flat_extra["qpos"],
        qvel=flat_extra["qvel"],
        variation=flat_extra.get("variation"),
    )


def _chunk_path(work: Path, start: int, stop: int) -> Path:
    return work / f"buffer_{start:09d}_{stop:09d}.pt"


def _save_checkpoint(work, fingerprint, chunks, stop, rows, extras, agent, generator, envs, last_returns, last_success):
    """The buffer's steps since the last chunk as a new chunk, then the state that lists it (both
    atomic, in that order: a kill in between leaves a stray chunk that the next checkpoint removes).
    Appends the chunk to ``chunks``."""
    start = chunks[-1][1] if chunks else 0
    work.mkdir(parents=True, exist_ok=True)
    chunk = {"rows": rows[:, start:stop].cpu().clone()}
    chunk.update({k: torch.from_numpy(np.ascontiguousarray(v[:, start:stop])) for k, v in extras.items()})
    save_torch(_chunk_path(work, start, stop), chunk)
    chunks.append([start, stop])
    state = {
        "fingerprint": fingerprint,
        "t": stop,
        "chunks": [list(c) for c in chunks],
        "agent": agent.state_dict(),
        "generator": generator.get_state(),
        "envs": [_env_rng_state(env) for env in envs],
        "last_returns": [float(x) for x in last_returns],
        "last_success": None if last_success is None else [bool(x) for x in last_success],
    }
    save_torch(work / "state.pt", state)
    for stale in work.glob("buffer_*.pt"):  # a chunk written by a run killed before its state
        if [int(x) for x in stale.stem.split("_")[1:]] not in state["chunks"]:
            stale.unlink(missing_ok=True)


def _load_checkpoint(work: Path, fingerprint: dict, rows: torch.Tensor, extras: dict) -> dict | None:
    """Fill ``rows``/``extras`` from the work directory's chunks and return its state, or None if there is none."""
    path = work / "state.pt"
    if not path.exists():
        return None
    state = load_torch(path)
    if state.get("fingerprint") != fingerprint:
        raise ClarifyError(
            f"{work}: holds a checkpoint of a different SAC generation (task, seed, settings, device or "
            "thread count differ); remove it or use another --out"
        )
    n_steps = rows.shape[1]
    expected = 0
    for start, stop in state["chunks"]:
        if start != expected:
            raise ClarifyError(f"{work}: buffer chunks are not contiguous at step {start}; remove the directory")
        expected = stop
        if start >= n_steps:
            continue
        chunk = load_torch(_chunk_path(work, start, stop))
        end = min(stop, n_steps)
        rows[:, start:end] = chunk["rows"][:, : end - start].to(rows.device)
        for key, value in extras.items():
            value[:, start:end] = chunk[key][:, : end - start].numpy()
    if expected != state["t"]:
        raise ClarifyError(
            f"{work}: buffer chunks end at step {expected}, the state at {state['t']}; remove the directory"
        )
    return state


def generate_sac_file(
    task: str,
    out: str | os.PathLike,
    quality: float | None = None,
    steps: int | None = None,
    seed: int = 0,
    device: str = "cpu",
    progress: bool = True,
    *,
    settings: SACSettings | None = None,
    keep_work: bool = False,
    on_step: Callable[[int], None] | None = None,
) -> OfflineDataset:
    """``generate_sac`` into the dataset file ``out``, holding a lock on it and checkpointing into
    ``<out>.work/`` (removed once the file is written, unless ``keep_work``)."""
    from clarify.data.io import check_writable, save_dataset

    out = check_writable(out)
    work = out.with_name(out.name + ".work")
    with RunLock(out, directory=False):
        dataset = generate_sac(task, quality, steps, seed, device, progress, work, settings=settings, on_step=on_step)
        save_dataset(dataset, out)
        if not keep_work:
            for path in work.glob("*"):
                path.unlink(missing_ok=True)
            work.rmdir() if work.exists() else None
    return dataset


def prefix_of_runs(dataset: OfflineDataset, steps: int) -> OfflineDataset:
    """The first ``steps`` transitions of each of a SAC file's runs: LiRE's quality q is the first
    q x 100,000 steps of each 1M-step run, and SAC's first steps do not depend on how many follow
    (tested), so this is the file ``generate_sac`` with ``steps`` makes on the machine that made
    ``dataset``, without training again. A run cut mid-episode ends with a truncation, as there."""
    if dataset.source != "sac":
        raise ClarifyError(f"only a SAC file has runs to cut (its source is {dataset.source!r})")
    n = len(dataset)
    if n % RUNS_PER_FILE:
        raise ClarifyError(f"a SAC file holds {RUNS_PER_FILE} runs of equal length; {n:,} transitions do not divide")
    per_run = n // RUNS_PER_FILE
    if not 1 <= steps <= per_run:
        raise ClarifyError(f"steps must be in [1, {per_run:,}] (the file's steps per run), got {steps:,}")

    def cut(values: np.ndarray) -> np.ndarray:
        kept = values.reshape(RUNS_PER_FILE, per_run, *values.shape[1:])[:, :steps]
        return np.ascontiguousarray(kept.reshape(RUNS_PER_FILE * steps, *values.shape[1:]))

    per_transition = ("observations", "next_observations", "actions", "rewards", "terminals", "success", "qpos",
                      "qvel", "variation")
    cuts: dict[str, Any] = {key: cut(values) for key in per_transition if (values := getattr(dataset, key)) is not None}
    timeouts = cut(dataset.timeouts).reshape(RUNS_PER_FILE, steps).copy()  # never a view of the source
    timeouts[:, -1] = True
    return replace(dataset, **cuts, timeouts=timeouts.reshape(-1), quality=steps / STEPS_PER_QUALITY)


def small_settings(task: str | TaskSpec, **overrides) -> SACSettings:
    """B-Pref's settings for ``task`` with some fields replaced (tests, benchmarks)."""
    return replace(sac_settings(task), **overrides)
