"""Markovian MLP reward ensemble trained with Bradley-Terry cross-entropy (paper Eq. 1-2, Table 9),
or with LiRE's linear Bradley-Terry model (``RewardConfig.loss = "linear_bt"``).

The ensemble is one batched network: member weights are stacked along a leading axis and every
layer is a single ``baddbmm``, so all members train in one forward/backward pass.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from clarify.configs import RewardConfig
from clarify.data.dataset import TransitionView
from clarify.data.segments import SegmentIndex
from clarify.errors import ClarifyError
from clarify.feedback.labels import Label, is_strict
from clarify.nets.stacked import StackedMLP


class EnsembleMLP(StackedMLP):
    """``members`` independent MLPs ``r(s, a) -> (-1, 1)`` evaluated as one batched network (a
    ``StackedMLP`` with ``config.activation`` hidden layers and a tanh output, trained by autograd);
    nn.Linear's init from ``generator``."""

    def __init__(self, in_dim: int, config: RewardConfig, generator: torch.Generator | None = None):
        dims = [in_dim] + [config.hidden_dim] * config.hidden_layers + [1]
        super().__init__(config.members, dims, output="tanh", hidden=config.activation, generator=generator)
        self.members = config.members

    @property
    def weights(self) -> list[torch.Tensor]:
        """Each layer's weights as ``(members, in, out)`` views."""
        return [self.weight(i) for i in range(len(self.layers))]

    @property
    def biases(self) -> list[torch.Tensor]:
        """Each layer's biases as ``(members, 1, out)`` views."""
        return [self.bias(i) for i in range(len(self.layers))]

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        """``x``: ``(members, n, in_dim)`` or ``(n, in_dim)`` (shared by all members) → ``(members, n)``."""
        return super().forward(x).squeeze(-1)


def _preference_cross_entropy(log_p0: torch.Tensor, log_p1: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Mean of ``-(y0 log P0 + y1 log P1)``: FIRST → (1, 0), SECOND → (0, 1), EQUAL → (0.5, 0.5)."""
    target_second = torch.where(labels == Label.EQUAL, 0.5, (labels == Label.SECOND).to(log_p0.dtype))
    return (-(1 - target_second) * log_p0 - target_second * log_p1).mean()


def bradley_terry_loss(returns0: torch.Tensor, returns1: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Mean cross-entropy of Eq. 2 for predicted segment returns and ``Label`` values (FIRST, SECOND, EQUAL).

    no_cop labels must be filtered out by the caller; EQUAL labels get a 0.5/0.5 target.
    Any leading batch shape (e.g. ensemble members) is averaged over.
    """
    log_p = F.log_softmax(torch.stack([returns0, returns1], dim=-1), dim=-1)
    return _preference_cross_entropy(log_p[..., 0], log_p[..., 1], labels)


def linear_scores(returns: torch.Tensor, length: int) -> torch.Tensor:
    """LiRE's positive segment score ``S' = S + H + 1e-5``; ``S`` is a sum of H tanh rewards, so ``S' > 0``."""
    return returns + length + 1e-5


def linear_bradley_terry_loss(
    returns0: torch.Tensor, returns1: torch.Tensor, labels: torch.Tensor, length: int
) -> torch.Tensor:
    """LiRE's linear Bradley-Terry loss: ``P(first) = S'_0 / (S'_0 + S'_1)`` (BASELINES.md 3.5).

    ``returns`` are sums of ``length`` rewards bounded in (-1, 1) (the ensemble's tanh output); unbounded
    rewards could make ``S'`` non-positive (LiRE pitfall 4). Labels and averaging as in ``bradley_terry_loss``.
    """
    score0, score1 = linear_scores(returns0, length), linear_scores(returns1, length)
    log_total = torch.log(score0 + score1)
    return _preference_cross_entropy(torch.log(score0) - log_total, torch.log(score1) - log_total, labels)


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
        if self.config.loss not in ("bt", "linear_bt"):
            raise ClarifyError(f"reward.loss must be bt or linear_bt, got {self.config.loss!r}")
        self.linear = self.config.loss == "linear_bt"
        """LiRE's linear Bradley-Terry preference model instead of Eq. 2's softmax."""

    # -- predictions ---------------------------------------------------------------------------
    @property
    def ensemble_size(self) -> int:
        """Members whose disagreement the OPRL / CLARIFY selectors rank by."""
        return self.config.members

    @property
    def trains_every_round(self) -> bool:
        return self.config.train_rounds == "every"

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

    def preference_probability(self, returns0: torch.Tensor, returns1: torch.Tensor) -> torch.Tensor:
        """P[second preferred] under the trained preference model (Eq. 2 or LiRE's linear BT)."""
        if self.linear:
            length = self.segments.length
            score0, score1 = linear_scores(returns0, length), linear_scores(returns1, length)
            return score1 / (score0 + score1)
        return torch.sigmoid(returns1 - returns0)

    @torch.no_grad()
    def disagreement(self, queries: np.ndarray, batch: int = 2048) -> np.ndarray:
        """Std across members of P[second preferred] for each query (OPRL's acquisition)."""
        out = []
        for i in range(0, len(queries), batch):
            q = torch.as_tensor(queries[i : i + batch], device=self.device)
            returns = self.segment_returns(q.reshape(-1)).reshape(self.model.members, -1, 2)
            out.append(self.preference_probability(returns[..., 0], returns[..., 1]).std(0, unbiased=False))
        return torch.cat(out).cpu().numpy() if out else np.zeros(0, np.float32)

    @torch.no_grad()
    def relabel(self) -> np.ndarray:
        """Ensemble-mean reward of every transition of the view the trainer was built on (Table 9: "Average")."""
        step = self.config.relabel_batch
        out = [self.model(self.features[i : i + step]).mean(0) for i in range(0, len(self.features), step)]
        return torch.cat(out).cpu().numpy()

    # -- training ------------------------------------------------------------------------------
    def loss(self, returns0: torch.Tensor, returns1: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        """The preference loss of ``config.loss`` (labels FIRST, SECOND or EQUAL)."""
        if self.linear:
            return linear_bradley_terry_loss(returns0, returns1, labels, self.segments.length)
        return bradley_terry_loss(returns0, returns1, labels)

    def train(self, queries: np.ndarray, labels: np.ndarray) -> dict:
        """One round's n_reward on every labelled pair so far; no_cop labels never enter the loss.

        ``config.schedule``: ``steps`` makes exactly ``config.steps`` minibatch steps (Algorithm 1),
        reshuffling when a pass ends; ``epochs`` makes ``config.epochs`` passes; ``early_stop`` makes up
        to ``config.epochs`` passes and stops after the first whose train ``accuracy`` reaches
        ``config.early_stop_accuracy`` (the authors' code). Each member draws its own shuffle and
        gradients are zeroed every minibatch. The learning rate is ``config.lr`` times
        ``config.lr_decay`` to the number of whole ``config.lr_decay_epochs`` passes done in this call
        (LiRE's StepLR; constant at the default decay 1).
        """
        queries = np.asarray(queries, np.int64).reshape(-1, 2)
        labels = np.asarray(labels).reshape(-1)
        if len(queries) != len(labels):
            raise ClarifyError(f"reward training got {len(queries)} queries but {len(labels)} labels")
        cfg = self.config
        usable = labels != Label.NO_COP
        n = int(usable.sum())
        batch = cfg.batch_size
        batches_per_epoch = -(-n // batch)
        if n == 0:
            max_steps = 0
        elif cfg.schedule == "steps":
            max_steps = cfg.steps
        else:
            max_steps = cfg.epochs * batches_per_epoch
        starts = torch.as_tensor(queries[usable], device=self.device)  # (n, 2)
        targets = torch.as_tensor(labels[usable].astype(np.int64), device=self.device)
        members = self.model.members
        self.model.train()
        losses: list[float] = []
        while len(losses) < max_steps:
            # An independent shuffle per member, as separately trained models would see.
            order = torch.argsort(torch.rand(members, n, generator=self.generator), dim=1).to(self.device)
            for i in range(0, n, batch):
                idx = order[:, i : i + batch]  # (members, b)
                pair = starts[idx]  # (members, b, 2)
                returns = self.segment_returns(pair.reshape(members, -1)).reshape(members, -1, 2)
                loss = self.loss(returns[..., 0], returns[..., 1], targets[idx]) * members
                decays = len(losses) // batches_per_epoch // cfg.lr_decay_epochs
                for group in self.optimizer.param_groups:
                    group["lr"] = cfg.lr * cfg.lr_decay**decays
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                losses.append(loss.item() / members)
                if len(losses) == max_steps:
                    break
            if cfg.schedule == "early_stop" and self.accuracy(queries, labels) >= cfg.early_stop_accuracy:
                break
        return {
            "reward_loss": float(np.mean(losses[-batches_per_epoch:])) if losses else float("nan"),
            "reward_train_accuracy": self.accuracy(queries, labels),
            "reward_labels_used": n,
            "reward_steps": len(losses),
            "reward_epochs": len(losses) / batches_per_epoch if n else 0.0,
        }

    @torch.no_grad()
    def accuracy(self, queries: np.ndarray, labels: np.ndarray) -> float:
        """Share of the strict labels (FIRST/SECOND) the ensemble mean gets right; EQUAL and no_cop are not counted."""
        queries = np.asarray(queries, np.int64).reshape(-1, 2)
        labels = np.asarray(labels).reshape(-1)
        strict = is_strict(labels)
        if not strict.any():
            return float("nan")
        returns = self.predict_segment_returns(queries[strict].reshape(-1)).reshape(-1, 2)
        predicted_second = returns[:, 1] > returns[:, 0]
        return float((predicted_second == (labels[strict] == Label.SECOND)).mean())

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
