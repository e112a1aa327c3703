"""OPPO (Kang et al., ICML 2023): offline preference-guided policy optimisation, learnt from the run's labels.

No reward model and no IQL: a hindsight encoder z = I_theta(tau) maps a trajectory segment to an
embedding, a z-conditioned policy pi(a | s, z) must reproduce the segment's actions from z (the
hindsight-information-matching objective), a triplet loss arranges z-space by preference around a
learned optimal embedding z*, and the policy is finally played conditioned on z*
(``../shared/BASELINES.md`` section 2).

Networks (all on ``clarify.nets.transformer``; pre-LN, ReLU, dropout from an explicit generator):

- encoder: tokens ``Linear(s_t) + time(t)``, ``Linear(a_t) + time(t)`` (state first, absolute
  in-episode timesteps), LayerNorm, dropout, bidirectional blocks, final LayerNorm, the MEAN over
  the segment's tokens (the original sums, which scales with K: pitfall 3), ``Linear -> z``;
  ``oppo.pooling=sum`` and ``oppo.encoder_norm=post`` (post-LN blocks, no final LayerNorm) give
  the original's BERT encoder instead;
- policy: tokens ``(z, s_t, a_t)`` per step, each ``Linear + time(t)``, the same z repeated at
  EVERY step, causal blocks, final LayerNorm, ``a_t = tanh(Linear(h at the s_t token))``.

One update (BASELINES.md 2.4, the scripted variant's losses on this project's budget):

1. ``recon_batch_size`` random dataset segments of K steps give L_rec = MSE(pi(s, z(tau)), a) and
   ``batch_size`` labelled pairs, drawn with replacement from the FIRST / SECOND answers of the
   run (no_cop and EQUAL are not triplets), give L_pref = mean max(0, |z* - z+| - |z* - z-| + 1);
   L_norm = mean (|z| - 1)^2 over every embedding of the step;
2. encoder and policy: minimise L_rec + alpha L_pref (z* detached) + beta L_norm, gradient norms
   clipped separately, AdamW each, the policy with OPPO's linear learning-rate warmup;
3. z*: recompute z+ and z- with the updated encoder (no gradient, still in train mode) and take an
   AdamW step on L_pref with respect to z* only.

Deliberate differences from the original code: supervision is the budgeted labels only (issue
10.4; the original regenerates labels every step: pitfall 2); at evaluation z* conditions every
context position exactly as z did in training (the original left-pads z with zeros: pitfall 1);
an episode's first K - 1 steps play with the shorter context of the steps so far (the causal
policy then computes exactly what it computed on a training segment starting at an episode start).

Evaluation: ``OPPOPolicy`` is a ``ContextPolicy``: it keeps, for every env of the evaluator
(keyed by the env id the evaluator passes), the last K states and actions of the env's episode, and
forgets them exactly when the evaluator marks that env's observation as an episode start. Nothing is
inferred from the batch size or the step count (episodes stopped at their first success, and envs
dropped once no episode is left, change both).
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from clarify.configs import OPPOConfig
from clarify.data.dataset import TransitionView
from clarify.data.segments import SegmentIndex
from clarify.errors import ClarifyError
from clarify.feedback.labels import Label
from clarify.nets.normalize import state_normalizer
from clarify.nets.snapshot import TrainerSnapshot
from clarify.nets.transformer import TransformerBlock, dropout, init_gpt_weights, use_cpu_bf16
from clarify.policy.base import ContextPolicy, Evaluate, LabelledPairs, PolicyResult
from clarify.policy.loop import LoopState, run_updates

LOSS_NAMES = ("loss", "recon", "pref", "norm", "z_star_pref")


# ----------------------------------------------------------------------------------------------
# Losses


def triplet_loss(anchor: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor, margin: float) -> torch.Tensor:
    """Mean of max(0, |anchor - positive|_2 - |anchor - negative|_2 + margin); 0 for an empty batch.

    ``anchor`` (z*) may be ``(dim,)`` (broadcast) or ``(n, dim)``.
    """
    if len(positive) == 0:
        return positive.new_zeros(())
    closer = torch.linalg.vector_norm(anchor - positive, dim=-1)
    farther = torch.linalg.vector_norm(anchor - negative, dim=-1)
    return F.relu(closer - farther + margin).mean()


def norm_loss(z: torch.Tensor) -> torch.Tensor:
    """Mean of (|z|_2 - 1)^2: keeps embeddings near the unit sphere (OPPO's phi-norm loss)."""
    return (torch.linalg.vector_norm(z, dim=-1) - 1.0).square().mean()


# ----------------------------------------------------------------------------------------------
# Networks


def _blocks(config: OPPOConfig, causal: bool, norm: str = "pre") -> nn.ModuleList:
    width = config.hidden_dim
    return nn.ModuleList(
        TransformerBlock(
            width, config.n_heads, config.ffn_multiplier * width, config.dropout, config.activation, causal, norm
        )
        for _ in range(config.n_layers)
    )


class HindsightEncoder(nn.Module):
    """I_theta, BERT-like: a segment's (s_t, a_t) tokens with absolute timesteps -> z ``(n, embedding_dim)``.

    ``config.encoder_norm`` picks pre-LN blocks and a final LayerNorm ("pre") or BERT's post-LN blocks,
    whose last LayerNorm ends the stack ("post"); ``config.pooling`` the mean or the sum of the 2K tokens.
    """

    def __init__(self, obs_dim: int, act_dim: int, config: OPPOConfig):
        super().__init__()
        self.p = config.dropout
        self.pooling = config.pooling
        self.state_token = nn.Linear(obs_dim, config.hidden_dim)
        self.action_token = nn.Linear(act_dim, config.hidden_dim)
        self.time = nn.Embedding(config.max_timestep, config.hidden_dim)
        self.ln_embed = nn.LayerNorm(config.hidden_dim)
        self.blocks = _blocks(config, causal=False, norm=config.encoder_norm)
        post = config.encoder_norm == "post"
        self.ln_final: nn.Module = nn.Identity() if post else nn.LayerNorm(config.hidden_dim)
        self.to_z = nn.Linear(config.hidden_dim, config.embedding_dim)

    def pooled(
        self,
        states: torch.Tensor,
        actions: torch.Tensor,
        timesteps: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """The segment's 2K output tokens pooled into one ``(n, hidden_dim)`` vector (before ``to_z``)."""
        n, length, _ = states.shape
        time = self.time(timesteps)
        tokens = torch.stack([self.state_token(states) + time, self.action_token(actions) + time], dim=2)
        x = dropout(self.ln_embed(tokens.reshape(n, 2 * length, -1)), self.p, self.training, generator)
        for block in self.blocks:
            x = block(x, generator)
        x = self.ln_final(x)
        return x.sum(dim=1) if self.pooling == "sum" else x.mean(dim=1)

    def forward(
        self,
        states: torch.Tensor,
        actions: torch.Tensor,
        timesteps: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        return self.to_z(self.pooled(states, actions, timesteps, generator))


class ConditionedPolicy(nn.Module):
    """The DT-like policy: tokens (z, s_t, a_t) per step, causal; a_t is read at the s_t token (it sees z,
    s_1..s_t and a_1..a_{t-1}, never a_t)."""

    def __init__(self, obs_dim: int, act_dim: int, config: OPPOConfig):
        super().__init__()
        self.p = config.dropout
        self.z_token = nn.Linear(config.embedding_dim, config.hidden_dim)
        self.state_token = nn.Linear(obs_dim, config.hidden_dim)
        self.action_token = nn.Linear(act_dim, config.hidden_dim)
        self.time = nn.Embedding(config.max_timestep, config.hidden_dim)
        self.ln_embed = nn.LayerNorm(config.hidden_dim)
        self.blocks = _blocks(config, causal=True)
        self.ln_final = nn.LayerNorm(config.hidden_dim)
        self.to_action = nn.Linear(config.hidden_dim, act_dim)

    def forward(
        self,
        z: torch.Tensor,
        states: torch.Tensor,
        actions: torch.Tensor,
        timesteps: torch.Tensor,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """``z (n, emb)`` or ``(emb,)`` (one z for all), ``states (n, K, obs)``, ``actions (n, K, act)``,
        ``timesteps (n, K)`` -> predicted actions ``(n, K, act)``."""
        n, length, _ = states.shape
        time = self.time(timesteps)
        z_tokens = self.z_token(z).expand(n, -1).unsqueeze(1) + time  # the same z at every step
        tokens = torch.stack([z_tokens, self.state_token(states) + time, self.action_token(actions) + time], dim=2)
        x = dropout(self.ln_embed(tokens.reshape(n, 3 * length, -1)), self.p, self.training, generator)
        for block in self.blocks:
            x = block(x, generator)
        return torch.tanh(self.to_action(self.ln_final(x[:, 1::3])))


# ----------------------------------------------------------------------------------------------
# The policy played at evaluation


class OPPOPolicy(ContextPolicy):
    """pi(a | s, z*) with a context of the last K steps per env (the module docstring, "Evaluation")."""

    def __init__(
        self,
        policy: ConditionedPolicy,
        z_star: torch.Tensor,
        state_mean: np.ndarray,
        state_std: np.ndarray,
        context_length: int,
        max_timestep: int,
    ):
        self.policy = policy
        self.z_star = z_star
        self.state_mean, self.state_std = state_mean, state_std
        self.context_length, self.max_timestep = context_length, max_timestep
        self.device = z_star.device
        self.obs_dim = policy.state_token.in_features
        self.act_dim = policy.to_action.out_features
        self._reset_all(0)

    def _reset_all(self, n: int) -> None:
        k = self.context_length
        self._states = torch.zeros(n, k, self.obs_dim, device=self.device)
        self._actions = torch.zeros(n, k, self.act_dim, device=self.device)
        self._timesteps = torch.zeros(n, k, dtype=torch.int64, device=self.device)
        self._steps = np.zeros(n, np.int64)  # steps played in each env's current episode
        self._started = np.zeros(n, bool)  # the env has begun an episode

    def _grow(self, n: int) -> None:
        """Room for envs 0..n-1, keeping the contexts of the envs already seen."""
        old = (self._states, self._actions, self._timesteps, self._steps, self._started)
        self._reset_all(n)
        m = len(old[3])
        self._states[:m], self._actions[:m], self._timesteps[:m] = old[:3]
        self._steps[:m], self._started[:m] = old[3:]

    def reset(self) -> None:
        """Forget every context (every env must then start an episode)."""
        self._reset_all(0)

    @torch.no_grad()
    def act(self, observations: np.ndarray, env_ids: np.ndarray, episode_start: np.ndarray) -> np.ndarray:
        """Deterministic actions ``(n, act_dim)`` for one observation per env; updates each env's context.

        ``env_ids`` (n,) names the env of each row (distinct; any order, any subset of the envs) and
        ``episode_start`` (n,) bool marks the rows whose observation is an episode's first: those envs
        forget their context before acting.
        """
        observations = np.asarray(observations, np.float32)
        n = len(observations)
        slots = np.asarray(env_ids, np.int64).reshape(n)
        restart = np.asarray(episode_start, bool).reshape(n)
        if len(np.unique(slots)) != n or (n and slots.min() < 0):
            raise ClarifyError(f"oppo: env_ids must be distinct non-negative ids, got {slots.tolist()}")
        if n and slots.max() >= len(self._steps):
            self._grow(int(slots.max()) + 1)
        self._started[slots[restart]] = True
        if not self._started[slots].all():
            raise ClarifyError(f"oppo: env {int(slots[~self._started[slots]][0])} acts before its episode started")
        self._steps[slots[restart]] = 0
        index = torch.as_tensor(slots, device=self.device)
        states, actions, timesteps = self._states[index], self._actions[index], self._timesteps[index]
        steps = torch.as_tensor(self._steps[slots], device=self.device)
        k = self.context_length
        full = steps >= k
        if bool(full.any()):  # slide the window of envs that already hold K steps
            for buffer in (states, actions, timesteps):
                buffer[full] = buffer[full].roll(-1, dims=1)
        fresh = steps == 0
        if bool(fresh.any()):  # a new episode: forget the old context
            states[fresh], actions[fresh], timesteps[fresh] = 0.0, 0.0, 0
        position = steps.clamp(max=k - 1)
        rows = torch.arange(n, device=self.device)
        normalized = (observations - self.state_mean) / self.state_std
        states[rows, position] = torch.as_tensor(normalized, device=self.device)
        actions[rows, position] = 0.0  # a_t is not seen by the s_t token (causal), any value works
        timesteps[rows, position] = steps.clamp(max=self.max_timestep - 1)
        was_training = self.policy.training
        self.policy.eval()
        chosen = self.policy(self.z_star, states, actions, timesteps)[rows, position]
        self.policy.train(was_training)
        actions[rows, position] = chosen
        self._states[index], self._actions[index], self._timesteps[index] = states, actions, timesteps
        self._steps[slots] += 1
        return chosen.float().cpu().numpy()

    def state_dict(self) -> dict:
        return {
            "policy": copy.deepcopy(self.policy.state_dict()),
            "z_star": self.z_star.detach().clone(),
            "state_mean": torch.from_numpy(np.asarray(self.state_mean).copy()),
            "state_std": torch.from_numpy(np.asarray(self.state_std).copy()),
        }


# ----------------------------------------------------------------------------------------------
# The learner


class OPPOLearner(TrainerSnapshot):
    """OPPO as a ``PolicyLearner[LabelledPairs]``: ``OPPOLearner(view, segments, config, device=, seed=)``.

    ``segments`` is the run's SegmentIndex (the labelled queries' starts); reconstruction segments
    are drawn from it too. Its length H must equal ``config.context_length`` (the paper's K = H = 50):
    the policy is trained on z of K-step segments and played on z*, which the triplets place among
    z of the labelled H-step segments, so both must be embeddings of segments of one length.
    """

    def __init__(
        self,
        view: TransitionView,
        segments: SegmentIndex,
        config: OPPOConfig | None = None,
        device: str | torch.device = "cpu",
        seed: int = 0,
    ):
        self.config = config = config or OPPOConfig()
        if segments.length != config.context_length:
            raise ClarifyError(
                f"oppo: segments have length {segments.length}, oppo.context_length is {config.context_length}"
            )
        self.segments = segments
        self.device = torch.device(device)
        self.seed = seed
        timesteps = view.timesteps
        if int(timesteps.max()) >= config.max_timestep:
            raise ClarifyError(
                f"oppo: episodes reach timestep {int(timesteps.max())}, but oppo.max_timestep is {config.max_timestep}"
            )

        self.state_mean, self.state_std = state_normalizer(view.observations, config.state_norm_eps)
        states = (np.asarray(view.observations, np.float32) - self.state_mean) / self.state_std
        self._states = torch.as_tensor(states, dtype=torch.float32, device=self.device)
        self._actions = torch.as_tensor(np.asarray(view.actions, np.float32), device=self.device)
        self._timesteps = torch.as_tensor(timesteps, dtype=torch.int64, device=self.device)
        obs_dim, act_dim = view.observations.shape[1], view.actions.shape[1]

        init_generator = torch.Generator().manual_seed(seed)  # CPU init: the same weights on any device
        with torch.device("meta"):
            self.encoder = HindsightEncoder(obs_dim, act_dim, config)
            self.policy = ConditionedPolicy(obs_dim, act_dim, config)
        for module in (self.encoder, self.policy):
            module.to_empty(device="cpu")
            for sub in module.modules():
                init_gpt_weights(sub, init_generator)
            module.to(self.device)
        z_star = torch.randn(config.embedding_dim, generator=init_generator) * config.z_star_init_std
        self.z_star = nn.Parameter(z_star.to(self.device))

        fused = True if self.device.type in ("cpu", "cuda") else None
        self.encoder_optimizer, self.policy_optimizer, self.z_star_optimizer = (
            torch.optim.AdamW(params, lr=lr, weight_decay=config.weight_decay, fused=fused)
            for params, lr in (
                (self.encoder.parameters(), config.lr),
                (self.policy.parameters(), config.lr),
                ([self.z_star], config.z_star_lr),
            )
        )
        self.np_rng = np.random.default_rng(seed)
        self.dropout_generator = torch.Generator(device=self.device).manual_seed(seed + 1)
        self.use_bf16 = use_cpu_bf16(config.bf16, self.device)
        self.steps_done = 0

    # -- pieces --------------------------------------------------------------------------------

    def _gather(self, starts: torch.Tensor, length: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        rows = starts[:, None] + torch.arange(length, device=self.device)
        return self._states[rows], self._actions[rows], self._timesteps[rows]

    def _autocast(self):
        if self.use_bf16:
            return torch.autocast("cpu", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _triplets(self, queries: np.ndarray, labels: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """(preferred, other) segment starts of every FIRST / SECOND answer."""
        queries = np.asarray(queries, np.int64).reshape(-1, 2)
        labels = np.asarray(labels).reshape(-1)
        if len(queries) != len(labels):
            raise ClarifyError(f"oppo: {len(queries)} queries but {len(labels)} labels")
        known = np.isin(labels, [int(label) for label in Label])
        if not known.all():
            raise ClarifyError(f"oppo: unknown label value(s) {sorted(set(labels[~known].tolist()))}")
        valid = np.isin(queries, self.segments.starts)
        if not valid.all():
            raise ClarifyError(f"oppo: {int(queries[~valid][0])} is not a valid segment start for this dataset")
        strict = (labels == Label.FIRST) | (labels == Label.SECOND)
        second = labels[strict] == Label.SECOND
        pairs = queries[strict]
        preferred = np.where(second, pairs[:, 1], pairs[:, 0])
        other = np.where(second, pairs[:, 0], pairs[:, 1])
        return torch.as_tensor(preferred, device=self.device), torch.as_tensor(other, device=self.device)

    def update(self, preferred: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
        """One alternating update (module docstring, steps 1-3); returns the ``LOSS_NAMES`` values."""
        config = self.config
        k = config.context_length
        recon_starts = torch.as_tensor(self.segments.sample(self.np_rng, config.recon_batch_size), device=self.device)
        has_pairs = len(preferred) > 0
        if has_pairs:
            pick = torch.as_tensor(self.np_rng.integers(len(preferred), size=config.batch_size), device=self.device)
            labelled = torch.cat([preferred[pick], other[pick]])
        self.encoder.train()
        self.policy.train()
        generator = self.dropout_generator
        # One packed encoder pass: the random segments first, then the preferred and the other ones.
        encoded = torch.cat([recon_starts, labelled]) if has_pairs else recon_starts
        states, actions, timesteps = self._gather(encoded, k)
        n_recon = len(recon_starts)
        with self._autocast():
            z_all = self.encoder(states, actions, timesteps, generator)
            predicted = self.policy(
                z_all[:n_recon], states[:n_recon], actions[:n_recon], timesteps[:n_recon], generator
            )
        z_all = z_all.float()
        recon = F.mse_loss(predicted.float(), actions[:n_recon])
        norm = norm_loss(z_all)
        z_plus, z_minus = z_all[n_recon:].chunk(2) if has_pairs else (z_all[:0], z_all[:0])
        pref = triplet_loss(self.z_star.detach(), z_plus, z_minus, config.margin)
        loss = recon + config.alpha * pref + config.beta * norm

        warmup = min((self.steps_done + 1) / config.warmup_steps, 1.0) if config.warmup_steps else 1.0
        for group in self.policy_optimizer.param_groups:
            group["lr"] = config.lr * warmup
        self.encoder_optimizer.zero_grad(set_to_none=True)
        self.policy_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.encoder.parameters(), config.grad_clip, foreach=True)
        torch.nn.utils.clip_grad_norm_(self.policy.parameters(), config.grad_clip, foreach=True)
        self.encoder_optimizer.step()
        self.policy_optimizer.step()

        z_star_pref = torch.zeros((), device=self.device)
        if has_pairs:
            with torch.no_grad(), self._autocast():
                z_new = self.encoder(*self._gather(labelled, k), generator).float()
            z_plus, z_minus = z_new.chunk(2)
            z_star_pref = triplet_loss(self.z_star, z_plus, z_minus, config.margin)
            self.z_star_optimizer.zero_grad(set_to_none=True)
            z_star_pref.backward()
            self.z_star_optimizer.step()
        self.steps_done += 1
        return torch.stack([loss.detach(), recon.detach(), pref.detach(), norm.detach(), z_star_pref.detach()])

    def current_policy(self) -> OPPOPolicy:
        """The live policy conditioned on the live z* (shares their tensors)."""
        return OPPOPolicy(
            self.policy,
            self.z_star.detach(),
            self.state_mean,
            self.state_std,
            self.config.context_length,
            self.config.max_timestep,
        )

    # -- PolicyLearner -------------------------------------------------------------------------

    def learn(
        self,
        pairs: LabelledPairs,
        /,
        evaluate: Evaluate,
        on_eval: Callable[[int, float, dict], None],
        resume: dict | None = None,
        on_checkpoint: Callable[[dict], None] | None = None,
        progress: bool = False,
    ) -> PolicyResult:
        """``config.num_updates`` updates from the run's labelled pairs (OPPO has no reward); evaluates every
        ``eval_every`` updates and after the last, then checkpoints."""
        config = self.config
        preferred, other = self._triplets(pairs.queries, pairs.labels)
        curve: list[tuple[int, float]] = []
        if resume is not None:
            self.load_state_dict(resume)
            curve = [(int(step), float(score)) for step, score in resume["curve"]]
        loop = LoopState(LOSS_NAMES, step=self.steps_done, curve=curve)

        def checkpoint(loop: LoopState) -> dict:
            return {**self.state_dict(), "step": loop.step, "curve": [list(point) for point in loop.curve]}

        # Losses are averaged between evaluations (log_every = eval_every), so a checkpoint, taken at
        # an evaluation, never holds a partial sum.
        run_updates(
            lambda: self.update(preferred, other), loop,
            num_updates=config.num_updates, eval_every=config.eval_every, log_every=config.eval_every,
            device=self.device, evaluate=lambda step: evaluate(self.current_policy()), on_eval=on_eval,
            checkpoint=checkpoint, on_checkpoint=on_checkpoint, name="oppo", progress=progress,
        )
        snapshot = OPPOPolicy(
            copy.deepcopy(self.policy).eval(),
            self.z_star.detach().clone(),
            self.state_mean,
            self.state_std,
            config.context_length,
            config.max_timestep,
        )
        return PolicyResult(policy=snapshot, curve=loop.curve)

    # -- checkpoints ---------------------------------------------------------------------------

    snapshot_name = "oppo"

    def _stateful(self) -> dict:
        return {"encoder": self.encoder, "policy": self.policy, "encoder_optimizer": self.encoder_optimizer,
                "policy_optimizer": self.policy_optimizer, "z_star_optimizer": self.z_star_optimizer}

    def state_dict(self) -> dict:
        return {**super().state_dict(), "z_star": self.z_star.detach().clone()}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        with torch.no_grad():
            self.z_star.copy_(state["z_star"])
