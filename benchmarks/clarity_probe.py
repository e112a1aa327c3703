"""The label phase of one run (Algorithm 1's reward learning, no IQL), with CLARIFY's embedding
diagnostics (``clarify.embedding.diagnostics``) after every round: the measurement behind docs/clarity.md.

    OMP_NUM_THREADS=1 python benchmarks/clarity_probe.py --task hammer --method clarify --seed 0 \\
        --dataset /work/data/hammer-300.h5 --out /work/runs/clarity/hammer-clarify-s0 \\
        --profile fast --feedback 500 --skip-rate 0.5 --set encoder.norm_form=sphere

``clarity_probe.py replay RUN_DIR...`` splits a finished run's last selection into its steps
(acceptance, then disagreement or a random pick) and measures each one's clarity.
``clarity_probe.py table RUN_DIR...`` prints one JSON row per run (clarity ratio, embedding
Spearman, mean ||z||, accepted share, wall time).

The run directory is the pipeline's own (config.json, metrics.jsonl, labels.npz, checkpoints/), plus
``embedding`` records in metrics.jsonl and a ``probe_summary.json``. The clarity ratio depends only on
the label rounds, so this is the whole measurement for it. Diagnostics read true returns (evaluation
only): they are computed on held-out random pairs drawn from their own seeded stream and never reach
a learner or a selector.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

from clarify.configs import resolve
from clarify.feedback.queries import sample_queries
from clarify.pipeline import Run
from clarify.runs import write_json
from clarify.selection.diagnostics import pair_distances, round_diagnostics


def parse_value(text: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def nested(assignments: list[str]) -> dict:
    out: dict = {}
    for item in assignments:
        key, _, value = item.partition("=")
        node = out
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = parse_value(value)
    return out


class ProbedRun(Run):
    """A pipeline Run that measures its embedding after every closed round."""

    def __init__(self, *args, heldout_pairs: int = 2000, **kwargs):
        super().__init__(*args, **kwargs)
        rng = np.random.default_rng([self.config.seed, 7])  # its own stream: the run's streams are untouched
        self.probe_pairs = sample_queries(self.segments, rng, heldout_pairs)
        self.probe_segments = self.segments.sample(rng, 1000)
        teacher = self.scripted_teacher
        returns = teacher.segment_returns(self.probe_pairs.ravel()).reshape(-1, 2)
        self.probe_gaps = np.abs(returns[:, 0] - returns[:, 1])
        self.probe_segment_returns = teacher.segment_returns(self.probe_segments)

    def _close_round(self) -> None:
        selection = self.parts.feedback.round_metrics().get("selection", {}) if self.parts.feedback else {}
        super()._close_round()
        encoder = self.parts.encoder
        if encoder is None:
            return
        diag = {
            key.removeprefix("embedding_"): value
            for key, value in round_diagnostics(
                encoder.embed, self.probe_pairs, self.probe_gaps, self.scripted_teacher.skip_threshold,
                self.buffer.queries, self.buffer.label, self.config.selection,
            ).items()
        }
        labelled_d, _ = pair_distances(encoder.embed, self.buffer.queries)
        # Issue 9.8: does the embedding's first principal component order segments by return?
        zs = encoder.embed(self.probe_segments)
        centred = zs - zs.mean(axis=0)
        pc1 = centred @ np.linalg.svd(centred, full_matrices=False)[2][0]
        diag["pc1_return_spearman"] = float(abs(spearmanr(pc1, self.probe_segment_returns).statistic))
        diag["labelled_clear_mean_distance"] = float(labelled_d[self.buffer.label != 2].mean())
        diag["labelled_nocop_mean_distance"] = (
            float(labelled_d[self.buffer.label == 2].mean()) if (self.buffer.label == 2).any() else None
        )
        diag["selection_accepted_share"] = selection.get("accepted_share")
        self.dir.log("embedding", round=self.closed_rounds - 1, **diag)


def summarise(run_dir: str | Path) -> dict:
    """One row of docs/clarity.md from a probed run directory."""
    run_dir = Path(run_dir)
    records = [json.loads(line) for line in open(run_dir / "metrics.jsonl")]
    rounds = [r for r in records if r.get("event") == "round"]
    embedding = [r for r in records if r.get("event") == "embedding"]
    accepted = [r.get("selection", {}).get("accepted_share") for r in rounds]
    accepted = [a for a in accepted if a is not None]
    summary_file = run_dir / "probe_summary.json"
    probe = json.loads(summary_file.read_text()) if summary_file.is_file() else {}

    def mean(values: list) -> float | None:
        values = [v for v in values if v is not None]
        return float(np.mean(values)) if values else None

    return {
        "run": run_dir.name,
        "clarity_ratio": rounds[-1]["clarity_ratio"] if rounds else None,
        "spearman_mean": mean([e.get("spearman") for e in embedding]),
        "spearman_last": embedding[-1].get("spearman") if embedding else None,
        "clear_auc_last": embedding[-1].get("clear_auc") if embedding else None,
        "accept_clarity_mean": mean([e.get("accept_clarity") for e in embedding[:-1]]),
        "mean_norm": mean([e.get("mean_norm") for e in embedding]),
        "accepted_share_mean": mean(accepted),
        "wall_time_s": probe.get("wall_time_s"),
    }


def replay(run_dir: str | Path, repeats: int = 20) -> dict:
    """Split CLARIFY's selection with a finished run's final encoder and reward model into its steps:
    the clarity (true, evaluation-only) of uniform pools, of the candidates rejection sampling accepts,
    of the M most disagreed-upon accepted ones (the paper's text), of a random M of the accepted, and
    of the M most disagreed-upon in the whole pool (OPRL); mean over ``repeats`` fresh pools."""
    import tempfile

    from clarify.configs import from_dict
    from clarify.feedback.buffer import PreferenceBuffer, load_labels
    from clarify.selection.rejection import RejectionSelector
    from clarify.selection.types import SelectionContext

    run_dir = Path(run_dir)
    stored = json.loads((run_dir / "config.json").read_text())
    config = from_dict(stored)
    run = Run(config, stored["dataset"], tempfile.mkdtemp(), progress=False)
    parts = run.parts
    parts.encoder.model.load_state_dict(torch.load(run_dir / "checkpoints/encoder.pt", weights_only=False)["model"])
    parts.reward.load_state_dict(torch.load(run_dir / "checkpoints/reward.pt", weights_only=False))
    labels = load_labels(run_dir / "labels.npz")
    buffer = PreferenceBuffer()
    buffer.add(np.stack([labels["start0"], labels["start1"]], axis=1), labels["label"], 0)
    context = SelectionContext(run.segments, buffer, disagreement=parts.reward.disagreement, embed=parts.encoder.embed)
    teacher, m = run.scripted_teacher, config.query_batch

    def clear(queries: np.ndarray) -> np.ndarray:
        returns = teacher.segment_returns(queries.ravel()).reshape(-1, 2)
        return np.abs(returns[:, 0] - returns[:, 1]) >= teacher.skip_threshold

    rows: dict[str, list[float]] = {k: [] for k in ("uniform", "accepted", "accepted_top_disagreement",
                                                    "accepted_random", "pool_top_disagreement", "accepted_share")}
    for repeat in range(repeats):
        rng = np.random.default_rng(repeat)
        pool, distances, density = RejectionSelector(config.selection)._pool_and_density(context, rng, m)
        accepted = rng.random(len(pool)) < density.acceptance(distances)
        is_clear, kept = clear(pool), pool[accepted]
        top = np.argsort(-parts.reward.disagreement(kept))[:m]
        rows["uniform"].append(is_clear.mean())
        rows["accepted"].append(is_clear[accepted].mean())
        rows["accepted_top_disagreement"].append(is_clear[accepted][top].mean())
        rows["accepted_random"].append(is_clear[accepted][rng.permutation(len(kept))[:m]].mean())
        rows["pool_top_disagreement"].append(is_clear[np.argsort(-parts.reward.disagreement(pool))[:m]].mean())
        rows["accepted_share"].append(accepted.mean())
    return {"run": run_dir.name} | {k: round(float(np.mean(v)), 3) for k, v in rows.items()}


def main() -> None:
    import sys

    if len(sys.argv) > 1 and sys.argv[1] == "replay":  # clarity_probe.py replay RUN_DIR...
        torch.set_num_threads(1)
        for run_dir in sys.argv[2:]:
            print(json.dumps(replay(run_dir)))
        return

    if len(sys.argv) > 1 and sys.argv[1] == "table":  # clarity_probe.py table RUN_DIR...
        for run_dir in sys.argv[2:]:
            print(json.dumps(summarise(run_dir)))
        return
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", required=True)
    parser.add_argument("--method", default="clarify")
    parser.add_argument("--dataset", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--profile", default="fast")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--feedback", type=int, default=500)
    parser.add_argument("--skip-rate", type=float, default=0.5)
    parser.add_argument("--set", action="append", default=[], help="dotted override, e.g. encoder.norm_form=sphere")
    args = parser.parse_args()
    torch.set_num_threads(1)

    overrides = nested(args.set) | {"task": args.task, "method": args.method, "seed": args.seed,
                                    "feedback": args.feedback}
    overrides.setdefault("teacher", {})["skip_rate"] = args.skip_rate
    config = resolve(args.profile, overrides)
    start = time.time()
    run = ProbedRun(config, args.dataset, args.out, progress=False, profile=args.profile)
    with run.dir.lock():
        run.open()
        try:
            quality = run.learn_reward()
        finally:
            run._writer.close()
    records = [json.loads(line) for line in open(Path(args.out) / "metrics.jsonl")]
    embedding = [r for r in records if r.get("event") == "embedding"]
    rounds = [r for r in records if r.get("event") == "round"]
    summary = {
        "task": args.task, "method": args.method, "seed": args.seed, "profile": args.profile,
        "overrides": args.set, "labels": run.buffer.counts(), "reward": quality,
        "embedding_spearman": [e["spearman"] for e in embedding],
        "embedding_clear_auc": [e["clear_auc"] for e in embedding],
        "embedding_mean_norm": [e.get("mean_norm") for e in embedding],
        "embedding_pc1_return_spearman": [e["pc1_return_spearman"] for e in embedding],
        "accepted_share": [r.get("selection", {}).get("accepted_share") for r in rounds],
        "batch_clarity": [r["batch_clarity_ratio"] for r in rounds],
        "wall_time_s": round(time.time() - start, 1),
    }
    write_json(Path(args.out) / "probe_summary.json", summary)
    print(json.dumps({k: summary[k] for k in ("task", "method", "seed", "overrides", "labels", "wall_time_s")}))


if __name__ == "__main__":
    main()
