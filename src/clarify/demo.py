"""``clarify demo``: a small dial-turn dataset, then mr / oprl / clarify at skip rate 0.5 (``fast``)."""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np

DEMO_TASK = "dial-turn"
DEMO_EPISODES = 300
DEMO_METHODS = ("mr", "oprl", "clarify")
DEMO_SKIP_RATE = 0.5


def _run_one(method: str, seed: int, dataset: str, out: str, profile: str) -> dict:
    import torch

    from clarify.pipeline import Run
    from clarify.configs import resolve

    torch.set_num_threads(1)  # two runs share the two cores
    config = resolve(profile, {"task": DEMO_TASK, "method": method, "seed": seed,
                               "teacher": {"skip_rate": DEMO_SKIP_RATE}})
    return Run(config, dataset, out, progress=False, profile=profile).execute()


def ensure_dataset(out: Path, episodes: int = DEMO_EPISODES, seed: int = 0) -> Path:
    from clarify.data.io import save_dataset
    from clarify.data.scripted import generate_scripted

    path = out / "data" / f"{DEMO_TASK}-scripted-{episodes}ep-seed{seed}.h5"
    if path.is_file():
        print(f"using cached dataset {path}")
        return path
    print(f"generating {episodes} {DEMO_TASK} episodes (scripted expert + behaviour noise) ...")
    save_dataset(generate_scripted(DEMO_TASK, episodes=episodes, seed=seed), path)
    return path


def run_demo(out: Path, seeds: int = 1, profile: str = "fast", workers: int = 2) -> list[dict]:
    start = time.time()
    out.mkdir(parents=True, exist_ok=True)
    dataset = ensure_dataset(out)
    jobs = [(m, s) for s in range(seeds) for m in DEMO_METHODS]
    print(f"training {len(jobs)} runs ({', '.join(DEMO_METHODS)}; {seeds} seed(s); profile {profile}) "
          f"on {workers} worker processes ...")
    summaries: list[dict] = []
    with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        futures = {
            pool.submit(_run_one, m, s, str(dataset), str(out / f"{m}-seed{s}"), profile): (m, s) for m, s in jobs
        }
        for future in cf.as_completed(futures):
            m, s = futures[future]
            summary = future.result()
            summaries.append(summary)
            print(f"  finished {m} seed {s} in {summary['wall_time_s']:.0f} s")
    summaries.sort(key=lambda x: (DEMO_METHODS.index(x["method"]), x["seed"]))
    print()
    print(format_table(summaries))
    figure = plot_comparison(summaries, out / "demo.png")
    print(f"\nrun directories: {out}/<method>-seed<k>/ (figures/ inside each)")
    print(f"comparison figure: {figure}")
    print(f"total wall time: {time.time() - start:.0f} s")
    return summaries


def _mean_std(values: list, digits: int = 3) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    mean = f"{np.mean(values):.{digits}f}"
    return mean if len(values) == 1 else f"{mean}±{np.std(values):.{digits}f}"


def format_table(summaries: list[dict]) -> str:
    header = f"{'method':<9}{'seeds':>6}{'clarity ratio':>17}{'pair accuracy':>17}{'return Spearman':>19}{'success %':>15}{'wall s':>9}"
    rows = [header, "-" * len(header)]
    for method in dict.fromkeys(s["method"] for s in summaries):
        group = [s for s in summaries if s["method"] == method]
        success = [s["policy"]["last5_mean"] for s in group]
        rows.append(
            f"{method:<9}{len(group):>6}"
            f"{_mean_std([s['labels']['clarity_ratio'] for s in group]):>17}"
            f"{_mean_std([s['reward']['pair_accuracy'] for s in group]):>17}"
            f"{_mean_std([s['reward']['return_spearman'] for s in group]):>19}"
            f"{_mean_std(success, 1):>15}"
            f"{np.mean([s['wall_time_s'] for s in group]):>9.0f}"
        )
    return "\n".join(rows)


def plot_comparison(summaries: list[dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(dict.fromkeys(s["method"] for s in summaries))
    panels = [
        ("clarity ratio", lambda s: s["labels"]["clarity_ratio"]),
        ("held-out pair accuracy", lambda s: s["reward"]["pair_accuracy"]),
        ("success rate (%)", lambda s: s["policy"]["last5_mean"]),
    ]
    fig, axes = plt.subplots(1, len(panels), figsize=(11, 3.2))
    for ax, (title, get) in zip(axes, panels):
        values = [[get(s) for s in summaries if s["method"] == m and get(s) is not None] for m in methods]
        ax.bar(methods, [np.mean(v) if v else 0 for v in values],
               yerr=[np.std(v) if len(v) > 1 else 0 for v in values], capsize=4, color=["C0", "C1", "C2", "C3"][: len(methods)])
        ax.set_title(title)
    fig.suptitle(f"{DEMO_TASK}, skip rate {DEMO_SKIP_RATE}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
