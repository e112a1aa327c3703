"""``clarify demo``: small scripted datasets, then several methods at skip rate 0.5 (``fast`` profile).

Runs go two at a time on the two cores (one torch thread each). While they train, a status line
per run (method, phase, round or policy step) is read from each run's ``metrics.jsonl``: live on a
terminal, as plain lines when the output is not one.
"""

from __future__ import annotations

import concurrent.futures as cf
import math
import multiprocessing as mp
import sys
import time
from pathlib import Path

from clarify.errors import ClarifyError
from clarify.report import format_table, plot_comparison
from clarify.runs import RunDir

DEMO_TASKS = ("dial-turn",)
DEMO_EPISODES = 300
DEMO_METHODS = ("mr", "oprl", "clarify")
DEMO_SKIP_RATE = 0.5


def _run_one(task: str, method: str, seed: int, dataset: str, out: str, profile: str, skip_rate: float) -> dict:
    import torch

    from clarify.configs import resolve
    from clarify.pipeline import Run

    torch.set_num_threads(1)  # two runs share the two cores
    config = resolve(profile, {"task": task, "method": method, "seed": seed, "teacher": {"skip_rate": skip_rate}})
    return Run(config, dataset, out, progress=False, profile=profile).execute()


def ensure_dataset(out: Path, task: str, episodes: int = DEMO_EPISODES, seed: int = 0) -> Path:
    from clarify.data.io import save_dataset
    from clarify.data.scripted import generate_scripted

    path = out / "data" / f"{task}-scripted-{episodes}ep-seed{seed}.h5"
    if path.is_file():
        print(f"using cached dataset {path}")
        return path
    print(f"generating {episodes} {task} episodes (scripted expert + behaviour noise) ...")
    save_dataset(generate_scripted(task, episodes=episodes, seed=seed), path)
    return path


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
               skip_rate: float) -> None:
    """Every check a demo's runs would make later, made before any dataset is generated (one ClarifyError line)."""
    from clarify.configs import resolve
    from clarify.methods import get_method
    from clarify.runs import check_writable
    from clarify.tasks import get_task

    if seeds < 1 or workers < 1:
        raise ClarifyError("--seeds and --workers must be >= 1")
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
    for task in tasks:  # the configs the runs will build
        for method in methods:
            for seed in range(seeds):
                resolve(profile, {"task": task, "method": method, "seed": seed, "teacher": {"skip_rate": skip_rate}})
    check_writable(out)


def run_demo(
    out: Path,
    tasks: tuple[str, ...] = DEMO_TASKS,
    methods: tuple[str, ...] = DEMO_METHODS,
    seeds: int = 1,
    profile: str = "fast",
    workers: int = 2,
    skip_rate: float = DEMO_SKIP_RATE,
) -> list[dict]:
    check_demo(out, tasks, methods, seeds, profile, workers, skip_rate)
    start = time.time()
    out.mkdir(parents=True, exist_ok=True)
    datasets = {task: ensure_dataset(out, task) for task in tasks}
    jobs = [(t, m, s) for t in tasks for s in range(seeds) for m in methods]
    roots = {f"{t}/{m}-seed{s}": out / t / f"{m}-seed{s}" for t, m, s in jobs}
    print(
        f"training {len(jobs)} runs ({', '.join(tasks)} x {', '.join(methods)}; {seeds} seed(s); "
        f"profile {profile}) on {workers} worker processes ..."
    )
    summaries: list[dict] = []
    board = StatusBoard(roots)
    with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        futures = {
            pool.submit(_run_one, t, m, s, str(datasets[t]), str(roots[f"{t}/{m}-seed{s}"]), profile, skip_rate): (
                t,
                m,
                s,
            )
            for t, m, s in jobs
        }
        pending = set(futures)
        while pending:
            done, pending = cf.wait(pending, timeout=2.0)
            for future in done:
                summaries.append(future.result())
            board.update()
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
