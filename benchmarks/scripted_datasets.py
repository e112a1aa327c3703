"""Measure scripted Metaworld datasets: success, returns, no_cop share of a skip teacher at eps 0.5.

python benchmarks/scripted_datasets.py --episodes 300 [TASK[:QUALITY] ...]   (default: the 7 tasks at paper quality)
"""

import argparse
import time

import numpy as np

from clarify.configs import TeacherConfig
from clarify.data import SegmentIndex
from clarify.data.scripted import generate_scripted
from clarify.feedback import Label, ScriptedTeacher, sample_queries
from clarify.tasks import TASKS


def measure(task: str, quality: float | None, episodes: int, seed: int) -> str:
    start = time.perf_counter()
    dataset = generate_scripted(task, quality=quality, episodes=episodes, seed=seed, progress=False)
    seconds = time.perf_counter() - start
    index = SegmentIndex.of(dataset, 50)
    rng = np.random.default_rng(seed)
    teacher = ScriptedTeacher(dataset, index, TeacherConfig(skip_rate=0.5), rng)
    no_cop = (teacher.label(sample_queries(index, rng, 2_000)) == Label.NO_COP).mean()
    returns = dataset.episode_returns()
    return (
        f"| {task} | {dataset.quality:g} | {dataset.n_episodes} | {100 * dataset.episode_success().mean():.1f} "
        f"| {returns.mean():.0f} / {returns.min():.0f} / {returns.max():.0f} | {100 * no_cop:.1f} | {seconds:.0f} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("items", nargs="*", help="TASK or TASK:QUALITY")
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    items = args.items or [name for name, spec in TASKS.items() if spec.suite == "metaworld"]
    print("| task | quality | episodes | success % | return mean / min / max | no_cop % (eps 0.5) | time (s) |")
    print("|---|---|---|---|---|---|---|")
    for item in items:
        task, _, quality = item.partition(":")
        print(measure(task, float(quality) if quality else None, args.episodes, args.seed), flush=True)


if __name__ == "__main__":
    main()
