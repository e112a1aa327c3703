"""``clarify demo``: small scripted datasets, then several methods at skip rate 0.5 (``fast`` profile).

The demo is one preset of the sweep (``clarify.sweep.presets.demo_jobs``), run by the sweep's executor and
schedule: its datasets first (each once, under a lock), then its runs two at a time on two worker processes.
While they train, a status line per run (method, phase, round or policy step) is read from each run's
``metrics.jsonl``: live on a terminal, as plain lines when the output is not one.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

from clarify.errors import ClarifyError
from clarify.report import format_table, plot_comparison
from clarify.runs import RunDir
from clarify.sweep import DatasetReady, Job, LocalExecutor, Outcome, Waiting, demo_jobs, run_jobs, stopped_on_exit
from clarify.sweep import ensure_dataset as ensure_dataset  # the sweep's: the demo's workers make its datasets

DEMO_TASKS = ("dial-turn",)
DEMO_METHODS = ("mr", "oprl", "clarify")
DEMO_SKIP_RATE = 0.5


def run_status(root: Path) -> str:
    """One line on where a run is, from the last record of its metrics.jsonl."""
    run = RunDir(root)
    if run.summary.is_file():
        return "finished"
    if not run.metrics.is_file():
        return "starting"
    records = run.read_metrics()
    if not records:
        return "starting"
    last = records[-1]
    if last.get("event") == "round":
        labels, round_number = last.get("labels_total"), last.get("round", 0) + 1
        return f"labels {labels} (round {round_number}), clear {last.get('clarity_ratio', 0):.2f}"
    if last.get("event") == "eval":
        return f"policy update {last.get('step')}, score {last.get('score', 0):.1f}"
    return str(last.get("event"))


class StatusBoard:
    """Each run's status, redrawn in place on a terminal, printed as a line per change otherwise."""

    def __init__(self, runs: dict[str, Path]):
        self.runs = runs
        self.last: dict[str, str] = {}
        self.live = sys.stdout.isatty()
        self._drawn = 0

    def update(self) -> None:
        status = {name: run_status(root) for name, root in self.runs.items()}
        if self.live:
            if self._drawn:
                sys.stdout.write(f"\x1b[{self._drawn}F")
            width = max(map(len, status))
            for name, line in status.items():
                sys.stdout.write(f"\x1b[2K  {name:<{width}}  {line}\n")
            sys.stdout.flush()
            self._drawn = len(status)
        else:
            for name, line in status.items():
                if self.last.get(name) != line:
                    print(f"  {name}: {line}", flush=True)
        self.last = status


def _names(values: tuple[str, ...], option: str) -> None:
    if any(not v.strip() for v in values):
        raise ClarifyError(f"{option}: empty name in {','.join(values)!r}")
    twice = sorted({v for v in values if values.count(v) > 1})
    if twice:
        raise ClarifyError(f"{option}: {', '.join(twice)} given more than once")


def check_demo(out: Path, tasks: tuple[str, ...], methods: tuple[str, ...], seeds: int, profile: str, workers: int,
               skip_rate: float) -> list[Job]:
    """The demo's runs, after every check they would make later, made before any dataset is generated (one
    ClarifyError line)."""
    from clarify.methods import get_method
    from clarify.runs import check_writable
    from clarify.tasks import get_task

    for option, value in (("--seeds", seeds), ("--workers", workers)):
        if value < 1:
            raise ClarifyError(f"{option} must be >= 1, got {value}")
    _names(tasks, "--tasks")
    _names(methods, "--methods")
    for task in tasks:
        spec = get_task(task)
        if spec.suite != "metaworld":
            raise ClarifyError(
                f"--tasks {spec.name}: the demo generates scripted data, which covers Metaworld tasks only; for "
                f"{spec.name}, make SAC data with `clarify data generate {spec.name} --source sac --out FILE` and "
                "run `clarify train`")
    for method in methods:
        get_method(method)
    if not (math.isfinite(skip_rate) and skip_rate >= 0):
        raise ClarifyError(f"--skip-rate must be a finite number >= 0, got {skip_rate}")
    jobs = demo_jobs(tasks, methods, seeds, profile, skip_rate)  # builds the configs the runs will use
    check_writable(out)
    return jobs


def run_demo(
    out: Path,
    tasks: tuple[str, ...] = DEMO_TASKS,
    methods: tuple[str, ...] = DEMO_METHODS,
    seeds: int = 1,
    profile: str = "fast",
    workers: int = 2,
    skip_rate: float = DEMO_SKIP_RATE,
) -> list[dict]:
    jobs = check_demo(out, tasks, methods, seeds, profile, workers, skip_rate)
    start = time.time()
    out.mkdir(parents=True, exist_ok=True)
    for job in {job.dataset: job for job in jobs}.values():
        path = out / job.dataset
        if path.is_file():
            print(f"using cached dataset {path}")
        else:
            print(f"generating {job.data.episodes} {job.data.task} episodes (scripted expert + behaviour noise) ...")
    print(
        f"training {len(jobs)} runs ({', '.join(tasks)} x {', '.join(methods)}; {seeds} seed(s); "
        f"profile {profile}) on {workers} worker processes ..."
    )
    board = StatusBoard({job.path: out / job.path for job in jobs})
    failed: dict[str, str] = {}
    with stopped_on_exit(LocalExecutor(workers)) as executor:
        for event in run_jobs(jobs, out, executor):
            if isinstance(event, Waiting | DatasetReady):
                board.update()
            elif isinstance(event, Outcome) and event.error is not None:
                failed[event.job.path] = event.error
    board.update()
    if failed:
        where, error = next(iter(failed.items()))
        raise ClarifyError(f"{len(failed)} of {len(jobs)} demo runs failed, e.g. {out / where}: {error} (its "
                           "error.json holds the traceback)")
    summaries = [RunDir(out / job.path).read_summary() for job in jobs]
    order = {(t, m): i for i, (t, m) in enumerate((t, m) for t in tasks for m in methods)}
    summaries.sort(key=lambda x: (order[(x["task"], x["method"])], x["seed"]))
    print()
    print(format_table(summaries))
    for task in tasks:
        figure = plot_comparison(
            [s for s in summaries if s["task"] == task],
            out / f"demo-{task}.png",
            title=f"{task}, skip rate {skip_rate}",
        )
        print(f"comparison figure: {figure}")
    print(f"\nrun directories: {out}/<task>/<method>-seed<k>/ (figures/ inside each)")
    print(f"total wall time: {time.time() - start:.0f} s")
    return summaries
