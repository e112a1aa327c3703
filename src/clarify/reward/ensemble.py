"""Markovian MLP reward ensemble trained with Bradley-Terry cross-entropy (paper Eq. 1-2, Table 9).

The ensemble is one batched network: member weights are stacked along a leading axis and every
layer is a single ``baddbmm``, so all members train in one forward/backward pass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from clarify.data.dataset import TransitionView
from clarify.data.segments import SegmentIndex
from clarify.feedback.buffer import PreferenceBuffer
from clarify.feedback.queries import FIRST, NO_COP, SECOND
from clarify.feedback.teacher import EQUAL


@dataclass
class RewardConfig:
    """Reward-model settings; defaults are the paper's Table 9."""

    members: int = 3
    """Number of ensemble members."""
    hidden_dim: int = 256
    """Width of each hidden layer."""
    hidden_layers: int = 3
    """Number of hidden layers (ReLU); the output layer has a tanh."""
    lr: float = 3e-4
    """Adam learning rate."""
    batch_size: int = 128
    """Labelled queries per gradient step (each member draws its own shuffle)."""
    epochs: int = 50
    """n_reward: passes over the labelled queries after each round."""
    relabel_batch: int = 65536
    """Transitions per forward pass when relabelling the dataset."""


class EnsembleMLP(nn.Module):
    """``members`` independent MLPs ``r(s, a) -> (-1, 1)`` evaluated as one batched network."""

    def __init__(self, in_dim: int, config: RewardConfig, generator: torch.Generator | None = None):
        super().__init__()
        dims = [in_dim] + [config.hidden_dim] * config.hidden_layers + [1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(dims[:-1], dims[1:]):
            # PyTorch's nn.Linear default init, drawn per member from an explicit generator.
            bound = 1.0 / math.sqrt(fan_in)
            w = (torch.rand(config.members, fan_in, fan_out, generator=generator) * 2 - 1) * bound
            b = (torch.rand(config.members, 1, fan_out, generator=generator) * 2 - 1) * bound
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))
        self.members = config.members

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: ``(members, n, in_dim)`` or ``(n, in_dim)`` (shared by all members) → ``(members, n)``."""
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.members, -1, -1)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b, x, w)
            x = torch.tanh(x) if i == last else F.relu(x)
        return x.squeeze(-1)


def bradley_terry_loss(returns0: torch.Tensor, returns1: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Mean cross-entropy of Eq. 2 for predicted segment returns and labels (0, 1, or 3 = equal).

    no_cop labels (2) must be filtered out by the caller; "equal" labels get a 0.5/0.5 target.
    Any leading batch shape (e.g. ensemble members) is averaged over.
    """
    logits = torch.stack([returns0, returns1], dim=-1)
    log_p = F.log_softmax(logits, dim=-1)
    target_second = torch.where(labels == EQUAL, 0.5, (labels == SECOND).to(log_p.dtype))
    loss = -(1 - target_second) * log_p[..., 0] - target_second * log_p[..., 1]
    return loss.mean()


class RewardTrainer:
    """Owns the ensemble, its optimiser and the segment features on the training device."""

    def __init__(
        self,
        view: TransitionView,
        segments: SegmentIndex,
        config: RewardConfig | None = None,
        device: str | torch.device = "cpu",
        seed: int = 0,
    ):
        self.config = config or RewardConfig()
        self.device = torch.device(device)
        self.segments = segments
        self.generator = torch.Generator().manual_seed(seed)
        features = np.concatenate([view.observations, view.actions], axis=1).astype(np.float32)
        self.features = torch.from_numpy(features).to(self.device)
        self.model = EnsembleMLP(features.shape[1], self.config, self.generator).to(self.device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=self.config.lr)
        self._offsets = torch.arange(segments.length, device=self.device)

    # -- predictions ---------------------------------------------------------------------------
    def segment_returns(self, starts: torch.Tensor) -> torch.Tensor:
        """Per-member predicted returns of segments; ``starts`` ``(members, n)`` or ``(n,)`` → ``(members, n)``."""
        rows = starts.unsqueeze(-1) + self._offsets  # (..., n, H)
        x = self.features[rows]  # (..., n, H, d)
        shape = x.shape
        if starts.dim() == 1:
            r = self.model(x.reshape(-1, shape[-1]))
            return r.reshape(self.model.members, shape[0], shape[1]).sum(-1)
        r = self.model(x.reshape(shape[0], -1, shape[-1]))
        return r.reshape(shape[0], shape[1], shape[2]).sum(-1)

    @torch.no_grad()
    def predict_segment_returns(self, starts: np.ndarray, batch: int = 4096) -> np.ndarray:
        """Ensemble-mean predicted segment returns, ``(n,)``."""
        out = [
            self.segment_returns(torch.as_tensor(starts[i : i + batch], device=self.device)).mean(0)
            for i in range(0, len(starts), batch)
        ]
        return torch.cat(out).cpu().numpy() if out else np.zeros(0, np.float32)

    @torch.no_grad()
    def preference_disagreement(self, queries: np.ndarray, batch: int = 2048) -> np.ndarray:
        """Std across members of P[second preferred] for each query (OPRL's acquisition)."""
        out = []
        for i in range(0, len(queries), batch):
            q = torch.as_tensor(queries[i : i + batch], device=self.device)
            returns = self.segment_returns(q.reshape(-1)).reshape(self.model.members, -1, 2)
            p_second = torch.sigmoid(returns[..., 1] - returns[..., 0])
            out.append(p_second.std(0, unbiased=False))
        return torch.cat(out).cpu().numpy() if out else np.zeros(0, np.float32)

    @torch.no_grad()
    def relabel(self, observations: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Ensemble-mean reward for every transition (paper Table 9: "Average")."""
        out = []
        step = self.config.relabel_batch
        for i in range(0, len(observations), step):
            x = np.concatenate([observations[i : i + step], actions[i : i + step]], axis=1)
            out.append(self.model(torch.as_tensor(x, dtype=torch.float32, device=self.device)).mean(0))
        return torch.cat(out).cpu().numpy()

    # -- training ------------------------------------------------------------------------------
    def train(self, buffer: PreferenceBuffer, epochs: int | None = None) -> dict:
        """``epochs`` passes over the clear (and "equal") labels; no_cop labels never enter the loss."""
        epochs = self.config.epochs if epochs is None else epochs
        usable = buffer.label != NO_COP
        n = int(usable.sum())
        if n == 0 or epochs == 0:
            return {"reward_loss": float("nan"), "reward_train_accuracy": float("nan"), "reward_labels_used": n}
        starts = torch.as_tensor(buffer.queries[usable], device=self.device)  # (n, 2)
        labels = torch.as_tensor(buffer.label[usable].astype(np.int64), device=self.device)
        members, batch = self.model.members, self.config.batch_size
        self.model.train()
        losses = []
        for _ in range(epochs):
            # An independent shuffle per member, as separately trained models would see.
            order = torch.argsort(torch.rand(members, n, generator=self.generator), dim=1).to(self.device)
            for i in range(0, n, batch):
                idx = order[:, i : i + batch]  # (members, b)
                pair = starts[idx]  # (members, b, 2)
                returns = self.segment_returns(pair.reshape(members, -1)).reshape(members, -1, 2)
                loss = bradley_terry_loss(returns[..., 0], returns[..., 1], labels[idx]) * members
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                losses.append(loss.item() / members)
        return {
            "reward_loss": float(np.mean(losses[-max(1, len(losses) // epochs) :])),
            "reward_train_accuracy": self.accuracy(buffer),
            "reward_labels_used": n,
        }

    @torch.no_grad()
    def accuracy(self, buffer: PreferenceBuffer) -> float:
        clear = (buffer.label == FIRST) | (buffer.label == SECOND)
        if not clear.any():
            return float("nan")
        returns = self.predict_segment_returns(buffer.queries[clear].reshape(-1)).reshape(-1, 2)
        predicted_second = returns[:, 1] > returns[:, 0]
        return float((predicted_second == (buffer.label[clear] == SECOND)).mean())

    def state_dict(self) -> dict:
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
