"""One run's figures in its ``figures/`` folder (``clarify train`` draws them at the end, ``clarify plot``
redraws them): clarity and reward quality per round, the selector's distance histograms, the policy's
evaluation curve and the embedding diagnostics, from ``metrics.jsonl``; and the t-SNE of segment
embeddings (the paper's Figure 4), which alone reads more than the run's small files: the encoder
checkpoint and the dataset, for the segments' true returns."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from clarify.errors import ClarifyError
from clarify.report.figures import has_fields, pyplot, save_figure
from clarify.runs import RunDir, load_torch, os_error, require_directory


def plot_run(root: str | Path) -> list[Path]:
    """(Re)draw a run's figures into ``figures/``; returns the files written.

    Reads metrics.jsonl (a partial last line or a malformed record is skipped with a warning) and,
    when present, summary.json and the encoder checkpoint. A path that is not a run directory is
    a ClarifyError, and nothing is created there.
    """
    run = RunDir(require_directory(root))
    for required in (run.metrics, run.config):
        if not required.is_file():
            raise ClarifyError(f"{run.root}: not a run directory (no {required.name})")
    events = run.read_metrics()
    # Records from an older version, or cut by hand, may lack fields: plot what is complete.
    rounds = [e for e in events if e.get("event") == "round" and has_fields(e, "labels_total", "clarity_ratio")]
    evals = [e for e in events if e.get("event") == "eval" and has_fields(e, "step", "score")]
    try:
        run.figures.mkdir(exist_ok=True)
    except OSError as error:
        raise os_error(run.figures, error) from None
    plt = pyplot()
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
        written.append(save_figure(fig, run.figures / "feedback.png", plt))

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
        written.append(save_figure(fig, run.figures / "distance_histograms.png", plt))

    if evals:
        fig, ax = plt.subplots(figsize=(5, 3.2))
        ax.plot([e["step"] for e in evals], [e["score"] for e in evals], "o-")
        metric = _policy_metric(run)
        ax.set(xlabel="IQL updates", ylabel=metric, title="Policy evaluation")
        fig.tight_layout()
        written.append(save_figure(fig, run.figures / "policy_curve.png", plt))

    if (run.checkpoints / "encoder.pt").is_file() and run.config.is_file():
        written.append(plot_embedding(run, plt))
    diagnostics = plot_embedding_diagnostics(run, plt)
    if diagnostics is not None:
        written.append(diagnostics)
    return written


def plot_embedding(run: RunDir, plt=None, n_segments: int | None = None) -> Path:
    """t-SNE of segment embeddings coloured by normalised true return (the paper's Figure 4), over
    ``n_segments`` segments (default: as many as the run's held-out diagnostics, ``heldout_segments``,
    and at least 100, a few times the perplexity of 30)."""
    from sklearn.manifold import TSNE

    from clarify.configs import from_dict
    from clarify.data.io import load_dataset
    from clarify.data.segments import SegmentIndex
    from clarify.embedding.trainer import EncoderTrainer

    plt = plt or pyplot()
    stored = run.read_config()
    config = from_dict({k: v for k, v in stored.items() if k != "dataset"})
    dataset = load_dataset(stored["dataset"])
    segments = SegmentIndex.of(dataset, config.segment_length)
    encoder = EncoderTrainer(dataset.view(), segments, config.encoder, device="cpu", seed=config.seed)
    encoder.load_state_dict(load_torch(run.checkpoints / "encoder.pt"))
    count = max(config.heldout_segments, 100) if n_segments is None else n_segments
    starts = segments.sample(np.random.default_rng(config.seed), count)
    z = encoder.embed(starts)
    returns = segments.segment_sums(dataset.rewards, starts)
    value = (returns - returns.min()) / max(returns.max() - returns.min(), 1e-12)
    xy = TSNE(n_components=2, init="pca", random_state=config.seed, perplexity=30).fit_transform(z)
    fig, ax = plt.subplots(figsize=(4.6, 4))
    points = ax.scatter(xy[:, 0], xy[:, 1], c=value, cmap="viridis", s=6)
    fig.colorbar(points, ax=ax, label="normalised segment return")
    ax.set(title=f"{config.task}: segment embeddings (t-SNE)", xticks=[], yticks=[])
    fig.tight_layout()
    return save_figure(fig, run.figures / "embedding_tsne.png", plt)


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


def _embedding_records(events: list[dict]) -> list[dict]:
    """Per-round embedding diagnostics (``clarify.embedding.diagnostics``), un-prefixed, in round order.

    Read from ``round`` records' ``embedding_*`` fields (the pipeline's evaluation step) or from
    separate ``embedding`` records (benchmarks/clarity_probe.py). Diagnostics of round r describe the
    encoder trained after round r, which selected round r + 1's batch: that batch's clarity is attached.
    """
    batch = {e.get("round"): e.get("batch_clarity_ratio") for e in events if e.get("event") == "round"}
    out = []
    for e in events:
        if e.get("event") == "embedding":
            record = dict(e)
        elif e.get("event") == "round" and any(k.startswith("embedding_") for k in e):
            record = {k[len("embedding_"):]: v for k, v in e.items() if k.startswith("embedding_")}
            record["round"] = e.get("round")
        else:
            continue
        record["next_batch_clarity"] = batch.get((record.get("round") or 0) + 1)
        out.append(record)
    return sorted(out, key=lambda r: r.get("round", -1))


def plot_embedding_diagnostics(run: RunDir | str | Path, plt=None) -> Path | None:
    """Does embedding distance still predict clarity? Per round: the distance / true-gap Spearman and
    clear AUC on held-out random pairs, and the clarity the selector's acceptance would get there
    against the uniform rate and the selected batch's; for the last round with a density: the held-out
    pairs' true clear share per distance bin against the share rho_clr the selector estimated.
    Writes ``figures/embedding_diagnostics.png``; None when metrics.jsonl has no diagnostics."""
    run = run if isinstance(run, RunDir) else RunDir(run)
    records = _embedding_records(run.read_metrics())
    if not records:
        return None
    plt = plt or pyplot()
    run.figures.mkdir(exist_ok=True)

    def series(key: str) -> list[float]:
        return [np.nan if r.get(key) is None else float(r[key]) for r in records]

    rounds = [r.get("round", i) for i, r in enumerate(records)]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.4))
    ax[0].plot(rounds, series("spearman"), "o-", label="Spearman(distance, |R0-R1|)")
    ax[0].plot(rounds, series("clear_auc"), "s-", label="clear AUC of distance")
    ax[0].plot(rounds, series("accept_clarity"), "^--", label="clarity under the acceptance")
    ax[0].plot(rounds, series("base_clarity"), ":", color="gray", label="uniform clarity")
    ax[0].plot(rounds, series("next_batch_clarity"), "x-", color="k", label="clarity of the batch it selected")
    ax[0].set(xlabel="round (encoder after it)", ylim=(0, 1.02), title="Held-out random pairs")
    ax[0].legend(fontsize=7)
    binned = [r for r in records if isinstance(r.get("bin_true_clear_share"), list)]
    if binned:
        last = binned[-1]
        edges = np.asarray(last["bin_edges"][:-1], float)
        width = edges[1] - edges[0] if len(edges) > 1 else 1.0
        centres = edges + width / 2
        true = [np.nan if s is None else s for s in last["bin_true_clear_share"]]
        ax[1].plot(centres, true, "o-", label="true clear share (held-out)")
        ax[1].plot(centres, last["bin_estimated_clear_share"], "s--", label="rho_clr estimated from labels")
        ax[1].plot(centres, last["bin_acceptance"], ":", color="k", label="acceptance rho / max rho")
        twin = ax[1].twinx()
        twin.bar(edges, last["bin_count"], width=width, align="edge", alpha=0.15, color="gray")
        twin.set_ylabel("held-out pairs")
        ax[1].set(xlabel="embedding distance", ylim=(0, 1.02), title=f"Round {last.get('round', '?')}: per bin")
        ax[1].legend(fontsize=7)
    else:
        ax[1].set_axis_off()
    fig.tight_layout()
    return save_figure(fig, run.figures / "embedding_diagnostics.png", plt)

