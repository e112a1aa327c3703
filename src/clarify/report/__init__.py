"""Tables and figures from run directories (evaluation side: may read true returns).

``records`` finds runs and reads them back (``grid`` the sweep's own files), ``stats`` makes a table
cell of a run's seeds, ``tables`` and ``ablations`` lay out the paper's tables (``paper``: its numbers
beside ours with ``--paper``), ``build`` writes them all for ``clarify report``; ``figures`` and
``run_figures`` draw, ``text`` prints for the terminal.
"""

from clarify.report.ablations import table4, table6
from clarify.report.build import Report, write_report
from clarify.report.figures import plot_comparison, plot_sweep
from clarify.report.records import AXIS_KEYS, RunRecord, collect_runs
from clarify.report.run_figures import plot_embedding, plot_embedding_diagnostics, plot_run
from clarify.report.stats import RESOLVED_P, CellStats, resolved_from_best
from clarify.report.tables import COST_COLUMNS, Table, cost_table, human_table, status_table, table1, table2, table3
from clarify.report.text import format_summary, format_table

__all__ = [
    "AXIS_KEYS", "COST_COLUMNS", "RESOLVED_P", "CellStats", "Report", "RunRecord", "Table", "collect_runs",
    "cost_table", "format_summary", "format_table", "human_table", "plot_comparison", "plot_embedding",
    "plot_embedding_diagnostics", "plot_run", "plot_sweep", "resolved_from_best", "status_table", "table1",
    "table2", "table3", "table4", "table6", "write_report",
]
