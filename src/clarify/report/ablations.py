"""The paper's ablation tables: CLARIFY's query selection (Table 4) and its losses L_amb and L_quad (Table 6),
each from CLARIFY's runs at skip rate 0.5 that differ from the profile only in the ablated settings."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from clarify.report.paper import Reference, beside, table4_reference, table6_reference
from clarify.report.records import RunRecord, table_budget, task_order
from clarify.report.stats import cell_stats, left_out_notes, mark_best
from clarify.report.tables import Table


def _ablation_table(name: str, title: str, records: list[RunRecord], paper: bool, axis: Callable[[RunRecord], Any],
                    keep: Callable[[RunRecord], bool], label: Callable[[Any], str],
                    reference: Callable[[Any, str], Reference | None]) -> Table | None:
    """CLARIFY's runs at skip rate 0.5 with ``keep``, one row per value of ``axis`` (needs two or more)."""
    runs = [r for r in records if r.method == "clarify" and r.skip_rate == 0.5 and keep(r)]
    runs = [r for r in runs if r.budget == table_budget(runs, r.task)]
    values = sorted({axis(r) for r in runs}, key=str, reverse=True)
    if len(values) < 2:
        return None
    tasks = [t for _, t in sorted({task_order(r.task) for r in runs})]
    cells = {(v, t): cell_stats([r for r in runs if axis(r) == v and r.task == t], "policy")
             for v in values for t in tasks}
    table_seeds = max(c.seeds for c in cells.values())
    texts = {k: c.text(2, table_seeds) + c.note(table_seeds) for k, c in cells.items()}
    for t in tasks:
        means = {v: m for v in values if (m := cells[(v, t)].mean) is not None}
        for v, text in mark_best({v: texts[(v, t)] for v in means}, means).items():
            texts[(v, t)] = text
    rows, csv_rows = [], []
    for v in values:
        row = [label(v), ""]
        for t in tasks:
            ref = reference(v, t) if paper else None
            row.append(texts[(v, t)] + (beside(ref) if ref else ""))
            stats = cells[(v, t)]
            csv_rows.append({"table": name, "block": 0.5, "row": label(v), "column": t, "mean": stats.mean,
                             "std": stats.std, "seeds_finished": len(stats.values),
                             "seeds_asked": stats.asked(table_seeds),
                             "failed": stats.failed, "unfinished": stats.unfinished, "status": stats.status,
                             "paper_mean": ref[0] if ref else None, "paper_std": ref[1] if ref else None})
        rows.append(row)
    return Table(name, title, ["Variant", "", *tasks], rows, csv_rows,
                 ["CLARIFY at skip rate 0.5; mean ± std over seeds of the last-5-evaluation mean."],
                 left_out_notes(cells.values()))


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
    return _ablation_table(
        "table4", "Table 4: query selection (rejection sampling vs. the rho_clr-density selector)", records, paper,
        axis=_selector, keep=lambda r: _losses(r) == (True, True) and _others_default(r, ("selection.selector",)),
        label=lambda v: "CLARIFY (rejection sampling)" if v == "rejection" else f"{v}-based",
        reference=table4_reference)


def table6(records: list[RunRecord], paper: bool) -> Table | None:
    def label(v):
        return f"L_amb {'on' if v[0] else 'off'}, L_quad {'on' if v[1] else 'off'}"

    return _ablation_table(
        "table6", "Table 6: CLARIFY with and without L_amb and L_quad", records, paper, axis=_losses,
        keep=lambda r: _selector(r) == "rejection"
        and _others_default(r, ("encoder.use_amb_loss", "encoder.use_quad_loss")),
        label=label, reference=table6_reference)

