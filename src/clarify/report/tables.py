"""The report's tables, each as Markdown and CSV: the paper's Tables 1, 2 and 3, the cost table, the
real-human table and the runs' states (the ablation Tables 4 and 6 are in ``ablations``)."""

from __future__ import annotations

import io
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from clarify.report.paper import Reference, beside, table1_reference, table2_notes, table2_reference, table3_reference
from clarify.report.records import (
    RunRecord,
    asks_queries,
    method_order,
    number,
    paper_budget,
    row_label,
    table_budget,
    task_order,
)
from clarify.report.stats import RESOLVED_P, CellStats, cell_stats, left_out_notes, mark_best, resolved_from_best, welch

GRID_FIELDS = ["table", "block", "row", "column", "mean", "std", "seeds_finished", "seeds_asked", "failed",
               "unfinished", "status", "paper_mean", "paper_std"]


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
    csv_fields: list[str] | None = None
    """The CSV's columns (default: a grid table's, ``GRID_FIELDS``)."""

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
        fields = self.csv_fields or GRID_FIELDS
        writer = csv.DictWriter(buffer, fieldnames=fields, lineterminator="\n")
        writer.writeheader()
        for row in self.csv_rows:
            writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in fields})
        return buffer.getvalue()


def _digits(records: list[RunRecord], key: str) -> int:
    return 2 if key == "policy" else 1


def _grid_table(
    name: str, title: str, records: list[RunRecord], key: str, paper: bool,
    paper_value: Callable[[float | None, str, str], Reference | None],
    include_queryless: bool = True, methods: Iterable[str] | None = None, suffix: str = "",
) -> Table | None:
    """Rows (skip rate, method variant) x columns tasks, as the paper's Tables 1 and 3."""
    tasks = [t for _, t in sorted({task_order(r.task) for r in records})]
    chosen = [r for r in records if methods is None or r.method in methods]
    queryless = {m for m in {r.method for r in chosen} if not asks_queries(m, records)}
    asking = [r for r in chosen if r.method not in queryless]
    budgets = {t: table_budget(asking, t) for t in tasks}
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
        row_keys = sorted({(r.method, r.variant) for r in group}, key=lambda mv: (method_order(mv[0]), mv[1]))
        cells = {(mv, t): cell_stats([r for r in group if (r.method, r.variant) == mv and r.task == t], key)
                 for mv in row_keys for t in tasks}
        shown += cells.values()
        table_seeds = max((c.seeds for c in cells.values()), default=0)
        texts = {}
        for mv in row_keys:
            for t in tasks:
                stats = cells[(mv, t)]
                text = stats.text(digits, table_seeds, suffix, interval=True) + stats.note(table_seeds)
                texts[(mv, t)] = text
                reference = paper_value(skip, mv[0], t) if paper and not mv[1] else None
                csv_rows.append({"table": name, "block": "-" if skip is None else skip, "row": row_label(*mv),
                                 "column": t, "mean": stats.mean, "std": stats.std,
                                 "seeds_finished": len(stats.values), "seeds_asked": stats.asked(table_seeds),
                                 "failed": stats.failed, "unfinished": stats.unfinished, "status": stats.status,
                                 "paper_mean": reference[0] if reference else None,
                                 "paper_std": reference[1] if reference else None})
        for t in tasks:
            means = {mv: m for mv in row_keys if (m := cells[(mv, t)].mean) is not None}
            marked = mark_best({mv: texts[(mv, t)] for mv in means}, means) if skip is not None else {}
            resolved = resolved_from_best({mv: cells[(mv, t)].values for mv in means}) if skip is not None else set()
            for mv in means:
                texts[(mv, t)] = marked.get(mv, texts[(mv, t)]) + (" ↓" if mv in resolved else "")
        for mv in row_keys:
            row = ["-" if skip is None else f"{skip:g}", row_label(*mv)]
            for t in tasks:
                text = texts[(mv, t)]
                reference = paper_value(skip, mv[0], t) if paper and not mv[1] else None
                if reference is not None:
                    text += beside(reference, suffix)
                row.append(text)
            rows.append(row)
    notes = ["Mean ± std over seeds (population std) [95 % t-interval of the mean]; **best**, _second best_ per "
             f"column and skip rate; ↓: below the best by more than the seeds' noise (Welch's t, p < {RESOLVED_P:g})."]
    off = [f"{t} {b} (paper {paper_budget(t)})" for t, b in budgets.items() if b is not None and b != paper_budget(t)]
    if off:
        notes.append("Feedback budgets: " + ", ".join(off) + ".")
    if any(len(stats.matmuls) > 1 for stats in shown):
        notes.append("N precisions: the cell's seeds ran their hidden-layer matmuls in different dtypes (`auto` "
                     "is bf16 on a CPU with native bf16 dot products, fp32 elsewhere); the cost table's Matmul "
                     "column counts them.")
    elsewhere = sum(r.budget != budgets[r.task] for r in asking)
    if elsewhere:
        notes.append(f"Not in this table: {elsewhere} run(s) at other budgets (Table 2 compares budgets).")
    return Table(name, title, header, rows, csv_rows, notes, left_out_notes(shown))


def table1(records: list[RunRecord], paper: bool) -> Table | None:
    return _grid_table("table1", "Table 1: policy performance (success rate % on Metaworld, return on DMControl; "
                       "mean of the last 5 evaluations)", records, "policy", paper, table1_reference)


BASELINES = ("mr", "pt", "oprl", "lire", "oppo")
"""The methods CLARIFY is compared with in the paper's Table 1 (IQL on the true reward is the ceiling, not one)."""


def claims_table(records: list[RunRecord], paper: bool) -> Table | None:
    """The paper's policy claim, per task and skip rate: CLARIFY's Table 1 cell against MR's and against the
    best other baseline's, the difference with its 95 % Welch interval and p-value, and whether the seeds
    reproduce the paper's advantage (issue 18 item 5); ``paper`` adds the paper's own difference."""
    plain = [r for r in records if not r.variant and (r.method == "clarify" or r.method in BASELINES)]
    tasks = [t for _, t in sorted({task_order(r.task) for r in plain})]
    budgets = {t: table_budget(plain, t) for t in tasks}
    header = ["Skip rate", "Task", "Against", "CLARIFY", "Other", "CLARIFY − other [95 % Welch interval]",
              "Welch p", "Seeds say", *(["Paper's difference"] if paper else [])]
    rows, csv_rows = [], []
    for eps in sorted({r.skip_rate for r in plain}):
        for task in tasks:
            cell = {m: cell_stats([r for r in plain if r.method == m and r.task == task and r.skip_rate == eps
                                   and r.budget == budgets[task]], "policy") for m in ("clarify", *BASELINES)}
            ours = cell["clarify"]
            baselines = {m: mean for m in BASELINES if (mean := cell[m].mean) is not None}
            if ours.mean is None or not baselines:
                continue
            best = max(baselines, key=lambda m: baselines[m])
            against = []
            if "mr" in baselines:
                against.append(("mr", "MR" if best != "mr" else "MR, the best baseline"))
            if best != "mr":
                against.append((best, f"best baseline ({best})"))
            for method, label in against:
                other = cell[method]
                assert other.mean is not None
                diff = ours.mean - other.mean
                interval, p_value, verdict = "", None, "too few seeds"
                if len(ours.values) >= 2 and len(other.values) >= 2:
                    p_value, low, high = welch(ours.values, other.values)
                    interval = f" [{low:+.2f}, {high:+.2f}]"
                    verdict = ("not resolved" if p_value >= RESOLVED_P
                               else "CLARIFY better" if diff > 0 else "CLARIFY worse")
                reference = None
                if paper:
                    mine, theirs = table1_reference(eps, "clarify", task), table1_reference(eps, method, task)
                    reference = mine[0] - theirs[0] if mine and theirs else None
                row = [f"{eps:g}", task, label, f"{ours.mean:.2f} ({len(ours.values)})",
                       f"{other.mean:.2f} ({len(other.values)})", f"{diff:+.2f}{interval}",
                       "-" if p_value is None else f"{p_value:.3f}", verdict]
                if paper:
                    row.append("-" if reference is None else f"{reference:+.2f}")
                rows.append(row)
                csv_rows.append({"skip_rate": eps, "task": task, "against": method, "clarify_mean": ours.mean,
                                 "clarify_seeds": len(ours.values), "other_mean": other.mean,
                                 "other_seeds": len(other.values), "difference": diff, "welch_p": p_value,
                                 "verdict": verdict, "paper_difference": reference})
    if not rows:
        return None
    notes = ["CLARIFY and Other: mean of the last 5 evaluations over the finished seeds (their number in brackets), "
             "at each task's Table 1 budget. Seeds say: the difference is resolved by Welch's t-test at "
             f"p < {RESOLVED_P:g} (CLARIFY better / worse) or not; the paper claims CLARIFY better everywhere.",
             *(["Paper's difference: the paper's Table 1 CLARIFY cell minus its cell of the same method."]
               if paper else [])]
    fields = ["skip_rate", "task", "against", "clarify_mean", "clarify_seeds", "other_mean", "other_seeds",
              "difference", "welch_p", "verdict", "paper_difference"]
    return Table("claims", "CLARIFY's policy advantage: reproduced by the seeds?", header, rows, csv_rows, notes,
                 csv_fields=fields)


def table3(records: list[RunRecord], paper: bool) -> Table | None:
    return _grid_table("table3", "Table 3: clarity ratio (% of labelled queries the teacher could answer)",
                       records, "clarity", paper, table3_reference, include_queryless=False, suffix="%")


def _no_reference(skip: float | None, method: str, task: str) -> Reference | None:
    return None  # the paper reports neither figure


def answered_table(records: list[RunRecord], paper: bool) -> Table | None:
    """The clear answers each method's reward model learnt from (issue 18.4: beside clarity and success)."""
    return _grid_table("answered", "Answered labels (clear answers the reward model learnt from)", records,
                       "answered", paper, _no_reference, include_queryless=False)


def reward_table(records: list[RunRecord], paper: bool) -> Table | None:
    """How well the final reward model orders held-out segment pairs (the run's ``summary.json["reward"]``)."""
    finished = {r.method for r in records if r.status == "finished"}
    scored = {r.method for r in records if r.value("pair_accuracy") is not None}
    asking = [r for r in records if r.method in scored or r.method not in finished]  # OPPO learns no reward
    return _grid_table("reward", "Reward model: held-out pair accuracy (% of pairs ordered as the true return)",
                       asking, "pair_accuracy", paper, _no_reference, include_queryless=False, suffix="%")


def table2(records: list[RunRecord], paper: bool) -> Table | None:
    """Rows budget x columns (task, method): only for (task, method, skip rate) with two or more budgets."""
    asking = [r for r in records if asks_queries(r.method, records) and not r.variant]
    columns = sorted({(r.skip_rate, r.task, r.method) for r in asking},
                     key=lambda c: (c[0], task_order(c[1]), method_order(c[2])))
    columns = [c for c in columns if len({r.budget for r in asking if (r.skip_rate, r.task, r.method) == c}) > 1]
    if not columns:
        return None
    budgets = sorted({r.budget for r in asking if (r.skip_rate, r.task, r.method) in columns})
    header = ["Queries", "", *[f"{t} {m} (eps {s:g})" for s, t, m in columns]]
    rows, csv_rows = [], []
    cells = {(b, c): cell_stats([r for r in asking if (r.skip_rate, r.task, r.method) == c and r.budget == b], "policy")
             for b in budgets for c in columns}
    table_seeds = max(c.seeds for c in cells.values())
    referenced: set[str] = set()  # methods whose paper numbers the table prints
    for budget in budgets:
        row = [str(budget), ""]
        for column in columns:
            stats = cells[(budget, column)]
            text = stats.text(2, table_seeds) + stats.note(table_seeds)
            reference = table2_reference(*column, budget) if paper else None
            if reference:
                text += beside(reference)
                referenced.add(column[2])
            row.append(text)
            csv_rows.append({"table": "table2", "block": column[0], "row": budget, "column": f"{column[1]} {column[2]}",
                             "mean": stats.mean, "std": stats.std, "seeds_finished": len(stats.values),
                             "seeds_asked": stats.asked(table_seeds), "failed": stats.failed,
                             "unfinished": stats.unfinished, "status": stats.status,
                             "paper_mean": reference[0] if reference else None,
                             "paper_std": reference[1] if reference else None})
        rows.append(row)
    notes = ["Mean ± std over seeds of the last-5-evaluation mean."]
    notes += table2_notes(referenced)
    return Table("table2", "Table 2: policy performance by number of queries", header, rows, csv_rows, notes,
                 left_out_notes(cells.values()))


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
    return number(node)


def _seconds_text(seconds: float) -> str:
    return f"{seconds:.2f}" if seconds < 10 else f"{seconds:.1f}" if seconds < 100 else f"{seconds:.0f}"


def _matmul_text(finished: list[RunRecord]) -> str:
    """The matmul precisions of a cost row's finished seeds: one name, or each with its count when they differ."""
    counts = Counter(matmul for record in finished if (matmul := record.matmul) is not None)
    if len(counts) <= 1:
        return next(iter(counts), "-")
    return ", ".join(f"{name} ×{n}" for name, n in sorted(counts.items()))


def cost_table(records: list[RunRecord], paper: bool = False) -> Table | None:
    """Where each cell's time went: mean seconds per section over its finished seeds (``summary.json["cost"]``)."""
    groups: dict[tuple, list[RunRecord]] = {}
    for record in records:
        asks = asks_queries(record.method, records)
        key = (task_order(record.task), method_order(record.method), record.variant,
               record.skip_rate if asks else None, record.budget if asks else None)
        groups.setdefault(key, []).append(record)
    if not groups:
        return None
    header = ["Task", "Method", "Skip rate", "Labels", "Seeds", "Matmul", *(name for name, _ in COST_COLUMNS)]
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
        label = row_label(method, variant)
        row = [task, label, "-" if skip is None else f"{skip:g}", "-" if budget is None else str(budget), seeds,
               _matmul_text(finished)]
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
             "rounds together. A resumed run counts its last process only. Matmul: the hidden-layer matmul dtype "
             "each seed resolved (policy / encoder; `-`: none recorded). docs/performance.md says what each "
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

