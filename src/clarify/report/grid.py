"""The sweep's files that ``clarify report`` reads besides each run's own.

A run directory tells everything about its run (``records``); what it cannot tell is which runs a sweep
asked for that have not started, or why a cell failed before its run wrote ``config.json``. Those come
from the sweep's ``sweep.json`` (the cells, in the grid's order) and a failed cell's ``error.json``, read
here through the sweep's public readers, so that a file of the wrong shape is the same one line for
``clarify report`` and ``clarify sweep``. A cell without ``config.json`` resolves to the config the
sweep would give it, from the fields ``sweep.json`` documents for each cell.
"""

from __future__ import annotations

from pathlib import Path

from clarify.errors import ClarifyError


def load_grid(root: Path) -> dict | None:
    """The validated ``sweep.json`` in ``root`` (None when ``root`` is not a sweep)."""
    from clarify.sweep import load_sweep

    return load_sweep(root)


def data_folder(root: Path) -> Path:
    """Where a sweep keeps its dataset files (no runs in there)."""
    from clarify.sweep import DATA_DIR

    return root / DATA_DIR


def error_file(run_root: Path) -> Path:
    """Where the sweep writes why a cell failed."""
    from clarify.sweep import ERROR_FILE

    return run_root / ERROR_FILE


def read_error(run_root: Path) -> dict | None:
    """A failed cell's validated ``error.json`` (None when there is none)."""
    from clarify.sweep import read_error_file

    path = error_file(run_root)
    return read_error_file(path) if path.is_file() else None


def cell_config(cell: dict) -> dict | None:
    """The config a sweep cell resolves to (for a cell that has not written config.json): its profile, then its
    axes and its ``overrides`` (dotted settings); None for a cell this version cannot resolve."""
    from clarify.configs import as_dict, resolve
    from clarify.sweep import cell_settings

    try:
        config = as_dict(resolve(cell["profile"], cell_settings(cell)))
    except (ClarifyError, KeyError, TypeError):
        return None
    config["profile"] = cell["profile"]
    return config
