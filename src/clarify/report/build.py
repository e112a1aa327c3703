"""``clarify report DIR``: every table and figure for the runs under a folder, written as Markdown, CSV and PNG."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from clarify.errors import ClarifyError
from clarify.report.ablations import table4, table6
from clarify.report.figures import plot_sweep
from clarify.report.probes import probe_table
from clarify.report.records import collect_runs
from clarify.report.tables import (
    Table,
    answered_table,
    claims_table,
    cost_table,
    human_table,
    reward_table,
    status_table,
    table1,
    table2,
    table3,
)
from clarify.runs import atomic_write, os_error, owner_file


@dataclass
class Report:
    tables: list[Table]
    files: list[Path]

    @property
    def markdown(self) -> str:
        return "\n".join(t.markdown() for t in self.tables)

    @property
    def warnings(self) -> list[str]:
        """Every table's left-out runs, each once."""
        return list(dict.fromkeys(w.removeprefix("- ") for t in self.tables for w in t.warnings))


def write_report(root: str | Path, out: str | Path | None = None, paper: bool = False) -> Report:
    """The paper's tables (Markdown and CSV) and figures for every run under ``root``, into ``out``
    (default ``root/report``)."""
    root = Path(root)
    out = Path(out) if out is not None else root / "report"
    check_report_folder(root, out)
    records, _ = collect_runs(root, skip=(out,))
    builds = (table1, claims_table, table2, table3, answered_table, reward_table, table4, table6, cost_table)
    tables = [t for build in builds if (t := build(records, paper)) is not None]
    if (human := human_table(records)) is not None:
        tables.append(human)
    if (probes := probe_table(root, skip=(out,))) is not None:
        tables.append(probes)
    tables.append(status_table(records))
    try:
        (out / "figures").mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise os_error(out, error) from None
    files: list[Path] = []
    for table in tables:
        if table.csv_rows:
            files.append(_write_text(out / f"{table.name}.md", table.markdown()))
            files.append(_write_text(out / f"{table.name}.csv", table.csv()))
    report = Report(tables, files)
    files.append(_write_text(out / "report.md", report.markdown))
    files += plot_sweep(records, out / "figures")
    return report


def check_report_folder(root: Path, out: Path) -> None:
    """The ClarifyError for a report folder that would mix the report into a run, a sweep or a probe, or
    hide the runs it reads (the report skips its own folder)."""
    if out.resolve() == root.resolve() or out.resolve() in root.resolve().parents:
        raise ClarifyError(f"--out {out} holds {root}, whose runs the report reads; write it into another folder")
    if found := owner_file(out):
        raise ClarifyError(f"--out {out} holds {found} (a run's, sweep's or probe's folder); write the report into "
                           "another folder")


def _write_text(path: Path, text: str) -> Path:
    return atomic_write(path, lambda tmp: tmp.write_text(text))

