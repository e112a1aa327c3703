"""Preference Transformer (Kim et al., ICLR 2023): a non-Markovian reward with preference attention.

Model (``../shared/BASELINES.md`` 1.1-1.3), on a segment sigma = (s_1, a_1, ..., s_H, a_H):

- tokens: ``Linear(a_t) + time(t)`` and ``Linear(s_t) + time(t)`` in the order (a_t, s_t), with t
  counted from the segment start, then LayerNorm and dropout;
- a causal (GPT-2 style) pre-LN transformer with ReLU feed-forward blocks (``clarify.nets.transformer``)
  and a final LayerNorm; x_t is the output at the s_t token (it has seen s_1..s_t and a_1..a_t);
- the preference-attention layer: ``Linear(x_t) -> (q_t, k_t, r_t)``; alpha = softmax_j(q_i . k_j / sqrt(d))
  over the whole segment (bidirectional, single head, no dropout); r_t is the per-step reward;
- the segment score psi(sigma) = (1/H) sum_i sum_j alpha_ij r_j, i.e. ``sum_j w_j r_j`` with
  ``w_j = mean_i alpha_ij`` (``PreferenceTransformer.forward`` returns w; it sums to one).

This weighted sum is the ONLY score path (BASELINES.md pitfall 1: the original code's default,
``use_weighted_sum=False``, mean-pooled an MLP head instead). Deliberate differences from the
original code, each a pitfall of BASELINES.md section 4:

- attention logits are scaled by 1/sqrt(attention_dim) (the original divides by sqrt(1); pitfall 2);
- AdamW at a constant learning rate (``PTConfig.lr``) by default instead of warmup-cosine peaking at
  10x the nominal rate over a known total (pitfall 9): training here is incremental, one budget per
  round. ``lr_schedule="warmup_cosine"`` (``warmup_cosine_lr``, over each training's steps) with
  ``train_rounds="last"`` and ``epochs=10000`` is the original's schedule and length;
- every epoch covers every label, the last batch partial but never empty (pitfall 9);
- states are normalised with the dataset's mean and std (+ eps); the original feeds raw states.

Labels: FIRST -> target (1, 0), SECOND -> (0, 1), EQUAL -> (0.5, 0.5) (soft-target cross-entropy
on (psi_0, psi_1)); no_cop labels never enter the loss.

Relabelling (BASELINES.md 1.7): the reward of transition t is r_t at the last position of the
window of H steps (the training segment length, not the original's 25: pitfall 4) ending at t.
At an episode's first H - 1 steps there is no such window; instead of left-padding, the reward
is read at position tau = t - episode_start of the episode's first window. Because the
transformer is causal and r_t depends on x_t only (not on the bidirectional preference
attention), that output has seen exactly the steps episode_start..t with timesteps 0..tau, i.e.
it IS the unpadded shorter window ending at t. Windows never cross an episode start; positions
after the read one may run past an episode end (episodes shorter than H), which a causal model
never sees. The transformer therefore needs no padding mask.
"""

from __future__ import annotations

import contextlib
import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from clarify.configs import PTConfig
from clarify.data.dataset import TransitionView
from clarify.data.segments import SegmentIndex
from clarify.errors import ClarifyError
from clarify.feedback.labels import Label
from clarify.nets.normalize import state_normalizer
from clarify.nets.snapshot import TrainerSnapshot
from clarify.nets.transformer import (
    TransformerBlock,
    dropout,
    init_gpt_weights,
    use_cpu_bf16,
)


class PreferenceTransformer(nn.Module):
    """The network: (states, actions) of segments -> per-step reward, preference weights, score."""

    def __init__(self, obs_dim: int, act_dim: int, config: PTConfig):
        super().__init__()
        width = config.embed_dim
        self.p = config.dropout
        self.attention_dim = config.attention_dim
        self.state_token = nn.Linear(obs_dim, width)
        self.action_token = nn.Linear(act_dim, width)
        self.time = nn.Embedding(config.max_segment_length, width)
        self.ln_embed = nn.LayerNorm(width)
        self.blocks = nn.ModuleList(
            TransformerBlock(
                width, config.n_heads, config.ffn_multiplier * width, config.dropout, config.activation, causal=True
            )
            for _ in range(config.n_layers)
        )
        self.ln_final = nn.LayerNorm(width)
        # One projection gives the query, the key and the per-step reward (PT's 2 * 256 + 1 outputs).
        self.preference_head = nn.Linear(width, 2 * config.attention_dim + 1)

    def step_features(
        self, states: torch.Tensor, actions: torch.Tensor, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """x_t ``(n, H, D)``: the causal transformer's output at each s_t token."""
        n, horizon, _ = states.shape
        time = self.time(torch.arange(horizon, device=states.device))
        tokens = torch.stack([self.action_token(actions) + time, self.state_token(states) + time], dim=2)
        x = dropout(self.ln_embed(tokens.reshape(n, 2 * horizon, -1)), self.p, self.training, generator)
        for block in self.blocks:
            x = block(x, generator)
        return self.ln_final(x[:, 1::2])

    def step_rewards(self, features: torch.Tensor) -> torch.Tensor:
        """r_t ``(n, H)`` from x_t (the reward IQL gets; depends on steps <= t only)."""
        return F.linear(features, self.preference_head.weight[-1:], self.preference_head.bias[-1:]).squeeze(-1)

    def forward(
        self, states: torch.Tensor, actions: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``states (n, H, obs)``, ``actions (n, H, act)`` -> ``(rewards (n, H), weights (n, H), scores (n,))``.

        ``weights_j = (1/H) sum_i alpha_ij`` (each row sums to one) and ``scores = sum_j weights_j rewards_j``.
        """
        features = self.step_features(states, actions, generator)
        head = self.preference_head(features).float()
        query, key = head[..., : self.attention_dim], head[..., self.attention_dim : 2 * self.attention_dim]
        rewards = head[..., -1]
        alpha = torch.softmax(query @ key.transpose(1, 2) * self.attention_dim**-0.5, dim=-1)  # (n, H, H)
        weights = alpha.mean(dim=1)
        return rewards, weights, (weights * rewards).sum(dim=-1)


def preference_cross_entropy(scores0: torch.Tensor, scores1: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Mean soft-target cross-entropy of softmax(psi_0, psi_1) (BASELINES.md 1.4).

    ``labels``: FIRST, SECOND or EQUAL (0.5/0.5); the caller removes no_cop.
    """
    log_p = F.log_softmax(torch.stack([scores0, scores1], dim=-1), dim=-1)
    target_second = torch.where(labels == Label.EQUAL, 0.5, (labels == Label.SECOND).to(log_p.dtype))
    return -((1 - target_second) * log_p[..., 0] + target_second * log_p[..., 1]).mean()


def warmup_cosine_lr(step: int, total: int, lr: float, peak_multiplier: float, warmup_fraction: float) -> float:
    """The learning rate of step ``step`` (from 0) of ``total``: linear from ``lr`` to ``lr * peak_multiplier``
    over the first ``int(warmup_fraction * total)`` steps, then a half cosine back to ``lr`` at ``total``
    (PT's ``optax.warmup_cosine_decay_schedule(lr, 10 lr, warmup, total, end_value=lr)``)."""
    peak = lr * peak_multiplier
    warmup = int(warmup_fraction * total)
    if step < warmup:
        return lr + (peak - lr) * step / warmup
    decay = max(total - warmup, 1)
    progress = min(step - warmup, decay) / decay
    return lr + (peak - lr) * 0.5 * (1.0 + math.cos(math.pi * progress))


class PTRewardModel(TrainerSnapshot):
    """PT as a ``clarify.reward.base.RewardModel``: ``PTRewardModel(view, segments, config, device=, seed=)``."""

    ensemble_size = 1

    def __init__(
        self,
        view: TransitionView,
        segments: SegmentIndex,
        config: PTConfig | None = None,
        device: str | torch.device = "cpu",
        seed: int = 0,
    ):
        self.config = config = config or PTConfig()
        if segments.length > config.max_segment_length:
            raise ClarifyError(
                f"pt: segments have length {segments.length}, pt.max_segment_length is {config.max_segment_length}"
            )
        self.segments = segments
        self.horizon = segments.length
        self.device = torch.device(device)
        self.steps_done = 0

        self.state_mean, self.state_std = state_normalizer(view.observations, config.state_norm_eps)
        states = (np.asarray(view.observations, np.float32) - self.state_mean) / self.state_std
        self._states = torch.as_tensor(states, dtype=torch.float32, device=self.device)
        self._actions = torch.as_tensor(np.asarray(view.actions, np.float32), device=self.device)
        self._offsets = torch.arange(self.horizon, device=self.device)
        self._episode_starts = np.asarray(view.episode_starts, np.int64)
        self._episode_lengths = np.asarray(view.episode_lengths, np.int64)

        self.np_rng = np.random.default_rng(seed)
        init_generator = torch.Generator().manual_seed(seed)  # CPU init: the same weights on any device
        with torch.device("meta"):
            self.model = PreferenceTransformer(view.observations.shape[1], view.actions.shape[1], config)
        self.model.to_empty(device="cpu")
        for module in self.model.modules():
            init_gpt_weights(module, init_generator)
        self.model.to(self.device)
        self.dropout_generator = torch.Generator(device=self.device).manual_seed(seed + 1)
        fused = True if self.device.type in ("cpu", "cuda") else None
        self.optimizer = torch.optim.AdamW(
            self.model.parameters(), lr=config.lr, weight_decay=config.weight_decay, fused=fused
        )
        self.use_bf16 = use_cpu_bf16(config.bf16, self.device)

    @property
    def trains_every_round(self) -> bool:
        return self.config.train_rounds == "every"

    # -- helpers -------------------------------------------------------------------------------

    def _gather(self, starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        rows = starts[:, None] + self._offsets
        return self._states[rows], self._actions[rows]

    def _autocast(self):
        if self.use_bf16 and self.model.training:
            return torch.autocast("cpu", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _check_starts(self, starts: np.ndarray) -> None:
        valid = np.isin(starts, self.segments.starts)
        if not valid.all():
            raise ClarifyError(f"pt: {int(starts[~valid][0])} is not a valid segment start for this dataset")

    # -- RewardModel ---------------------------------------------------------------------------

    def train(self, queries: np.ndarray, labels: np.ndarray) -> dict[str, float]:
        """``config.epochs`` shuffled passes over every FIRST / SECOND / EQUAL label (no_cop ignored)."""
        queries = np.asarray(queries, np.int64).reshape(-1, 2)
        labels = np.asarray(labels).reshape(-1)
        if len(queries) != len(labels):
            raise ClarifyError(f"pt: {len(queries)} queries but {len(labels)} labels")
        known = np.isin(labels, [int(label) for label in Label])
        if not known.all():
            raise ClarifyError(f"pt: unknown label value(s) {sorted(set(labels[~known].tolist()))}")
        self._check_starts(queries.reshape(-1))
        usable = labels != Label.NO_COP
        n = int(usable.sum())
        metrics = {"reward_loss": float("nan"), "reward_train_accuracy": float("nan"), "reward_labels_used": n}
        if n == 0 or self.config.epochs == 0:
            return metrics
        pairs = torch.as_tensor(queries[usable], device=self.device)
        targets = torch.as_tensor(labels[usable].astype(np.int64), device=self.device)
        config = self.config
        batch = config.batch_size
        total = config.epochs * -(-n // batch)
        step = 0
        self.model.train()
        epoch_loss = torch.zeros((), device=self.device)
        for _ in range(config.epochs):
            order = torch.as_tensor(self.np_rng.permutation(n), device=self.device)
            epoch_loss = torch.zeros((), device=self.device)
            for begin in range(0, n, batch):
                idx = order[begin : begin + batch]
                if config.lr_schedule == "warmup_cosine":
                    for group in self.optimizer.param_groups:
                        group["lr"] = warmup_cosine_lr(
                            step, total, config.lr, config.lr_peak_multiplier, config.lr_warmup_fraction
                        )
                step += 1
                loss = self._loss(pairs[idx], targets[idx])
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                self.steps_done += 1
                epoch_loss += loss.detach() * len(idx)
        metrics["reward_loss"] = float(epoch_loss) / n
        metrics["reward_train_accuracy"] = self.accuracy(queries, labels)
        return metrics

    def _loss(self, pairs: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
        """Cross-entropy of one batch; both segments of every pair go through the model in one pass."""
        states, actions = self._gather(pairs.T.reshape(-1))
        with self._autocast():
            _, _, scores = self.model(states, actions, self.dropout_generator)
        scores0, scores1 = scores.float().view(2, -1)
        return preference_cross_entropy(scores0, scores1, targets)

    @torch.no_grad()
    def accuracy(self, queries: np.ndarray, labels: np.ndarray) -> float:
        """Fraction of the FIRST / SECOND labels whose preferred segment gets the higher score."""
        strict = (labels == Label.FIRST) | (labels == Label.SECOND)
        if not strict.any():
            return float("nan")
        scores = self.predict_segment_returns(np.asarray(queries)[strict].reshape(-1)).reshape(-1, 2)
        return float(((scores[:, 1] > scores[:, 0]) == (labels[strict] == Label.SECOND)).mean())

    @torch.no_grad()
    def segment_outputs(self, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Eval-mode ``(rewards (n, H), weights (n, H), scores (n,))`` of the segments at ``starts`` (fp32)."""
        starts = np.asarray(starts, np.int64).reshape(-1)
        self._check_starts(starts)
        was_training = self.model.training
        self.model.eval()
        outputs: list[list[torch.Tensor]] = [[], [], []]
        for begin in range(0, len(starts), self.config.relabel_batch):
            chunk = torch.as_tensor(starts[begin : begin + self.config.relabel_batch], device=self.device)
            for out, value in zip(outputs, self.model(*self._gather(chunk))):
                out.append(value.cpu())
        self.model.train(was_training)
        if not len(starts):
            return (
                np.zeros((0, self.horizon), np.float32),
                np.zeros((0, self.horizon), np.float32),
                np.zeros(0, np.float32),
            )
        rewards, weights, scores = (torch.cat(out).numpy() for out in outputs)
        return rewards, weights, scores

    def predict_segment_returns(self, starts: np.ndarray) -> np.ndarray:
        """psi of each segment (eval mode): the preference-weighted mean of its per-step rewards."""
        return self.segment_outputs(starts)[2]

    def disagreement(self, queries: np.ndarray) -> np.ndarray:
        raise ClarifyError("pt has no ensemble; use a uniform selector")

    def relabel_windows(self) -> tuple[np.ndarray, np.ndarray]:
        """For every transition t: the start of the window whose output at ``position[t]`` is r_t, and that
        position. Full windows end at t; an episode's first H - 1 steps use the episode's first window."""
        n = int(self._episode_lengths.sum())
        t = np.arange(n, dtype=np.int64)
        episode_start = np.repeat(self._episode_starts, self._episode_lengths)
        offset = t - episode_start
        window_start = np.where(offset >= self.horizon - 1, t - (self.horizon - 1), episode_start)
        return window_start, t - window_start

    @torch.no_grad()
    def relabel(self) -> np.ndarray:
        """Reward ``(N,)`` of every transition: r_t at the last step of the H-step window ending at t (fp32)."""
        window_start, position = self.relabel_windows()
        # One forward per distinct window: all of an episode's first H steps share its first window.
        unique_starts, which = np.unique(window_start, return_inverse=True)
        last_row = len(self._states) - 1
        was_training = self.model.training
        self.model.eval()
        rewards = []
        for begin in range(0, len(unique_starts), self.config.relabel_batch):
            chunk = torch.as_tensor(unique_starts[begin : begin + self.config.relabel_batch], device=self.device)
            # Rows past the dataset's end only occur after the read position (short last episode): never seen.
            rows = (chunk[:, None] + self._offsets).clamp_(max=last_row)
            features = self.model.step_features(self._states[rows], self._actions[rows])
            rewards.append(self.model.step_rewards(features).cpu())
        self.model.train(was_training)
        per_window = torch.cat(rewards).numpy() if rewards else np.zeros((0, self.horizon), np.float32)
        return per_window[which.reshape(-1), position].astype(np.float32)

    # -- checkpoints ---------------------------------------------------------------------------

    snapshot_name = "pt"

    def _stateful(self) -> dict:
        return {"model": self.model, "optimizer": self.optimizer}
