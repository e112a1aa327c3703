"""What one table cell says: the mean ± std over its seeds, the 95 % t-interval of the mean, which seeds are
missing, failed or unfinished, and the marks that compare a column's rows (best, second best, and ↓ for a
row the seeds resolve below the best by Welch's t-test).

A table cell pools the records of one (task, method variant, skip rate, budget) over seeds: one run per
seed, its value the mean ± std (population, over seeds) of each finished run's summary value. Missing,
failed and unfinished cells are shown as such, never as zero.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from clarify.report.records import RunRecord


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
    swept: bool = False
    """Every seed of the cell is a sweep's cell: the sweep's count is what was asked."""
    matmuls: tuple[str, ...] = ()
    """Distinct matmul precisions its finished seeds resolved (``RunRecord.matmul``; > 1: mixed)."""

    def asked(self, table_seeds: int) -> int:
        """Seeds asked for this cell: its sweep's own count (a grid may ask 5 seeds of one method and 3 of
        another, as issue 18's Table 1 does), else the most any cell of the table has (loose run
        directories say nothing of what was asked)."""
        return self.seeds if self.swept else max(table_seeds, self.seeds)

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

    def text(self, digits: int, table_seeds: int, suffix: str = "", interval: bool = False) -> str:
        if not self.values:
            if self.no_value:
                return f"n/a ({self.no_value} finished without a value)"
            if self.failed:
                return f"failed ({self.failed}/{self.asked(table_seeds)})"
            if self.unfinished:
                return f"unfinished ({self.unfinished}/{self.asked(table_seeds)})"
            return "missing"
        body = f"{self.mean:.{digits}f}{suffix}"
        if len(self.values) > 1:
            body += f" ± {self.std:.{digits}f}{suffix}"
            bounds = self.interval() if interval else None
            if bounds is not None:
                body += f" [{bounds[0]:.{digits}f}, {bounds[1]:.{digits}f}]"
        return body

    def note(self, table_seeds: int) -> str:
        notes = []
        if len(self.values) < self.asked(table_seeds) and self.values:
            notes.append(f"{len(self.values)}/{self.asked(table_seeds)} seeds")
        if self.values and self.failed:
            notes.append(f"{self.failed} failed")
        if self.datasets > 1:
            notes.append(f"{self.datasets} datasets")
        if len(self.matmuls) > 1:
            notes.append(f"{len(self.matmuls)} precisions")
        return f" ({'; '.join(notes)})" if notes else ""


def cell_stats(records: list[RunRecord], key: str) -> CellStats:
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
        left_out=left_out, swept=bool(chosen) and all(r.swept for r in chosen),
        matmuls=tuple(sorted({m for r in chosen if r.status == "finished" and (m := r.matmul) is not None})),
    )


def left_out_notes(cells: Iterable[CellStats]) -> list[str]:
    """One line per run a table cell does not show because another run of the cell has its seed."""
    notes = []
    for stats in cells:
        for dropped, kept in stats.left_out:
            data = "" if dropped.dataset_sha256 == kept.dataset_sha256 else " (a different dataset)"
            notes.append(f"- left out: `{dropped.path}` ({dropped.status}, seed {dropped.seed}{data}): "
                         f"the cell shows `{kept.path}` ({kept.status}) for that seed")
    return notes


def mark_best(texts: dict[Any, str], means: dict[Any, float]) -> dict[Any, str]:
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


def welch(a: list[float], b: list[float]) -> tuple[float, float, float]:
    """Welch's t-test of mean(a) - mean(b) (both >= 2 values): (p-value, 95 % interval low, high). Two sets
    without any spread: p 0 for different means (any gap is resolved), 1 for equal ones."""
    from scipy.stats import ttest_ind

    if np.std(a) == 0 and np.std(b) == 0:
        gap = float(np.mean(a) - np.mean(b))
        return (0.0 if gap else 1.0), gap, gap
    with warnings.catch_warnings():
        # One set without spread (two seeds with the same clarity) is exact, not a loss of precision;
        # Welch's t then rests on the other set's variance alone, which scipy computes correctly.
        warnings.filterwarnings("ignore", "Precision loss occurred in moment calculation", RuntimeWarning)
        test = ttest_ind(a, b, equal_var=False)
    low, high = test.confidence_interval(0.95)
    return float(test.pvalue), float(low), float(high)


def resolved_from_best(values: dict[Any, list[float]]) -> set[Any]:
    """The rows whose mean differs from the best row's by Welch's t-test at ``RESOLVED_P`` (both >= 2 seeds)."""
    means = {k: float(np.mean(v)) for k, v in values.items() if v}
    if len(means) < 2:
        return set()
    best = max(means, key=lambda k: means[k])
    out = set()
    for row, mine in values.items():
        if row == best or len(mine) < 2 or len(values[best]) < 2:
            continue
        if welch(values[best], mine)[0] < RESOLVED_P:
            out.add(row)
    return out

