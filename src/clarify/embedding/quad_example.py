"""The paper's intuitive example for L_quad (Section 4.1, "An intuitive example"; Appendix B.3).

1,000 points with values uniform in [0, 1] get free 2-D embeddings, initialised N(0, 1). Random
queries (pairs of points) whose value gap is below 0.3 are ambiguous and unused; every ordered
pair of the remaining clear queries of a minibatch, oriented (higher value, lower value), enters
L_quad (Eq. loss_quad), plus lambda_norm * L_norm. Adam, lr 0.1, lambda_quad 1, lambda_norm 0.1,
128 random queries per step (about half of them clear), 1,500 steps (a few CPU seconds).
The learned embedding should order the points by value: we report |Spearman| between the value
and the embeddings' first principal component (about 0.94 over seeds 0-2).

L_quad is linear in the embedding scale, so with lambda_norm = 0.1 the squared norm penalty
settles at ||z|| of about 10-15 rather than 1 (the scale where its pull balances L_quad's push);
with the paper's literal max(||z||, 1) the scale grows without bound (``norm_form="max"``);
``norm_form="sphere"`` optimises the projections z / ||z|| (||z|| = 1 exactly).
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import numpy as np
import torch

from clarify.embedding.losses import norm_loss, ordered_pairs, quadrilateral_loss

AMBIGUITY_GAP = 0.3
"""Queries whose two values differ by less than this are ambiguous (no_cop)."""


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation (no ties expected: continuous values)."""
    rank_x = np.argsort(np.argsort(x)).astype(np.float64)
    rank_y = np.argsort(np.argsort(y)).astype(np.float64)
    return float(np.corrcoef(rank_x, rank_y)[0, 1])


def first_principal_component(points: np.ndarray) -> np.ndarray:
    """Projection of ``points`` (n, d) onto their first principal axis."""
    centred = points - points.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    return centred @ vt[0]


def optimise_quad_embeddings(
    values: np.ndarray,
    rng: np.random.Generator,
    generator: torch.Generator,
    steps: int = 1500,
    queries_per_step: int = 128,
    lr: float = 0.1,
    lambda_quad: float = 1.0,
    lambda_norm: float = 0.1,
    norm_form: str = "squared",
    dim: int = 2,
) -> tuple[np.ndarray, list[float]]:
    """Optimise free embeddings of ``values`` with L_quad + L_norm; returns (embeddings, loss curve)."""
    with _one_torch_thread():
        return _optimise(values, rng, generator, steps, queries_per_step, lr, lambda_quad, lambda_norm, norm_form, dim)


def _optimise(values, rng, generator, steps, queries_per_step, lr, lambda_quad, lambda_norm, norm_form, dim):
    n = len(values)
    value_t = torch.as_tensor(values, dtype=torch.float32)
    embeddings = torch.randn(n, dim, generator=generator).requires_grad_(True)
    optimizer = torch.optim.Adam([embeddings], lr=lr)
    losses = []
    for _ in range(steps):
        first = torch.as_tensor(rng.integers(n, size=queries_per_step))
        second = torch.as_tensor(rng.integers(n, size=queries_per_step))
        gap = value_t[first] - value_t[second]
        clear = gap.abs() >= AMBIGUITY_GAP
        plus = torch.where(gap > 0, first, second)[clear]
        minus = torch.where(gap > 0, second, first)[clear]
        # every ordered pair (i, j), i != j, of this minibatch's clear queries
        i, j = ordered_pairs(len(plus))
        # norm_form="sphere": the embedding is the projection onto the unit sphere (as in the encoder).
        z = embeddings / embeddings.norm(dim=1, keepdim=True).clamp_min(1e-6) if norm_form == "sphere" else embeddings
        quad = quadrilateral_loss(z[plus[i]], z[minus[i]], z[plus[j]], z[minus[j]])
        norm = norm_loss(z[torch.cat([first, second])], form=norm_form)
        loss = lambda_quad * quad + lambda_norm * norm
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    return embeddings.detach().numpy(), losses


def run_quad_example(
    out_dir: str | Path,
    seed: int = 0,
    steps: int = 1500,
    n_points: int = 1000,
    queries_per_step: int = 128,
    norm_form: str = "squared",
    figure: bool = True,
) -> dict:
    """Run the example; write ``quad_example.json`` (and ``quad_example.png``); return a summary."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    generator = torch.Generator().manual_seed(seed)
    values = rng.uniform(0.0, 1.0, size=n_points)
    embeddings, losses = optimise_quad_embeddings(
        values, rng, generator, steps=steps, queries_per_step=queries_per_step, norm_form=norm_form
    )
    if norm_form == "sphere":
        embeddings = embeddings / np.maximum(np.linalg.norm(embeddings, axis=1, keepdims=True), 1e-6)
    norms = np.linalg.norm(embeddings, axis=1)
    summary = {
        "points": n_points,
        "steps": steps,
        "seed": seed,
        "norm_form": norm_form,
        "ambiguity_gap": AMBIGUITY_GAP,
        "spearman_value_pc1": abs(spearman(values, first_principal_component(embeddings))),
        "initial_loss": losses[0] if losses else float("nan"),
        "final_loss": float(np.mean(losses[-50:])) if losses else float("nan"),
        "mean_norm": float(norms.mean()),
        "max_norm": float(norms.max()),
    }
    json_path = out_dir / "quad_example.json"
    payload = {
        "summary": summary,
        "points": [{"value": float(v), "embedding": [float(x) for x in e]} for v, e in zip(values, embeddings)],
    }
    tmp = json_path.with_name(json_path.name + ".tmp")
    tmp.write_text(json.dumps(payload))
    tmp.replace(json_path)
    summary["json"] = str(json_path)
    if figure:
        summary["figure"] = str(_plot(values, embeddings, out_dir / "quad_example.png", summary))
    return summary


@contextlib.contextmanager
def _one_torch_thread():
    """Tiny tensors: one intra-op thread is fastest (and ~50x faster than two spinning OpenMP
    threads on a busy 2-core machine). Restores the previous setting."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _plot(values: np.ndarray, embeddings: np.ndarray, path: Path, summary: dict) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4.5), dpi=120)
    scatter = ax.scatter(embeddings[:, 0], embeddings[:, 1], c=values, cmap="viridis", s=8)
    fig.colorbar(scatter, ax=ax, label="value")
    ax.set_aspect("equal")
    rho = summary["spearman_value_pc1"]
    ax.set_title(f"L_quad embedding of {len(values)} points (|Spearman(value, PC1)| = {rho:.2f})", fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)
    return path
