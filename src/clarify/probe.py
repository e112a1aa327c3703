"""``clarify data probe``: how much a dataset's reward matters — its *headroom* (issue 18).

A dataset can only test a reward-learning method if the reward decides the policy's success. The
probe trains the policy learner on the file three times per seed and scores each as a run does:

- ``true``: IQL on the true reward (the ``iql-gt`` row, the paper's upper bound);
- ``zero``: IQL on a constant reward (LiRE's trivial-reward check, method ``iql-zero``);
- ``bc``: behaviour cloning (IQL's actor with uniform weights, method ``bc``);
- ``mr`` (asked for, not a default row: it needs labels): the paper's MR row, preferences from the
  scripted teacher at the task's budget (1,000 labels on Metaworld) and its default ε = 0.5.

Each training is an ordinary run directory under ``out`` (resumable, readable by ``clarify
report``); ``probe.json`` there holds the figures. The *regime* the paper's Table 1 poses, as
issue 18 calibrates it on the paper's reference rows: the true reward reaches ``REGIME_TRUE_MIN``
and neither trivial learner gets beyond ``REGIME_TRIVIAL_MAX`` or a third of the true reward's
score (on DMControl, returns: only the ratio applies); with the ``mr`` row, also that MR at the
paper's budget stays far below the true reward (``mr_ratio_ok``), as the paper's MR row does.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from clarify.configs import PROFILES, RunConfig, resolve
from clarify.errors import ClarifyError
from clarify.tasks import check_seed, get_task

PROBE_REWARDS: dict[str, str] = {"true": "iql-gt", "zero": "iql-zero", "bc": "bc"}
"""The default probe rows (no labels asked) -> the method that trains each."""
PROBE_ROWS: dict[str, str] = {**PROBE_REWARDS, "mr": "mr"}
"""Every probe row -> its method; ``mr`` learns its reward from the scripted teacher's labels."""
MR_ROW_SETTINGS: dict[str, Any] = {"feedback": 0, "teacher": {"skip_rate": 0.5}}
"""The mr row at the paper's Table 1 setting: the task's budget (Table 8) and epsilon = 0.5."""
REGIME_TRUE_MIN = 60.0
"""Success (%) the true reward must reach (issue 18: the paper's IQL-GT rows are 72-100 %)."""
REGIME_TRIVIAL_MAX = 25.0
"""Success (%) that neither the constant reward nor behaviour cloning may exceed..."""
REGIME_TRIVIAL_RATIO = 1 / 3
"""... unless it stays below this share of the true reward's score."""
REGIME_MR_RATIO_MAX: dict[str, float] = {
    "dial-turn": 0.5, "hammer": 0.5, "sweep-into": 0.5, "box-close": 0.1, "peg-insert-side": 0.1,
}
"""Issue 18: MR / IQL-GT at most this on these tasks (the paper's own ratios: 0.19, 0.002, 0.29,
0.003, 0.10)..."""
REGIME_MR_RATIO_TOLERANCE = 0.15
"""... and on the other tasks within this of the paper's own MR / IQL-GT ratio (drawer-open 0.51,
handle-pull-side 0.80)."""
PROBE_FILE = "probe.json"


@dataclass(frozen=True)
class ProbeJob:
    """One training of the probe: a row (true / zero / bc) at one seed."""

    row: str
    seed: int
    task: str
    dataset: str
    run_dir: str
    profile: str
    device: str


def _run_job(job: ProbeJob) -> dict[str, Any]:
    import torch

    from clarify.pipeline import Run

    torch.set_num_threads(1)  # probe workers share the cores, one thread each (NOTES.md: oversubscription)
    config = row_config(job.row, job.task, job.seed, job.profile, job.device)
    summary = Run(config, job.dataset, job.run_dir, progress=False, profile=job.profile).execute()
    return {"row": job.row, "seed": job.seed, "run_dir": job.run_dir, "score": summary["policy"]["last5_mean"],
            "curve": summary["policy"]["curve"], "wall_time_s": summary.get("wall_time_s")}


def row_config(row: str, task: str, seed: int, profile: str, device: str) -> RunConfig:
    """The run config of one probe row at one seed."""
    settings = MR_ROW_SETTINGS if row == "mr" else {}
    return resolve(profile, {"task": task, "method": PROBE_ROWS[row], "seed": seed, "device": device, **settings})


def default_out(dataset: str | Path) -> Path:
    path = Path(dataset)
    return path.with_name(path.stem + ".probe")


def meets_regime(true_score: float, trivial_score: float, metric: str) -> bool:
    """Issue 18's regime: the true reward succeeds and a trivial reward does not (see module doc)."""
    trivial_cap = REGIME_TRIVIAL_RATIO * true_score
    if metric == "success_rate":
        return true_score >= REGIME_TRUE_MIN and trivial_score <= max(REGIME_TRIVIAL_MAX, trivial_cap)
    return trivial_score <= trivial_cap


def paper_mr_ratio(task: str) -> float | None:
    """The paper's Table 1 MR (epsilon 0.5) / IQL-GT on ``task``, or None where it lists neither."""
    from clarify.paper_results import TABLE1

    mr, true = TABLE1[0.5]["mr"].get(task), TABLE1[None]["iql-gt"].get(task)
    return None if mr is None or true is None else mr[0] / true[0]


def mr_ratio_ok(task: str, ratio: float) -> bool:
    """Issue 18's third condition: MR at the paper's budget far below the true reward, as in the paper."""
    if task in REGIME_MR_RATIO_MAX:
        return ratio <= REGIME_MR_RATIO_MAX[task]
    paper = paper_mr_ratio(task)
    return paper is not None and abs(ratio - paper) <= REGIME_MR_RATIO_TOLERANCE


def probe(
    dataset: str | Path,
    out: str | Path | None = None,
    profile: str = "long",
    seeds: tuple[int, ...] = (0,),
    rows: tuple[str, ...] = tuple(PROBE_REWARDS),
    workers: int = 1,
    device: str = "cpu",
    on_result=None,
) -> dict[str, Any]:
    """Train every probe row at every seed on ``dataset`` and return (and write) the figures.

    Finished runs are read back, unfinished ones resume, so an interrupted probe continues.
    """
    from clarify.data.io import load_dataset

    if profile not in PROFILES:
        raise ClarifyError(f"unknown profile {profile!r}; known: {', '.join(PROFILES)}")
    known = ", ".join(PROBE_ROWS)
    if unknown := [r for r in rows if r not in PROBE_ROWS]:
        raise ClarifyError(f"unknown probe row(s) {', '.join(unknown)}; known: {known}")
    if not rows or len(set(rows)) != len(rows):
        given = ",".join(rows) or "none"
        raise ClarifyError(f"probe rows must be distinct and at least one, among {known}, got {given}")
    if not seeds or len(set(seeds)) != len(seeds):
        raise ClarifyError(f"probe seeds must be distinct and at least one, got {list(seeds)}")
    for seed in seeds:
        check_seed(seed)
    if workers < 1:
        raise ClarifyError(f"workers must be >= 1, got {workers}")
    data = load_dataset(dataset)  # validates the file before anything is written
    spec = get_task(data.task)
    info = data.info()
    for row in rows:  # every run's config is checked before the first one starts
        row_config(row, spec.name, seeds[0], profile, device)
    from clarify.runs import check_writable

    root = check_writable(Path(out) if out is not None else default_out(dataset))
    jobs = [ProbeJob(row, seed, spec.name, str(Path(dataset).resolve()), str(root / f"{row}-seed{seed}"), profile,
                     device) for seed in seeds for row in rows]
    results: list[dict[str, Any]] = []
    if workers == 1:
        for job in jobs:
            results.append(_run_job(job))
            if on_result:
                on_result(results[-1])
    else:
        with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=get_context("forkserver")) as pool:
            for result in pool.map(_run_job, jobs):
                results.append(result)
                if on_result:
                    on_result(result)
    report = summarise(results, spec.name, spec.metric, profile, info, str(dataset))
    from clarify.runs import write_json

    write_json(root / PROBE_FILE, report)
    return report


def summarise(results: list[dict[str, Any]], task: str, metric: str, profile: str, info: dict, dataset: str) -> dict:
    out_rows: dict[str, dict[str, Any]] = {}
    for row in PROBE_ROWS:
        mine = sorted((r for r in results if r["row"] == row), key=lambda r: r["seed"])
        if not mine:
            continue
        scores = [float(r["score"]) for r in mine]
        out_rows[row] = {"method": PROBE_ROWS[row], "seeds": [r["seed"] for r in mine], "scores": scores,
                         "mean": float(np.mean(scores)), "std": float(np.std(scores)),
                         "runs": [r["run_dir"] for r in mine]}
    report: dict[str, Any] = {"dataset": dataset, "task": task, "source": info.get("source"),
                              "quality": info.get("quality"), "episodes": info.get("episodes"),
                              "episode_success_rate": info.get("episode_success_rate"),
                              "profile": profile, "metric": metric, "rows": out_rows}
    if "true" in out_rows:
        trivial = [out_rows[r]["mean"] for r in ("zero", "bc") if r in out_rows]
        if trivial:
            true_mean = out_rows["true"]["mean"]
            report["headroom"] = true_mean - max(trivial)
            report["regime"] = meets_regime(true_mean, max(trivial), metric)
        if "mr" in out_rows and out_rows["true"]["mean"] > 0:
            report["mr_ratio"] = out_rows["mr"]["mean"] / out_rows["true"]["mean"]
            report["paper_mr_ratio"] = paper_mr_ratio(task)
            report["mr_ratio_ok"] = mr_ratio_ok(task, report["mr_ratio"])
            if "regime" in report:
                report["regime"] = report["regime"] and report["mr_ratio_ok"]
    return report


def format_probe(report: dict) -> str:
    unit = "%" if report["metric"] == "success_rate" else ""
    name = {"true": "true reward (iql-gt)", "zero": "constant reward (iql-zero)", "bc": "behaviour cloning (bc)",
            "mr": "mr (task budget, eps 0.5)"}
    lines = [f"{report['dataset']}: {report['task']}, source {report['source']}, quality {report['quality']}, "
             f"{report['episodes']} episodes; {report['metric']} of the policy ({report['profile']} profile)"]
    for row, r in report["rows"].items():
        seeds = " ".join(f"{s:.1f}" for s in r["scores"])
        lines.append(f"  {name[row]:<28}{r['mean']:6.1f}{unit} ± {r['std']:4.1f}   seeds {r['seeds']}: {seeds}")
    if report.get("episode_success_rate") is not None:
        lines.append(f"  {'episodes that succeed':<28}{100 * report['episode_success_rate']:6.1f}%")
    if "mr_ratio" in report:
        task, paper = report["task"], report["paper_mr_ratio"]
        bound = (f"<= {REGIME_MR_RATIO_MAX[task]:g}" if task in REGIME_MR_RATIO_MAX
                 else f"within {REGIME_MR_RATIO_TOLERANCE:g} of the paper's")
        paper_text = "" if paper is None else f", paper {paper:.3f}"
        lines.append(f"  {'mr / true':<28}{report['mr_ratio']:6.2f}   (regime: {bound}{paper_text})")
    if "headroom" in report:
        verdict = "meets" if report["regime"] else "does not meet"
        mr_part = ", mr / true as above" if "mr_ratio" in report else "; add --rows ...,mr for its mr condition"
        lines.append(f"  {'headroom':<28}{report['headroom']:6.1f}{unit}  (true - best trivial); {verdict} "
                     f"the paper's regime (true >= {REGIME_TRUE_MIN:g}%, trivial <= "
                     f"max({REGIME_TRIVIAL_MAX:g}%, true/3){mr_part})")
    return "\n".join(lines)


