"""Tables and figures from run directories (evaluation side: may read true returns)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from clarify.errors import ClarifyError
from clarify.runs import RunDir, atomic_write, load_torch, os_error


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


def _has(record: dict, *keys: str) -> bool:
    return all(record.get(key) is not None for key in keys)


def plot_run(root: str | Path) -> list[Path]:
    """(Re)draw a run's figures into ``figures/``; returns the files written.

    Reads metrics.jsonl (a partial last line or a malformed record is skipped with a warning) and,
    when present, summary.json and the encoder checkpoint. A path that is not a run directory is
    a ClarifyError, and nothing is created there.
    """
    run = RunDir(root)
    for required in (run.metrics, run.config):
        if not required.is_file():
            raise ClarifyError(f"{run.root}: not a run directory (no {required.name})")
    events = run.read_metrics()
    # Records from an older version, or cut by hand, may lack fields: plot what is complete.
    rounds = [e for e in events if e.get("event") == "round" and _has(e, "labels_total", "clarity_ratio")]
    evals = [e for e in events if e.get("event") == "eval" and _has(e, "step", "score")]
    try:
        run.figures.mkdir(exist_ok=True)
    except OSError as error:
        raise os_error(run.figures, error) from None
    plt = _plt()
    written: list[Path] = []

    if rounds:
        fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
        x = [e["labels_total"] for e in rounds]
        batch = [e.get("batch_clarity_ratio") for e in rounds]
        ax[0].plot(x, [np.nan if b is None else b for b in batch], "o-", label="selected batch")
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

    density_rounds = [(e, d) for e in rounds if (d := _density_record(e)) is not None]
    if density_rounds:
        last, density = density_rounds[-1]
        edges = np.asarray(density["edges"][:-1], float)
        width = edges[1] - edges[0] if len(edges) > 1 else 1.0
        fig, ax = plt.subplots(figsize=(5.5, 3.2))
        ax.bar(edges, density["clear_counts"], width=width, align="edge", alpha=0.6, label="clear pairs")
        ax.bar(edges, density["no_cop_counts"], width=width, align="edge", alpha=0.6, label="no_cop pairs")
        title = f"Round {last.get('round', '?')}: distances"
        ax.set(xlabel="embedding distance", ylabel="labelled queries", title=title)
        twin = ax.twinx()
        twin.step(edges + width / 2, density["rho"], where="mid", color="k", label="rho")
        twin.set_ylabel("rho (acceptance density)")
        ax.legend(loc="upper left")
        fig.tight_layout()
        written.append(_save(fig, run.figures / "distance_histograms.png", plt))

    if evals:
        fig, ax = plt.subplots(figsize=(5, 3.2))
        ax.plot([e["step"] for e in evals], [e["score"] for e in evals], "o-")
        metric = _policy_metric(run)
        ax.set(xlabel="IQL updates", ylabel=metric, title="Policy evaluation")
        fig.tight_layout()
        written.append(_save(fig, run.figures / "policy_curve.png", plt))

    if (run.checkpoints / "encoder.pt").is_file() and run.config.is_file():
        written.append(plot_embedding(run, plt))
    return written


def plot_embedding(run: RunDir, plt=None, n_segments: int = 1000) -> Path:
    """t-SNE of segment embeddings coloured by normalised true return (the paper's Figure 4)."""
    from sklearn.manifold import TSNE

    from clarify.data.io import load_dataset
    from clarify.data.segments import SegmentIndex
    from clarify.embedding.trainer import EncoderTrainer
    from clarify.configs import from_dict

    plt = plt or _plt()
    stored = run.read_config()
    config = from_dict({k: v for k, v in stored.items() if k != "dataset"})
    dataset = load_dataset(stored["dataset"])
    segments = SegmentIndex.of(dataset, config.segment_length)
    encoder = EncoderTrainer(dataset.view(), segments, config.encoder, device="cpu", seed=config.seed)
    encoder.load_state_dict(load_torch(run.checkpoints / "encoder.pt"))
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


def _density_record(round_record: dict) -> dict | None:
    selection = round_record.get("selection")
    density = selection.get("density") if isinstance(selection, dict) else None
    keys = ("edges", "clear_counts", "no_cop_counts", "rho")
    if not isinstance(density, dict) or not all(isinstance(density.get(k), list) for k in keys):
        return None
    return density


def _policy_metric(run: RunDir) -> str:
    """The y-axis label: the summary's metric name when the run has finished, else "score"."""
    if not run.summary.is_file():
        return "score"
    try:
        policy = run.read_summary().get("policy")
    except ClarifyError:  # a corrupt summary only costs the axis its name
        return "score"
    return str(policy.get("metric", "score")) if isinstance(policy, dict) else "score"


def _save(fig, path: Path, plt) -> Path:
    try:
        atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110))
    finally:
        plt.close(fig)
    return path


# -- tables and figures over many runs ------------------------------------------------------------


def _mean_std(values: list, digits: int = 3) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    mean = f"{np.mean(values):.{digits}f}"
    return mean if len(values) == 1 else f"{mean}±{np.std(values):.{digits}f}"


def format_table(summaries: list[dict]) -> str:
    """One row per (task, method): mean ± std over seeds of clarity, reward quality, success and wall time."""
    header = (f"{'task':<18}{'method':<9}{'seeds':>6}{'clarity ratio':>17}{'pair accuracy':>17}"
              f"{'return Spearman':>19}{'success %':>15}{'wall s':>9}")
    rows = [header, "-" * len(header)]
    for task, method in dict.fromkeys((s["task"], s["method"]) for s in summaries):
        group = [s for s in summaries if s["task"] == task and s["method"] == method]
        rows.append(
            f"{task:<18}{method:<9}{len(group):>6}"
            f"{_mean_std([s['labels']['clarity_ratio'] for s in group]):>17}"
            f"{_mean_std([s['reward']['pair_accuracy'] for s in group]):>17}"
            f"{_mean_std([s['reward']['return_spearman'] for s in group]):>19}"
            f"{_mean_std([s['policy']['last5_mean'] for s in group], 1):>15}"
            f"{np.mean([s['wall_time_s'] for s in group]):>9.0f}"
        )
    return "\n".join(rows)


def plot_comparison(summaries: list[dict], path: Path, title: str = "") -> Path:
    """Bars (mean ± std over seeds) of clarity ratio, pair accuracy and success rate per method."""
    plt = _plt()
    methods = list(dict.fromkeys(s["method"] for s in summaries))
    panels = [
        ("clarity ratio", lambda s: s["labels"]["clarity_ratio"]),
        ("held-out pair accuracy", lambda s: s["reward"]["pair_accuracy"]),
        ("success rate (%)", lambda s: s["policy"]["last5_mean"]),
    ]
    fig, axes = plt.subplots(1, len(panels), figsize=(11, 3.2))
    for ax, (name, get) in zip(axes, panels):
        values = [[get(s) for s in summaries if s["method"] == m and get(s) is not None] for m in methods]
        ax.bar(methods, [np.mean(v) if v else 0 for v in values],
               yerr=[np.std(v) if len(v) > 1 else 0 for v in values], capsize=4,
               color=[f"C{i}" for i in range(len(methods))])
        ax.set_title(name)
    fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, Path(path), plt)
