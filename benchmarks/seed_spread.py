"""Where a table's seed spread comes from, and the smallest difference its seeds can resolve (issue 18.3).

    python benchmarks/seed_spread.py results/table-cpu
    python benchmarks/seed_spread.py results/regime-hammer --seeds 5,10

For every (task, method, variant) with two or more finished seeds, from each run's ``summary.json``:

* ``between-seed std``: the population std of the seeds' scores (the last-5-evaluation mean, what
  Table 1 shows);
* ``evaluation se``: the mean over seeds of one run's own standard error of that score, the std of
  its last five evaluations over sqrt(5). It is the part of the spread more evaluation episodes or
  evaluations would remove; the rest comes from the seed itself (its labels, reward model and
  policy training), which only more seeds average out;
* ``resolvable at N``: the gap between two methods with this row's spread that Welch's t-test at
  p < 0.05 resolves half of the time with N seeds each (two-sided, power 0.5: the gap equals the
  95 % interval's half-width, t_{0.975, 2N-2} x std x sqrt(2 / N), with the sample std at N seeds).
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np
from scipy.stats import t as student_t

from clarify.report import collect_runs
from clarify.report.records import row_label


def resolvable_gap(std: float, seeds: int) -> float:
    """The 95 % half-width of a difference of two means of ``seeds`` values each with population std ``std``."""
    sample_std = std * np.sqrt(seeds / (seeds - 1))
    return float(student_t.ppf(0.975, 2 * seeds - 2) * sample_std * np.sqrt(2 / seeds))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", help="a sweep or any folder of run directories (as clarify report reads)")
    parser.add_argument("--seeds", default="3,5,10", help="seed counts for the resolvable-gap columns")
    args = parser.parse_args()
    counts = [int(n) for n in args.seeds.split(",")]
    records, _ = collect_runs(args.results)
    rows: dict[tuple[str, str], list[tuple[float, float]]] = defaultdict(list)
    for record in records:
        if record.status != "finished" or record.summary is None:
            continue
        curve = [score for _, score in record.summary["policy"]["curve"]][-5:]
        score = record.value("policy")
        if score is not None and len(curve) > 1:
            rows[(record.task, row_label(record.method, record.variant))].append(
                (score, float(np.std(curve) / np.sqrt(len(curve)))))
    header = ["task", "method", "seeds", "mean", "between-seed std", "evaluation se",
              *(f"resolvable at {n}" for n in counts)]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for (task, label), values in sorted(rows.items()):
        if len(values) < 2:
            continue
        scores = np.array([s for s, _ in values])
        spread = float(scores.std())
        cells = [task, label, str(len(values)), f"{scores.mean():.1f}", f"{spread:.1f}",
                 f"{np.mean([e for _, e in values]):.1f}", *(f"{resolvable_gap(spread, n):.1f}" for n in counts)]
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
