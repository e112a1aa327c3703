"""Tables and figures from run directories (evaluation side: may read true returns)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from clarify.runs import RunDir


def format_summary(summary: dict, root: Path | str) -> str:
    labels, reward, policy = summary["labels"], summary["reward"], summary["policy"]

    def num(x, fmt="{:.3f}"):
        return "-" if x is None or x != x else fmt.format(x)  # None or NaN

    unit = "%" if policy["metric"] == "success_rate" else ""
    return "\n".join(
        [
            f"run        {root}",
            f"task       {summary['task']}   method {summary['method']}   seed {summary['seed']}   "
            f"skip rate {summary['skip_rate']}",
            f"labels     {labels['total']} ({labels['clear']} clear, {labels['no_cop']} no_cop; "
            f"clarity ratio {num(labels['clarity_ratio'])})",
            f"reward     pair accuracy {num(reward['pair_accuracy'])}   return Spearman {num(reward['return_spearman'])}",
            f"policy     {policy['metric']} (mean of last 5 evaluations) {num(policy['last5_mean'], '{:.1f}')}{unit}",
            f"time       {summary['wall_time_s']:.0f} s",
            f"figures    {Path(root) / 'figures'}",
        ]
    )


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_run(root: str | Path) -> list[Path]:
    """(Re)draw a run's figures into ``figures/``; returns the files written."""
    run = RunDir(root)
    run.figures.mkdir(parents=True, exist_ok=True)
    plt = _plt()
    events = run.read_metrics()
    rounds = [e for e in events if e["event"] == "round"]
    evals = [e for e in events if e["event"] == "eval"]
    written: list[Path] = []

    if rounds:
        fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
        x = [e["labels_total"] for e in rounds]
        ax[0].plot(x, [e["batch_clarity_ratio"] for e in rounds], "o-", label="selected batch")
        ax[0].plot(x, [e["clarity_ratio"] for e in rounds], "s--", label="all labels so far")
        ax[0].set(xlabel="labels", ylabel="clarity ratio", ylim=(0, 1.02), title="Query clarity per round")
        ax[0].legend()
        acc = [e.get("heldout_pair_accuracy") for e in rounds]
        rho = [e.get("heldout_return_spearman") for e in rounds]
        ax[1].plot(x, [np.nan if a is None else a for a in acc], "o-", label="held-out pair accuracy")
        ax[1].plot(x, [np.nan if r is None else r for r in rho], "s--", label="return Spearman")
        ax[1].set(xlabel="labels", ylim=(0, 1.02), title="Reward model quality")
        ax[1].legend()
        fig.tight_layout()
        written.append(_save(fig, run.figures / "feedback.png", plt))

    density_rounds = [e for e in rounds if isinstance(e.get("selection"), dict) and "density" in e["selection"]]
    if density_rounds:
        last = density_rounds[-1]
        density = last["selection"]["density"]
        edges = np.asarray(density["edges"][:-1], float)
        width = edges[1] - edges[0] if len(edges) > 1 else 1.0
        fig, ax = plt.subplots(figsize=(5.5, 3.2))
        ax.bar(edges, density["clear_counts"], width=width, align="edge", alpha=0.6, label="clear pairs")
        ax.bar(edges, density["no_cop_counts"], width=width, align="edge", alpha=0.6, label="no_cop pairs")
        ax.set(xlabel="embedding distance", ylabel="labelled queries", title=f"Round {last['round']}: distances")
        twin = ax.twinx()
        twin.step(edges + width / 2, density["rho"], where="mid", color="k", label="rho")
        twin.set_ylabel("rho (acceptance density)")
        ax.legend(loc="upper left")
        fig.tight_layout()
        written.append(_save(fig, run.figures / "distance_histograms.png", plt))

    if evals:
        fig, ax = plt.subplots(figsize=(5, 3.2))
        ax.plot([e["step"] for e in evals], [e["score"] for e in evals], "o-")
        metric = run.read_summary()["policy"]["metric"] if run.is_finished() else "score"
        ax.set(xlabel="IQL updates", ylabel=metric, title="Policy evaluation")
        fig.tight_layout()
        written.append(_save(fig, run.figures / "policy_curve.png", plt))

    if (run.checkpoints / "encoder.pt").is_file() and run.config.is_file():
        written.append(plot_embedding(run, plt))
    return written


def plot_embedding(run: RunDir, plt=None, n_segments: int = 1000) -> Path:
    """t-SNE of segment embeddings coloured by normalised true return (the paper's Figure 4)."""
    import torch
    from sklearn.manifold import TSNE

    from clarify.data.io import load_dataset
    from clarify.data.segments import SegmentIndex
    from clarify.embedding.trainer import EncoderTrainer
    from clarify.settings import from_dict

    plt = plt or _plt()
    stored = run.read_config()
    config = from_dict({k: v for k, v in stored.items() if k != "dataset"})
    dataset = load_dataset(stored["dataset"])
    segments = SegmentIndex.of(dataset, config.segment_length)
    encoder = EncoderTrainer(dataset.view(), segments, config.encoder, device="cpu", seed=config.seed)
    encoder.load_state_dict(torch.load(run.checkpoints / "encoder.pt", map_location="cpu", weights_only=False))
    starts = segments.sample(np.random.default_rng(config.seed), n_segments)
    z = encoder.embed(starts)
    returns = segments.segment_sums(dataset.rewards, starts)
    value = (returns - returns.min()) / max(returns.max() - returns.min(), 1e-12)
    xy = TSNE(n_components=2, init="pca", random_state=config.seed, perplexity=30).fit_transform(z)
    fig, ax = plt.subplots(figsize=(4.6, 4))
    points = ax.scatter(xy[:, 0], xy[:, 1], c=value, cmap="viridis", s=6)
    fig.colorbar(points, ax=ax, label="normalised segment return")
    ax.set(title=f"{config.task}: segment embeddings (t-SNE)", xticks=[], yticks=[])
    fig.tight_layout()
    return _save(fig, run.figures / "embedding_tsne.png", plt)


def _save(fig, path: Path, plt) -> Path:
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
