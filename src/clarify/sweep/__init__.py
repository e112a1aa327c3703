"""Many runs: a grid of tasks x methods x seeds x skip rates (x budgets, profiles, any setting), on
local worker processes or on Ray.

``clarify sweep`` turns its options (or a ``--preset``) into a :class:`Grid`, expands it into
:class:`Cell` s — one run directory each under the sweep root — and builds every cell's config before
anything is written, so a bad grid fails in one line and leaves nothing behind. Then:

- ``sweep.json`` records the grid and its cells (a later call on the same root must ask for the same
  cells: it resumes; another grid is refused; ``--extend`` adds cells);
- each dataset a cell needs is generated once, under ``data/``, by whichever worker gets there
  first (a file lock keeps the others waiting), and shared by every cell that names it;
- a cell whose run finished is skipped (``pipeline.Run`` says so); an interrupted one is resumed by the
  pipeline from its last checkpoint; a failed one gets ``error.json`` (its error and traceback) and does not
  stop the others (a later call retries it);
- ``cells.jsonl`` logs when each cell is submitted, finishes, fails or is skipped as finished before (the
  sweep's history; a report does not need it: the run directories hold the results).

Layout::

    SWEEP_DIR/sweep.json  cells.jsonl  data/<task>-<source>-q<quality>-seed<s>[-<n>ep].h5
    SWEEP_DIR/<task>/<method>/eps<e>[_fb<N>][_<setting>=<value>...]/seed<s>/   (a run directory)

The modules, one job each: :mod:`~clarify.sweep.options` (the command's options as a grid),
:mod:`~clarify.sweep.grid` (blocks, cells, jobs, paths), :mod:`~clarify.sweep.checks` (before any file),
:mod:`~clarify.sweep.presets` (the paper's grids, the demo's runs), :mod:`~clarify.sweep.sweepfile`
(``sweep.json``, ``cells.jsonl``, ``error.json``), :mod:`~clarify.sweep.datasets` (each dataset once, under a
lock), :mod:`~clarify.sweep.executor` (local processes or Ray behind one interface),
:mod:`~clarify.sweep.schedule` (the loop over futures), :mod:`~clarify.sweep.progress` (the progress lines)
and :mod:`~clarify.sweep.run` (``clarify sweep`` itself).
"""

from clarify.sweep.checks import MAX_CELLS, MAX_SEEDS, check_cell, check_composition, check_size, check_source
from clarify.sweep.datasets import ensure_dataset
from clarify.sweep.executor import Executor, LocalExecutor, RayExecutor, make_executor, stopped_on_exit
from clarify.sweep.grid import DATA_DIR, Block, Cell, DataSpec, Grid, Job, cell_settings, expand
from clarify.sweep.options import OWN_OPTIONS, build_grid, parse_list, parse_set
from clarify.sweep.presets import PAPER_SEEDS, PRESETS, demo_jobs, preset_blocks
from clarify.sweep.progress import Progress, duration
from clarify.sweep.run import SweepResult, check_sweep_dir, run_sweep
from clarify.sweep.schedule import DatasetReady, Outcome, Started, Waiting, execute_job, run_jobs
from clarify.sweep.sweepfile import (
    CELLS_LOG,
    ERROR_FILE,
    ERROR_SCHEMA,
    SWEEP_FILE,
    SWEEP_SCHEMA,
    check_or_write_sweep_file,
    extend_grid,
    grid_payload,
    load_sweep,
    read_error_file,
    record_failure,
)

"""Under its old name for ``report.py``, which is being made to read only a run's files (issue 19)."""

__all__ = [
    "CELLS_LOG", "DATA_DIR", "ERROR_FILE", "ERROR_SCHEMA", "MAX_CELLS", "MAX_SEEDS", "OWN_OPTIONS", "PAPER_SEEDS",
    "PRESETS", "SWEEP_FILE", "SWEEP_SCHEMA", "Block", "Cell", "DataSpec", "DatasetReady",
    "Executor", "Grid", "Job", "LocalExecutor", "Outcome", "Progress", "RayExecutor", "Started", "SweepResult",
    "Waiting", "build_grid", "cell_settings", "check_cell", "check_composition", "check_or_write_sweep_file",
    "check_size", "check_source", "check_sweep_dir", "demo_jobs", "duration", "ensure_dataset", "execute_job",
    "expand", "extend_grid", "grid_payload", "load_sweep", "make_executor", "parse_list", "parse_set",
    "preset_blocks", "read_error_file", "record_failure", "run_jobs", "run_sweep", "stopped_on_exit",
]
