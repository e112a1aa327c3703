"""Training and using CLARIFY's embedding (Section 4.3, Eq. total_loss).

One step of ``EncoderTrainer.train``:

1. draw ``batch_size`` labelled queries from D_p (with replacement) and ``recon_batch_size``
   random segments of the dataset (tau ~ D, as in Eq. recon and the reference code's BDT batch);
2. embed all of these segments in ONE encoder pass (packed batch);
3. L_recon: decode the random segments' actions from their embeddings and states;
   L_norm: over every embedding of the step;
   L_amb: the batch's clearly distinguished pairs (p in {0, 1}) against the rest: no_cop, and
   B-Pref's "equal" answers (label 3), which the paper's definition leaves out of "clearly
   distinguished" (p in {0, 1}) and which say the two segments perform alike -- exactly the pairs
   Section 4.1 wants close. (For the clarity counts and the selector's rho an "equal" is an
   answer, not a skip.)
   L_quad: every ordered pair (i, j) of the batch's clear queries that are two DIFFERENT queries
   (queries are drawn with replacement, so positions i != j can hold the same query; such a pair
   would collapse Eq. loss_quad to an extra L_amb push), each oriented as (preferred, other);
4. Eq. total_loss, backward, global grad-norm clip, AdamW (linear lr warm-up over
   ``lr_warmup_steps`` steps, counted over the trainer's whole life, as in the authors' code).

States are normalised with the dataset's mean and std (+ eps) for training and for ``embed``
alike, and every segment carries its true in-episode timesteps (NOTES.md, "Embeddings for
selection"). All randomness comes from the trainer's own numpy and torch generators.
"""

from __future__ import annotations

import contextlib

import numpy as np
import torch

from clarify.data.dataset import TransitionView
from clarify.data.segments import SegmentIndex
from clarify.embedding.encoder import EncoderConfig, EncoderDecoder
from clarify.embedding.losses import (
    ambiguity_loss,
    norm_loss,
    ordered_pairs,
    quadrilateral_loss,
    recon_loss,
    total_loss,
)
from clarify.errors import ClarifyError
from clarify.feedback.buffer import PreferenceBuffer
from clarify.feedback.labels import Label
from clarify.nets.normalize import state_normalizer
from clarify.nets.precision import cpu_bf16_support
from clarify.nets.snapshot import TrainerSnapshot

LOSS_NAMES = ("loss", "recon", "amb", "quad", "norm", "z_norm")
"""What ``train`` returns (means over its steps); ``z_norm`` is the mean ||z|| of the random dataset segments."""


def query_identity(start0: np.ndarray, start1: np.ndarray) -> np.ndarray:
    """One integer per query, equal for queries over the same two segments (in either order)."""
    pairs = np.sort(np.stack([np.asarray(start0, np.int64), np.asarray(start1, np.int64)], axis=1), axis=1)
    return np.unique(pairs, axis=0, return_inverse=True)[1].reshape(-1)


class EncoderTrainer(TrainerSnapshot):
    """Holds the encoder/decoder, AdamW, the state normalisation and the generators."""

    def __init__(
        self,
        view: TransitionView,
        segments: SegmentIndex,
        config: EncoderConfig,
        device: str | torch.device = "cpu",
        seed: int = 0,
    ):

        if segments.length != config.segment_length:
            raise ClarifyError(
                f"encoder: segments have length {segments.length}, config.segment_length is {config.segment_length}"
            )
        self.config = config
        self.segments = segments
        self.device = torch.device(device)
        self.seed = seed
        self.steps_done = 0

        timesteps = view.timesteps
        if int(timesteps.max()) >= config.max_timestep:
            raise ClarifyError(
                f"encoder: episodes reach timestep {int(timesteps.max())}, "
                f"but config.max_timestep is {config.max_timestep}"
            )
        self.state_mean, self.state_std = state_normalizer(view.observations, config.state_norm_eps)
        # The whole dataset lives on the device, so a batch is one gather there (no host copies).
        self._states = torch.as_tensor(self.normalize_states(view.observations), device=self.device)
        self._actions = torch.as_tensor(np.asarray(view.actions, np.float32), device=self.device)
        self._timesteps = torch.as_tensor(timesteps, dtype=torch.int64, device=self.device)
        self._offsets = torch.arange(config.segment_length, device=self.device)

        self.np_rng = np.random.default_rng(seed)
        init_generator = torch.Generator().manual_seed(seed)  # CPU init: same weights on any device
        self.model = EncoderDecoder(view.observations.shape[1], view.actions.shape[1], config, init_generator)
        self.model.to(self.device)
        self.dropout_generator = torch.Generator(device=self.device).manual_seed(seed + 1)
        self.optimizer = torch.optim.AdamW(
            self.model.parameters(), lr=config.lr, weight_decay=config.weight_decay,
            fused=True if self.device.type in ("cpu", "cuda") else None,
        )
        self.use_bf16 = self.device.type == "cpu" and (
            config.bf16 == "on" or (config.bf16 == "auto" and cpu_bf16_support() is not None)
        )

    # ------------------------------------------------------------------------------------------

    def normalize_states(self, observations: np.ndarray) -> np.ndarray:
        """The one state normalisation used for training and for embedding."""
        return ((np.asarray(observations, np.float32) - self.state_mean) / self.state_std).astype(np.float32)

    def _gather(self, starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        rows = starts[:, None] + self._offsets
        return self._states[rows], self._actions[rows], self._timesteps[rows]

    def _autocast(self):
        if self.use_bf16:
            return torch.autocast("cpu", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    # ------------------------------------------------------------------------------------------

    def train(self, buffer: PreferenceBuffer, steps: int, progress: bool = False) -> dict:
        """``steps`` gradient steps on Eq. total_loss; returns the mean of each loss over the steps.

        With an empty buffer only L_recon and L_norm are trained (no preference to learn from).
        """
        config = self.config
        labels_all = np.asarray(buffer.label)
        known = np.isin(labels_all, [int(v) for v in Label])
        if not known.all():
            raise ClarifyError(f"encoder: preference buffer has unknown labels {sorted(set(labels_all[~known]))}")
        valid = np.isin(buffer.start0, self.segments.starts) & np.isin(buffer.start1, self.segments.starts)
        if not valid.all():
            first_bad = int(np.flatnonzero(~valid)[0])
            raise ClarifyError(
                f"encoder: query {first_bad} of the preference buffer is not a pair of valid segment starts "
                f"for this dataset ({int(buffer.start0[first_bad])}, {int(buffer.start1[first_bad])})"
            )
        start0 = torch.as_tensor(np.asarray(buffer.start0, np.int64), device=self.device)
        start1 = torch.as_tensor(np.asarray(buffer.start1, np.int64), device=self.device)
        labels = torch.as_tensor(labels_all.astype(np.int64), device=self.device)
        identities = torch.as_tensor(query_identity(buffer.start0, buffer.start1), device=self.device)
        n_labelled = len(labels_all)

        self.model.train()
        sums = torch.zeros(len(LOSS_NAMES), device=self.device)
        iterator = range(steps)
        if progress:
            from tqdm.auto import tqdm

            iterator = tqdm(iterator, desc="encoder", unit="step", leave=False)
        for _ in iterator:
            recon_draw = self.segments.sample(self.np_rng, config.recon_batch_size)
            recon_starts = torch.as_tensor(recon_draw, device=self.device)
            if n_labelled:
                picked = torch.as_tensor(self.np_rng.integers(n_labelled, size=config.batch_size), device=self.device)
                starts = torch.cat([recon_starts, start0[picked], start1[picked]])
                batch_labels, batch_ids = labels[picked], identities[picked]
            else:
                starts = recon_starts
                batch_labels, batch_ids = labels[:0], identities[:0]
            self._set_lr()
            losses = self._losses(starts, batch_labels, batch_ids)
            loss = losses[0]
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), config.grad_clip, foreach=True)
            self.optimizer.step()
            sums += torch.stack(losses).detach()
            self.steps_done += 1
        means = (sums / max(steps, 1)).tolist()
        return {**dict(zip(LOSS_NAMES, means)), "steps": steps}

    def _set_lr(self) -> None:
        warmup = self.config.lr_warmup_steps
        scale = min((self.steps_done + 1) / warmup, 1.0) if warmup > 0 else 1.0
        for group in self.optimizer.param_groups:
            group["lr"] = self.config.lr * scale

    def _losses(self, starts: torch.Tensor, batch_labels: torch.Tensor, batch_ids: torch.Tensor) -> list[torch.Tensor]:
        """[total, recon, amb, quad, norm, z_norm] for one packed batch: recon segments, then seg0s, then seg1s.

        ``batch_ids``: each labelled query's identity (``query_identity``), to keep L_quad off self-pairs."""
        config = self.config
        n_recon = config.recon_batch_size
        states, actions, timesteps = self._gather(starts)
        with self._autocast():
            z = self.model.encode(states, actions, timesteps, self.dropout_generator)
            predicted = self.model.decode(z[:n_recon], states[:n_recon], timesteps[:n_recon], self.dropout_generator)
        z = z.float()
        recon = recon_loss(predicted.float(), actions[:n_recon])
        norm = norm_loss(z, config.norm_form)
        z_norm = torch.linalg.vector_norm(z[:n_recon].detach(), dim=-1).mean()

        z0, z1 = z[n_recon:].chunk(2) if len(batch_labels) else (z[:0], z[:0])
        is_clear = (batch_labels == Label.FIRST) | (batch_labels == Label.SECOND)
        amb = ambiguity_loss(z0, z1, is_clear)

        # Orient clear queries as (preferred, other); label SECOND means z1 is preferred.
        second_preferred = (batch_labels == Label.SECOND)[:, None]
        z_plus = torch.where(second_preferred, z1, z0)[is_clear]
        z_minus = torch.where(second_preferred, z0, z1)[is_clear]
        clear_ids = batch_ids[is_clear]
        i, j = ordered_pairs(len(z_plus), self.device)
        distinct = clear_ids[i] != clear_ids[j]
        i, j = i[distinct], j[distinct]
        quad = quadrilateral_loss(z_plus[i], z_minus[i], z_plus[j], z_minus[j])

        total = total_loss(
            recon,
            amb,
            quad,
            norm,
            lambda_amb=config.lambda_amb,
            lambda_quad=config.lambda_quad,
            lambda_norm=config.lambda_norm,
            use_amb_loss=config.use_amb_loss,
            use_quad_loss=config.use_quad_loss,
        )
        return [total, recon, amb, quad, norm, z_norm]

    # ------------------------------------------------------------------------------------------

    @torch.no_grad()
    def embed(self, starts: np.ndarray, batch: int = 1024) -> np.ndarray:
        """Embeddings ``(n, embedding_dim)`` float32 of the segments starting at ``starts`` (eval mode:
        no dropout; normalised states; true timesteps; fp32). Deterministic, independent of batching."""
        starts = np.asarray(starts, np.int64).reshape(-1)
        if len(starts) and (starts.min() < 0 or starts.max() + self.config.segment_length > len(self._states)):
            raise ClarifyError("encoder: a segment start lies outside the dataset")
        was_training = self.model.training
        self.model.eval()
        out = []
        for begin in range(0, len(starts), batch):
            chunk = torch.as_tensor(starts[begin : begin + batch], device=self.device)
            states, actions, timesteps = self._gather(chunk)
            out.append(self.model.encode(states, actions, timesteps).cpu())  # fp32 even if trained in bf16
        self.model.train(was_training)
        if not out:
            return np.zeros((0, self.config.embedding_dim), np.float32)
        return torch.cat(out).numpy()

    snapshot_name = "encoder"

    def _stateful(self) -> dict:
        return {"model": self.model, "optimizer": self.optimizer}
