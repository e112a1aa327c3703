"""Tables and figures from run directories (evaluation side: may read true returns)."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import warnings
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clarify.errors import ClarifyError
from clarify.runs import RunDir, atomic_write, load_torch, os_error, read_json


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
            f"reward     pair accuracy {num(reward['pair_accuracy'])}   "
            f"return Spearman {num(reward['return_spearman'])}",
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
    diagnostics = plot_embedding_diagnostics(run, plt)
    if diagnostics is not None:
        written.append(diagnostics)
    return written


def plot_embedding(run: RunDir, plt=None, n_segments: int = 1000) -> Path:
    """t-SNE of segment embeddings coloured by normalised true return (the paper's Figure 4)."""
    from sklearn.manifold import TSNE

    from clarify.configs import from_dict
    from clarify.data.io import load_dataset
    from clarify.data.segments import SegmentIndex
    from clarify.embedding.trainer import EncoderTrainer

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


# -- the paper's tables from a sweep or any tree of run directories -------------------------------
#
# Every run directory found (by its config.json / summary.json, or a sweep cell's error.json) becomes
# a RunRecord; the cells a sweep asked for but that have no directory yet are records too, "missing".
# A table cell pools the records of one (task, method variant, skip rate, budget) over seeds: its
# value is the mean ± std (population, over seeds) of each finished run's summary value, and it says
# how many of the asked seeds it holds. Missing, failed and unfinished cells are shown as such,
# never as zero.

TABLE1_ORDER = ("iql-gt", "mr", "oprl", "pt", "oppo", "lire", "clarify")
AXIS_KEYS = ("task", "method", "seed", "feedback", "teacher.skip_rate", "dataset", "dataset_sha256", "device",
             "profile")
"""config.json keys that are table axes or bookkeeping, not a method's settings."""


@dataclass
class RunRecord:
    """One run directory (or a sweep cell without one): where it stands and what it reports."""

    path: Path
    status: str
    """finished | failed | unfinished | missing"""
    task: str
    method: str
    seed: int
    skip_rate: float
    budget: int
    profile: str | None
    settings: dict[str, Any]
    """The resolved config, flattened to dotted keys, minus ``AXIS_KEYS``."""
    summary: dict | None = None
    error: str | None = None
    dataset_sha256: str | None = None
    variant: str = ""
    """Label of the settings that set this run apart from the method's other runs ("" = the profile's defaults)."""

    def value(self, key: str) -> float | None:
        if self.summary is None:
            return None
        if key == "policy":
            return _number(self.summary.get("policy", {}).get("last5_mean"))
        ratio = _number(self.summary.get("labels", {}).get("clarity_ratio"))
        return None if ratio is None else 100.0 * ratio


def _number(x: Any) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) else None


def _flatten(payload: dict, prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in payload.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{dotted}."))
        else:
            flat[dotted] = value
    return flat


def _budget(task: str, feedback: int | None) -> int:
    """N_total of a run (``tasks.feedback_budget``: 0 or None is the paper's); a task this version does not know
    keeps its stored number."""
    from clarify.tasks import feedback_budget

    with contextlib.suppress(ClarifyError):
        return feedback_budget(task, feedback or 0)
    return feedback or 0


def _paper_budget(task: str) -> int:
    return _budget(task, 0)


def _nested(flat: dict[str, Any]) -> dict[str, Any]:
    """``{"a.b": 1}`` -> ``{"a": {"b": 1}}``: the inverse of ``_flatten``."""
    out: dict[str, Any] = {}
    for dotted, value in flat.items():
        node = out
        *sections, name = dotted.split(".")
        for section in sections:
            node = node.setdefault(section, {})
        node[name] = value
    return out


def _record_from_config(path: Path, config: dict, status: str, summary: dict | None = None,
                        error: str | None = None) -> RunRecord | None:
    if not isinstance(config.get("task"), str) or not isinstance(config.get("method"), str):
        return None
    flat = _flatten(config)
    summary = summary if isinstance(summary, dict) else None
    skip = flat.get("teacher.skip_rate", summary.get("skip_rate") if summary else None)
    return RunRecord(
        path=path, status=status, task=config["task"], method=config["method"], seed=int(config.get("seed", 0)),
        skip_rate=float(skip) if skip is not None else float("nan"),
        budget=int(_budget(config["task"], config.get("feedback"))), profile=config.get("profile"),
        settings={k: v for k, v in flat.items() if k not in AXIS_KEYS}, summary=summary, error=error,
        dataset_sha256=config.get("dataset_sha256"),
    )


def _read_run_dir(path: Path) -> RunRecord | None:
    """A record for a run directory, or None when ``path`` is not one of ours."""
    from clarify.sweep import ERROR_FILE, read_error_file

    run = RunDir(path)
    if run.config.is_file() and not run.summary.is_file() and not (path / ERROR_FILE).is_file():
        raw = read_json(run.config)
        if isinstance(raw, dict) and "task" not in raw and "method" not in raw:
            return None  # another program's config.json
    # A file of ours that does not hold what we wrote is one error line, never a run shown as unfinished.
    summary = run.read_summary() if run.summary.is_file() else None
    config = run.read_config() if run.config.is_file() else None
    error = read_error_file(path / ERROR_FILE) if summary is None and (path / ERROR_FILE).is_file() else None
    status = "finished" if summary is not None else "failed" if error is not None else "unfinished"
    message = error["error"] if error is not None else None
    if config is None and error is not None and isinstance(error.get("cell"), dict):
        config = _cell_config(error["cell"])
    if config is None and summary is not None:  # a summary alone: its axes, no settings
        config = {k: summary.get(k) for k in ("task", "method", "seed")}
        config["teacher"] = {"skip_rate": summary.get("skip_rate")}
    if config is None:
        return None
    return _record_from_config(path, config, status, summary, message)


def _cell_config(cell: dict) -> dict | None:
    """The config a sweep cell resolves to (for cells that have not written config.json), from the fields
    ``sweep.json`` documents for it: its profile, then its axes and its ``overrides`` (dotted settings)."""
    from clarify.configs import as_dict, resolve

    try:
        flat = {"task": cell["task"], "method": cell["method"], "seed": cell["seed"],
                "teacher.skip_rate": cell["skip_rate"], **cell["overrides"]}
        if cell["feedback"] is not None:
            flat["feedback"] = cell["feedback"]
        config = as_dict(resolve(cell["profile"], _nested(flat)))
    except (ClarifyError, KeyError, TypeError):
        return None
    config["feedback"] = _budget(config["task"], config["feedback"])
    config["profile"] = cell["profile"]
    return config


def collect_runs(root: str | Path, skip: tuple[Path, ...] = ()) -> tuple[list[RunRecord], dict | None]:
    """Every run under ``root`` (a sweep's cells first, in its order) and the sweep's payload, if any."""
    from clarify.sweep import DATA_DIR, ERROR_FILE, load_sweep

    root = Path(root)
    if not root.is_dir():
        raise ClarifyError(f"{root}: not a directory")
    sweep = load_sweep(root)
    records: list[RunRecord] = []
    seen: set[Path] = set()
    if sweep is not None:
        for cell in sweep["cells"]:
            path = (root / cell["path"]).resolve()
            record = _read_run_dir(path) if path.is_dir() else None
            if record is None:
                config = _cell_config(cell)
                record = _record_from_config(path, config, "missing") if config else None
            if record is not None:
                records.append(record)
                seen.add(path)
    skipped = {p.resolve() for p in skip} | {(root / DATA_DIR).resolve()}
    for folder, subdirs, files in os.walk(root):
        here = Path(folder).resolve()
        subdirs[:] = sorted(d for d in subdirs if not d.startswith(".") and (here / d).resolve() not in skipped)
        if {"config.json", "summary.json", ERROR_FILE} & set(files):
            subdirs[:] = []  # a run directory: its checkpoints/ and figures/ hold no runs
            if here not in seen:
                record = _read_run_dir(here)
                if record is not None:
                    records.append(record)
                    seen.add(here)
    if not records:
        raise ClarifyError(f"{root}: no run directories found (no config.json or summary.json below it)")
    _label_variants(records)
    return records, sweep


def _label_variants(records: list[RunRecord]) -> None:
    """Label each run by the settings that set it apart from the method's other runs."""
    from clarify.configs import PROFILES, as_dict, resolve

    defaults: dict[str | None, dict] = {}
    for profile in {r.profile for r in records}:
        name = profile if profile in PROFILES else "paper"
        flat = _flatten(as_dict(resolve(name)))
        defaults[profile] = {k: v for k, v in flat.items() if k not in AXIS_KEYS}
    for method in {r.method for r in records}:
        runs = [r for r in records if r.method == method]
        variants = {json.dumps(r.settings, sort_keys=True, default=str): r for r in runs}
        if len(variants) == 1:
            continue
        # A key some configs lack was added to the code later: those runs had its default, so only
        # keys every config holds can tell runs apart.
        keys = sorted(set.intersection(*(set(r.settings) for r in variants.values())))
        differing = [k for k in keys
                     if len({json.dumps(r.settings.get(k), default=str) for r in variants.values()}) > 1]
        show_profile = len({r.profile for r in runs}) > 1
        short = {k: k.rsplit(".", 1)[-1] for k in differing}
        if len(set(short.values())) < len(short):
            short = {k: k for k in differing}
        for record in runs:
            base = defaults[record.profile]
            parts = [f"profile {record.profile}"] if show_profile else []
            changed = [k for k in differing if record.settings.get(k) != base.get(k)]
            if not show_profile or len(changed) <= 3:
                parts += [f"{short[k]}={_format_setting(record.settings.get(k))}" for k in changed]
            else:
                parts.append(f"{len(changed)} settings changed")
            record.variant = ", ".join(parts)


def _format_setting(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return str(value).lower()
    return f"{value:g}" if isinstance(value, float) else str(value)


def _asks_queries(method: str, records: list[RunRecord]) -> bool:
    """From the summaries (no import of the methods, hence of torch): a method whose finished runs hold
    no label asks no queries (iql-gt); one with no finished run yet is assumed to ask."""
    totals = [(r.summary.get("labels") or {}).get("total") for r in records
              if r.method == method and r.summary is not None]
    return not totals or any(totals)


@dataclass
class CellStats:
    """One table cell: the finished seeds' values and what the other asked seeds are doing."""

    values: list[float]
    seeds: int
    """Distinct seeds asked for (found in any state)."""
    failed: int
    unfinished: int
    datasets: int
    """Distinct dataset digests among the cell's finished runs, shown or left out (> 1: different data)."""
    no_value: int = 0
    """Finished runs without this value (e.g. a policy that was never evaluated)."""
    left_out: list[tuple[RunRecord, RunRecord]] = field(default_factory=list)
    """(run left out, run shown instead) for each run whose seed another run of the cell already has."""

    @property
    def mean(self) -> float | None:
        return float(np.mean(self.values)) if self.values else None

    @property
    def std(self) -> float | None:
        return float(np.std(self.values)) if self.values else None

    def interval(self, level: float = 0.95) -> tuple[float, float] | None:
        """Student-t confidence interval of the mean over seeds (None below two seeds)."""
        from scipy.stats import t as student_t

        n = len(self.values)
        if n < 2:
            return None
        half = float(student_t.ppf(0.5 + level / 2, n - 1)) * float(np.std(self.values, ddof=1)) / np.sqrt(n)
        assert self.mean is not None
        return self.mean - half, self.mean + half

    @property
    def status(self) -> str:
        if self.values:
            return "finished" if len(self.values) >= self.seeds else "partial"
        if self.failed:
            return "failed"
        return "unfinished" if self.unfinished else "missing"

    def text(self, digits: int, asked: int, suffix: str = "", interval: bool = False) -> str:
        if not self.values:
            if self.no_value:
                return f"n/a ({self.no_value} finished without a value)"
            if self.failed:
                return f"failed ({self.failed}/{max(asked, self.seeds)})"
            if self.unfinished:
                return f"unfinished ({self.unfinished}/{max(asked, self.seeds)})"
            return "missing"
        body = f"{self.mean:.{digits}f}{suffix}"
        if len(self.values) > 1:
            body += f" ± {self.std:.{digits}f}{suffix}"
            bounds = self.interval() if interval else None
            if bounds is not None:
                body += f" [{bounds[0]:.{digits}f}, {bounds[1]:.{digits}f}]"
        return body

    def note(self, asked: int) -> str:
        notes = []
        if len(self.values) < asked and self.values:
            notes.append(f"{len(self.values)}/{asked} seeds")
        if self.values and self.failed:
            notes.append(f"{self.failed} failed")
        if self.datasets > 1:
            notes.append(f"{self.datasets} datasets")
        return f" ({'; '.join(notes)})" if notes else ""


def _stats(records: list[RunRecord], key: str) -> CellStats:
    by_seed: dict[int, RunRecord] = {}
    rank = {"finished": 0, "unfinished": 1, "failed": 2, "missing": 3}
    for record in records:  # one run per seed: a finished copy wins over a failed one, else the first found
        if record.seed not in by_seed or rank[record.status] < rank[by_seed[record.seed].status]:
            by_seed[record.seed] = record
    chosen = list(by_seed.values())
    shown = {id(r) for r in chosen}
    # A sweep cell nobody ran is no run: only runs found on disk must be accounted for.
    left_out = [(r, by_seed[r.seed]) for r in records if id(r) not in shown and r.status != "missing"]
    values = [v for r in chosen if r.status == "finished" and (v := r.value(key)) is not None]
    return CellStats(
        values=values, seeds=len(chosen), failed=sum(r.status == "failed" for r in chosen),
        unfinished=sum(r.status == "unfinished" for r in chosen),
        datasets=len({r.dataset_sha256 for r in records if r.status == "finished" and r.dataset_sha256}),
        no_value=sum(r.status == "finished" and r.value(key) is None for r in chosen),
        left_out=left_out,
    )


def _left_out_notes(cells: Iterable[CellStats]) -> list[str]:
    """One line per run a table cell does not show because another run of the cell has its seed."""
    notes = []
    for stats in cells:
        for dropped, kept in stats.left_out:
            data = "" if dropped.dataset_sha256 == kept.dataset_sha256 else " (a different dataset)"
            notes.append(f"- left out: `{dropped.path}` ({dropped.status}, seed {dropped.seed}{data}): "
                         f"the cell shows `{kept.path}` ({kept.status}) for that seed")
    return notes


@dataclass
class Table:
    name: str
    title: str
    header: list[str]
    rows: list[list[str]]
    csv_rows: list[dict]
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    """Runs found that the table does not show, one line each (also listed under the table)."""

    def markdown(self) -> str:
        lines = [f"### {self.title}", ""]
        lines.append("| " + " | ".join(self.header) + " |")
        lines.append("|" + "|".join("---" if i < 2 else "---:" for i in range(len(self.header))) + "|")
        lines += ["| " + " | ".join(row) + " |" for row in self.rows]
        if self.notes or self.warnings:
            lines += ["", *self.notes, *self.warnings]
        return "\n".join(lines) + "\n"

    def csv(self) -> str:
        import csv

        buffer = io.StringIO()
        fields = ["table", "block", "row", "column", "mean", "std", "seeds_finished", "seeds_asked", "failed",
                  "unfinished", "status", "paper_mean", "paper_std"]
        writer = csv.DictWriter(buffer, fieldnames=fields, lineterminator="\n")
        writer.writeheader()
        for row in self.csv_rows:
            writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in fields})
        return buffer.getvalue()


def _method_order(method: str) -> tuple[int, str]:
    return (TABLE1_ORDER.index(method) if method in TABLE1_ORDER else len(TABLE1_ORDER), method)


def _row_label(method: str, variant: str) -> str:
    return f"{method} ({variant})" if variant else method


def _digits(records: list[RunRecord], key: str) -> int:
    return 2 if key == "policy" else 1


def _mark(texts: dict[Any, str], means: dict[Any, float]) -> dict[Any, str]:
    """Best in bold, second best in italics (only when at least two rows have a value)."""
    ranked = sorted({m for m in means.values()}, reverse=True)
    if len(means) < 2:
        return texts
    out = dict(texts)
    for row, mean in means.items():
        if mean == ranked[0]:
            out[row] = f"**{texts[row]}**"
        elif len(ranked) > 1 and mean == ranked[1]:
            out[row] = f"_{texts[row]}_"
    return out


RESOLVED_P = 0.05
"""A difference from the column's best counts as resolved by the seeds below this Welch's t p-value."""


def resolved_from_best(values: dict[Any, list[float]]) -> set[Any]:
    """The rows whose mean differs from the best row's by Welch's t-test at ``RESOLVED_P`` (both >= 2 seeds)."""
    from scipy.stats import ttest_ind

    means = {k: float(np.mean(v)) for k, v in values.items() if v}
    if len(means) < 2:
        return set()
    best = max(means, key=lambda k: means[k])
    out = set()
    for row, mine in values.items():
        if row == best or len(mine) < 2 or len(values[best]) < 2:
            continue
        if np.std(mine) == 0 and np.std(values[best]) == 0:
            resolved = means[row] != means[best]  # no spread at all: any gap is resolved
        else:
            resolved = float(ttest_ind(values[best], mine, equal_var=False).pvalue) < RESOLVED_P
        if resolved:
            out.add(row)
    return out


def _table_budget(records: list[RunRecord], task: str) -> int | None:
    """The budget Table 1 shows for a task: the paper's when runs have it, else the most common one."""
    budgets = [r.budget for r in records if r.task == task]
    if not budgets:
        return None
    paper = _paper_budget(task)
    if paper in budgets:
        return paper
    return max(set(budgets), key=lambda b: (budgets.count(b), b))


def _grid_table(
    name: str, title: str, records: list[RunRecord], key: str, paper: bool,
    paper_value: Callable[[float | None, str, str], tuple[float, float | None] | None],
    include_queryless: bool = True, methods: Iterable[str] | None = None, suffix: str = "",
) -> Table | None:
    """Rows (skip rate, method variant) x columns tasks, as the paper's Tables 1 and 3."""
    tasks = [t for _, t in sorted({_task_order(r.task) for r in records})]
    chosen = [r for r in records if methods is None or r.method in methods]
    queryless = {m for m in {r.method for r in chosen} if not _asks_queries(m, records)}
    asking = [r for r in chosen if r.method not in queryless]
    budgets = {t: _table_budget(asking, t) for t in tasks}
    blocks: list[tuple[float | None, list[RunRecord]]] = []
    if include_queryless and queryless:
        blocks.append((None, [r for r in chosen if r.method in queryless]))
    for eps in sorted({r.skip_rate for r in asking}):
        blocks.append((eps, [r for r in asking if r.skip_rate == eps and r.budget == budgets[r.task]]))
    if not any(group for _, group in blocks):
        return None
    header = ["Skip rate", "Algorithm", *tasks]
    rows, csv_rows = [], []
    digits = _digits(records, key)
    shown: list[CellStats] = []
    for skip, group in blocks:
        row_keys = sorted({(r.method, r.variant) for r in group}, key=lambda mv: (_method_order(mv[0]), mv[1]))
        cells = {(mv, t): _stats([r for r in group if (r.method, r.variant) == mv and r.task == t], key)
                 for mv in row_keys for t in tasks}
        shown += cells.values()
        asked = max((c.seeds for c in cells.values()), default=0)
        texts = {}
        for mv in row_keys:
            for t in tasks:
                stats = cells[(mv, t)]
                text = stats.text(digits, asked, suffix, interval=True) + stats.note(asked)
                texts[(mv, t)] = text
                reference = paper_value(skip, mv[0], t) if paper and not mv[1] else None
                csv_rows.append({"table": name, "block": "-" if skip is None else skip, "row": _row_label(*mv),
                                 "column": t, "mean": stats.mean, "std": stats.std,
                                 "seeds_finished": len(stats.values), "seeds_asked": max(asked, stats.seeds),
                                 "failed": stats.failed, "unfinished": stats.unfinished, "status": stats.status,
                                 "paper_mean": reference[0] if reference else None,
                                 "paper_std": reference[1] if reference else None})
        for t in tasks:
            means = {mv: m for mv in row_keys if (m := cells[(mv, t)].mean) is not None}
            marked = _mark({mv: texts[(mv, t)] for mv in means}, means) if skip is not None else {}
            resolved = resolved_from_best({mv: cells[(mv, t)].values for mv in means}) if skip is not None else set()
            for mv in means:
                texts[(mv, t)] = marked.get(mv, texts[(mv, t)]) + (" ↓" if mv in resolved else "")
        for mv in row_keys:
            row = ["-" if skip is None else f"{skip:g}", _row_label(*mv)]
            for t in tasks:
                text = texts[(mv, t)]
                reference = paper_value(skip, mv[0], t) if paper and not mv[1] else None
                if reference is not None:
                    mean, std = reference
                    spread = f" ± {std:.2f}" if std is not None else ""  # as printed in the paper
                    text += f" (paper {mean:.2f}{suffix}{spread})"
                row.append(text)
            rows.append(row)
    notes = ["Mean ± std over seeds (population std) [95 % t-interval of the mean]; **best**, _second best_ per "
             f"column and skip rate; ↓: below the best by more than the seeds' noise (Welch's t, p < {RESOLVED_P:g})."]
    off = [f"{t} {b} (paper {_paper_budget(t)})" for t, b in budgets.items() if b is not None and b != _paper_budget(t)]
    if off:
        notes.append("Feedback budgets: " + ", ".join(off) + ".")
    elsewhere = sum(r.budget != budgets[r.task] for r in asking)
    if elsewhere:
        notes.append(f"Not in this table: {elsewhere} run(s) at other budgets (Table 2 compares budgets).")
    return Table(name, title, header, rows, csv_rows, notes, _left_out_notes(shown))


def _task_order(task: str) -> tuple[int, str]:
    from clarify.tasks import task_names

    names = task_names()
    return (names.index(task) if task in names else len(names), task)


def table1(records: list[RunRecord], paper: bool) -> Table | None:
    from clarify.paper_results import TABLE1

    def reference(skip, method, task):
        if method == "iql-gt":  # the paper's IQL row: the true reward, no skip rate
            return TABLE1[None]["iql-gt"].get(task)
        return TABLE1.get(skip, {}).get(method, {}).get(task)

    return _grid_table("table1", "Table 1: policy performance (success rate % on Metaworld, return on DMControl; "
                       "mean of the last 5 evaluations)", records, "policy", paper, reference)


def table3(records: list[RunRecord], paper: bool) -> Table | None:
    from clarify.paper_results import TABLE3

    def reference(skip, method, task):
        value = TABLE3.get(method, {}).get(task) if skip == 0.5 else None
        return (value, None) if value is not None else None

    return _grid_table("table3", "Table 3: clarity ratio (% of labelled queries the teacher could answer)",
                       records, "clarity", paper, reference, include_queryless=False, suffix="%")


def table2(records: list[RunRecord], paper: bool) -> Table | None:
    """Rows budget x columns (task, method): only for (task, method, skip rate) with two or more budgets."""
    from clarify.paper_results import TABLE2, TABLE2_NOTES

    asking = [r for r in records if _asks_queries(r.method, records) and not r.variant]
    columns = sorted({(r.skip_rate, r.task, r.method) for r in asking},
                     key=lambda c: (c[0], _task_order(c[1]), _method_order(c[2])))
    columns = [c for c in columns if len({r.budget for r in asking if (r.skip_rate, r.task, r.method) == c}) > 1]
    if not columns:
        return None
    budgets = sorted({r.budget for r in asking if (r.skip_rate, r.task, r.method) in columns})
    header = ["Queries", "", *[f"{t} {m} (eps {s:g})" for s, t, m in columns]]
    rows, csv_rows = [], []
    cells = {(b, c): _stats([r for r in asking if (r.skip_rate, r.task, r.method) == c and r.budget == b], "policy")
             for b in budgets for c in columns}
    asked = max(c.seeds for c in cells.values())
    referenced: set[str] = set()  # methods whose paper numbers the table prints
    for budget in budgets:
        row = [str(budget), ""]
        for column in columns:
            stats = cells[(budget, column)]
            text = stats.text(2, asked) + stats.note(asked)
            reference = TABLE2.get(column[1], {}).get(column[2], {}).get(budget) if paper and column[0] == 0.5 else None
            if reference:
                text += f" (paper {reference[0]:.2f} ± {reference[1]:.2f})"
                referenced.add(column[2])
            row.append(text)
            csv_rows.append({"table": "table2", "block": column[0], "row": budget, "column": f"{column[1]} {column[2]}",
                             "mean": stats.mean, "std": stats.std, "seeds_finished": len(stats.values),
                             "seeds_asked": max(asked, stats.seeds), "failed": stats.failed,
                             "unfinished": stats.unfinished, "status": stats.status,
                             "paper_mean": reference[0] if reference else None,
                             "paper_std": reference[1] if reference else None})
        rows.append(row)
    notes = ["Mean ± std over seeds of the last-5-evaluation mean."]
    notes += [TABLE2_NOTES[m] for m in sorted(referenced) if m in TABLE2_NOTES]
    return Table("table2", "Table 2: policy performance by number of queries", header, rows, csv_rows, notes,
                 _left_out_notes(cells.values()))


def _ablation_table(name: str, title: str, records: list[RunRecord], paper: bool, axis: Callable[[RunRecord], Any],
                    keep: Callable[[RunRecord], bool], label: Callable[[Any], str],
                    reference: Callable[[Any, str], tuple[float, float] | None]) -> Table | None:
    """CLARIFY's runs at skip rate 0.5 with ``keep``, one row per value of ``axis`` (needs two or more)."""
    runs = [r for r in records if r.method == "clarify" and r.skip_rate == 0.5 and keep(r)]
    runs = [r for r in runs if r.budget == _table_budget(runs, r.task)]
    values = sorted({axis(r) for r in runs}, key=str, reverse=True)
    if len(values) < 2:
        return None
    tasks = [t for _, t in sorted({_task_order(r.task) for r in runs})]
    cells = {(v, t): _stats([r for r in runs if axis(r) == v and r.task == t], "policy") for v in values for t in tasks}
    asked = max(c.seeds for c in cells.values())
    texts = {k: c.text(2, asked) + c.note(asked) for k, c in cells.items()}
    for t in tasks:
        means = {v: m for v in values if (m := cells[(v, t)].mean) is not None}
        for v, text in _mark({v: texts[(v, t)] for v in means}, means).items():
            texts[(v, t)] = text
    rows, csv_rows = [], []
    for v in values:
        row = [label(v), ""]
        for t in tasks:
            ref = reference(v, t) if paper else None
            row.append(texts[(v, t)] + (f" (paper {ref[0]:.2f} ± {ref[1]:.2f})" if ref else ""))
            stats = cells[(v, t)]
            csv_rows.append({"table": name, "block": 0.5, "row": label(v), "column": t, "mean": stats.mean,
                             "std": stats.std, "seeds_finished": len(stats.values),
                             "seeds_asked": max(asked, stats.seeds),
                             "failed": stats.failed, "unfinished": stats.unfinished, "status": stats.status,
                             "paper_mean": ref[0] if ref else None, "paper_std": ref[1] if ref else None})
        rows.append(row)
    return Table(name, title, ["Variant", "", *tasks], rows, csv_rows,
                 ["CLARIFY at skip rate 0.5; mean ± std over seeds of the last-5-evaluation mean."],
                 _left_out_notes(cells.values()))


def _selector(record: RunRecord) -> str:
    return record.settings.get("selection.selector") or "rejection"


def _losses(record: RunRecord) -> tuple[bool, bool]:
    settings = record.settings
    return bool(settings.get("encoder.use_amb_loss", True)), bool(settings.get("encoder.use_quad_loss", True))


def _others_default(record: RunRecord, ignore: tuple[str, ...]) -> bool:
    """True when the run's variant differs from the profile's defaults only in ``ignore``d settings."""
    names = [part.split("=")[0] for part in record.variant.split(", ") if part and not part.startswith("profile ")]
    return all(any(key.endswith(n) for key in ignore) for n in names)


def table4(records: list[RunRecord], paper: bool) -> Table | None:
    from clarify.paper_results import TABLE4

    return _ablation_table(
        "table4", "Table 4: query selection (rejection sampling vs. the rho_clr-density selector)", records, paper,
        axis=_selector, keep=lambda r: _losses(r) == (True, True) and _others_default(r, ("selection.selector",)),
        label=lambda v: "CLARIFY (rejection sampling)" if v == "rejection" else f"{v}-based",
        reference=lambda v, t: TABLE4.get(v, {}).get(t))


def table6(records: list[RunRecord], paper: bool) -> Table | None:
    from clarify.paper_results import TABLE6

    def label(v):
        return f"L_amb {'on' if v[0] else 'off'}, L_quad {'on' if v[1] else 'off'}"

    return _ablation_table(
        "table6", "Table 6: CLARIFY with and without L_amb and L_quad", records, paper, axis=_losses,
        keep=lambda r: _selector(r) == "rejection"
        and _others_default(r, ("encoder.use_amb_loss", "encoder.use_quad_loss")),
        label=label, reference=lambda v, t: TABLE6.get(v, {}).get(t))


COST_COLUMNS = (
    ("Load", "load_s"), ("Selection", "rounds.selection_s"), ("Teacher", "rounds.teacher_s"),
    ("Encoder", "rounds.encoder_s"), ("Reward", "rounds.reward_s"), ("Diagnostics", "rounds.diagnostics_s"),
    ("Relabel", "relabel_s"), ("Compile", "policy.compile_s"), ("Updates", "policy.updates_s"),
    ("Evaluation", "policy.evaluation_s"), ("Total", "total_s"),
)
"""Columns of the cost table: header -> field of ``summary.json["cost"]`` (docs/performance.md)."""


def _cost_seconds(record: RunRecord, dotted: str) -> float | None:
    node: Any = (record.summary or {}).get("cost")
    for name in dotted.split("."):
        node = node.get(name) if isinstance(node, dict) else None
    return _number(node)


def _seconds_text(seconds: float) -> str:
    return f"{seconds:.2f}" if seconds < 10 else f"{seconds:.1f}" if seconds < 100 else f"{seconds:.0f}"


def cost_table(records: list[RunRecord], paper: bool = False) -> Table | None:
    """Where each cell's time went: mean seconds per section over its finished seeds (``summary.json["cost"]``)."""
    groups: dict[tuple, list[RunRecord]] = {}
    for record in records:
        asks = _asks_queries(record.method, records)
        key = (_task_order(record.task), _method_order(record.method), record.variant,
               record.skip_rate if asks else None, record.budget if asks else None)
        groups.setdefault(key, []).append(record)
    if not groups:
        return None
    header = ["Task", "Method", "Skip rate", "Labels", "Seeds", *(name for name, _ in COST_COLUMNS)]
    rows, csv_rows = [], []
    for key in sorted(groups, key=lambda k: (k[0], k[1], k[2], -1.0 if k[3] is None else k[3], k[4] or 0)):
        (_, task), (_, method), variant, skip, budget = key
        by_seed: dict[int, RunRecord] = {}
        for record in groups[key]:  # one run per seed, a finished one first (as the other tables)
            kept = by_seed.get(record.seed)
            if kept is None or (record.status == "finished" and kept.status != "finished"):
                by_seed[record.seed] = record
        finished = [r for r in by_seed.values() if r.status == "finished"]
        measured = [r for r in finished if _cost_seconds(r, "total_s") is not None]
        resumed = sum(bool((r.summary or {}).get("cost", {}).get("resumed")) for r in measured)
        seeds = f"{len(measured)}/{len(by_seed)}" + (f" ({resumed} resumed)" if resumed else "")
        label = _row_label(method, variant)
        row = [task, label, "-" if skip is None else f"{skip:g}", "-" if budget is None else str(budget), seeds]
        for _, field_name in COST_COLUMNS:
            values = [v for r in measured if (v := _cost_seconds(r, field_name)) is not None]
            mean = float(np.mean(values)) if values else None
            row.append("n/a" if mean is None else _seconds_text(mean))
            csv_rows.append({"table": "cost", "block": task, "row": label if skip is None else f"{label} ε={skip:g}",
                             "column": field_name, "mean": mean, "std": float(np.std(values)) if values else None,
                             "seeds_finished": len(values), "seeds_asked": len(by_seed),
                             "failed": sum(r.status == "failed" for r in by_seed.values()),
                             "unfinished": sum(r.status == "unfinished" for r in by_seed.values()),
                             "status": "finished" if values else "n/a"})
        rows.append(row)
    notes = ["Mean wall-clock seconds over the finished seeds that recorded a breakdown (Seeds: those / seeds "
             "found); n/a: none did (a summary from before the breakdown, or no finished run). Rounds: all label "
             "rounds together. A resumed run counts its last process only. docs/performance.md says what each "
             "section holds."]
    return Table("cost", "Cost per run (seconds)", header, rows, csv_rows, notes)


def status_table(records: list[RunRecord]) -> Table:
    """Counts by state, and each failed run with its error."""
    counts = {s: sum(r.status == s for r in records) for s in ("finished", "unfinished", "failed", "missing")}
    rows = [[s, str(n)] for s, n in counts.items()]
    notes = [f"- failed: `{r.path}`: {r.error}" for r in records if r.status == "failed"]
    return Table("status", "Runs", ["State", "Runs"], rows, [], notes)


def human_table(records: list[RunRecord]) -> Table | None:
    """The paper's real-human table: each human-labelled run's clarity and accuracy, beside the scripted teacher's."""
    from clarify.label_app import human_columns, is_human_run

    rows = []
    for record in records:
        if not is_human_run(record.path):
            continue
        columns = human_columns(record.path) or {}

        def num(key: str) -> str:
            value = columns.get(key)
            return "-" if value is None else f"{value:.3f}"

        rows.append([record.task, record.method, str(record.seed), str(columns.get("human_labels", 0)),
                     num("human_clarity_ratio"), num("human_accuracy"), num("scripted_clarity_ratio"),
                     num("agreement_with_scripted")])
    if not rows:
        return None
    header = ["Task", "Method", "Seed", "Human labels", "Human clarity ratio", "Human accuracy",
              "Scripted clarity ratio (same pairs)", "Agreement with scripted"]
    return Table("human", "Real human labels (the paper's Table 5 columns)", header, rows,
                 [dict(zip(header, row)) for row in rows])


@dataclass
class Report:
    tables: list[Table]
    files: list[Path]

    @property
    def markdown(self) -> str:
        return "\n".join(t.markdown() for t in self.tables)

    @property
    def warnings(self) -> list[str]:
        """Every table's left-out runs, each once."""
        return list(dict.fromkeys(w.removeprefix("- ") for t in self.tables for w in t.warnings))


def write_report(root: str | Path, out: str | Path | None = None, paper: bool = False) -> Report:
    """The paper's tables (Markdown and CSV) and figures for every run under ``root``, into ``out``
    (default ``root/report``)."""
    root = Path(root)
    out = Path(out) if out is not None else root / "report"
    records, _ = collect_runs(root, skip=(out,))
    builds = (table1, table2, table3, table4, table6, cost_table)
    tables = [t for build in builds if (t := build(records, paper)) is not None]
    if (human := human_table(records)) is not None:
        tables.append(human)
    tables.append(status_table(records))
    try:
        (out / "figures").mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise os_error(out, error) from None
    files: list[Path] = []
    for table in tables:
        if table.csv_rows:
            files.append(_write_text(out / f"{table.name}.md", table.markdown()))
            files.append(_write_text(out / f"{table.name}.csv", table.csv()))
    report = Report(tables, files)
    files.append(_write_text(out / "report.md", report.markdown))
    files += plot_sweep(records, out / "figures")
    return report


def _write_text(path: Path, text: str) -> Path:
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def _curves(records: list[RunRecord]) -> dict[str, list[tuple[list, list]]]:
    """Per run: the policy's evaluation curve and the per-round batch clarity, from metrics.jsonl."""
    out: dict[str, list[tuple[list, list]]] = {"policy": [], "clarity": []}
    for record in records:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                events = RunDir(record.path).read_metrics()
            except ClarifyError:
                continue
        evals = [e for e in events if e.get("event") == "eval" and _has(e, "step", "score")]
        rounds = [e for e in events if e.get("event") == "round" and _has(e, "labels_total", "batch_clarity_ratio")]
        out["policy"].append(([e["step"] for e in evals], [e["score"] for e in evals]))
        out["clarity"].append(([e["labels_total"] for e in rounds], [e["batch_clarity_ratio"] for e in rounds]))
    return out


def plot_sweep(records: list[RunRecord], folder: Path) -> list[Path]:
    """Learning curves and clarity per round: one figure per skip rate, a panel per task, a line per method
    (mean over finished seeds, shaded ± std), at the budget Table 1 shows."""
    finished = [r for r in records if r.status == "finished"]
    if not finished:
        return []
    plt = _plt()
    written = []
    tasks = [t for _, t in sorted({_task_order(r.task) for r in finished})]
    budgets = {t: _table_budget(finished, t) for t in tasks}
    for skip in sorted({r.skip_rate for r in finished if not math.isnan(r.skip_rate)}):
        runs = [r for r in finished if r.budget == budgets[r.task]
                and (r.skip_rate == skip or not _asks_queries(r.method, records))]
        figures = (("policy", "score", "learning_curves"), ("clarity", "batch clarity ratio", "clarity_per_round"))
        for kind, ylabel, name in figures:
            fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.2), squeeze=False)
            drawn = False
            for ax, task in zip(axes[0], tasks):
                lines = sorted({(r.method, r.variant) for r in runs if r.task == task},
                               key=lambda mv: (_method_order(mv[0]), mv[1]))
                for i, mv in enumerate(lines):
                    curves = _curves([r for r in runs if r.task == task and (r.method, r.variant) == mv])[kind]
                    points: dict[float, list[float]] = {}
                    for xs, ys in curves:
                        for x, y in zip(xs, ys):
                            points.setdefault(x, []).append(y)
                    if not points:
                        continue
                    x = np.array(sorted(points))
                    mean = np.array([np.mean(points[v]) for v in x])
                    std = np.array([np.std(points[v]) for v in x])
                    ax.plot(x, mean, "o-", ms=3, color=f"C{i}", label=_row_label(*mv))
                    ax.fill_between(x, mean - std, mean + std, color=f"C{i}", alpha=0.2)
                    drawn = True
                ax.set(title=task, xlabel="IQL updates" if kind == "policy" else "labels", ylabel=ylabel)
                if kind == "clarity":
                    ax.set_ylim(0, 1.02)
                if ax.has_data():
                    ax.legend(fontsize=7)
            fig.suptitle(f"skip rate {skip:g}")
            fig.tight_layout()
            if drawn:
                written.append(_save(fig, folder / f"{name}_eps{skip:g}.png", plt))
            else:
                plt.close(fig)
    return written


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
    plt = plt or _plt()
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
    return _save(fig, run.figures / "embedding_diagnostics.png", plt)
