"""A sweep's own files beside its run directories: ``sweep.json`` (the grid and its cells; a later call on the
same root must ask for the same cells, or add cells with ``--extend``), ``cells.jsonl`` (a log for people)
and each failed cell's ``error.json``."""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import json
import os
from pathlib import Path
from typing import Any

from clarify.errors import ClarifyError
from clarify.runs import Schema, check_schema, jsonable, read_json, write_json
from clarify.sweep.checks import check_cell, check_size
from clarify.sweep.grid import Block, Grid, expand

SWEEP_FILE = "sweep.json"
CELLS_LOG = "cells.jsonl"
ERROR_FILE = "error.json"
SWEEP_FORMAT = 1

SWEEP_SCHEMA: Schema = {"format": "int", "preset?": "str|null", "blocks": "list", "cells": "list", "extended?": "list"}
BLOCK_SCHEMA: Schema = {"tasks": "list", "methods": "list", "seeds": "list", "skip_rates": "list", "feedback?": "list",
                        "profiles?": "list", "sets?": "object"}
CELL_SCHEMA: Schema = {"path": "str", "task": "str", "method": "str", "seed": "int", "skip_rate": "number",
                       "feedback": "int|null", "profile": "str", "overrides": "object", "data": "object",
                       "data.task": "str", "data.source": "str", "data.quality": "number", "data.seed": "int",
                       "data.episodes?": "int|null", "data.steps?": "int|null"}
ERROR_SCHEMA: Schema = {"error": "str", "cell?": "object"}
"""``error.json`` in a failed cell's directory."""


def now() -> str:
    return datetime.datetime.now().astimezone().isoformat(timespec="seconds")


# -- sweep.json ------------------------------------------------------------------------------------


def grid_payload(grid: Grid) -> dict[str, Any]:
    return {
        "format": SWEEP_FORMAT,
        "preset": grid.preset,
        "blocks": [dataclasses.asdict(b) for b in grid.blocks],
        "cells": [c.to_dict() for c in grid.cells],
    }


def load_sweep(root: Path) -> dict | None:
    """The validated ``sweep.json`` in ``root`` (None when there is none); a file that does not hold what a
    sweep writes is one ClarifyError line naming the file and the field."""
    path = Path(root) / SWEEP_FILE
    if not path.exists():
        return None
    payload = check_schema(str(path), read_json(path), SWEEP_SCHEMA)
    if payload["format"] != SWEEP_FORMAT:
        raise ClarifyError(f"{path}: field 'format' is {payload['format']}, this version reads {SWEEP_FORMAT}")
    for key, schema in (("blocks", BLOCK_SCHEMA), ("cells", CELL_SCHEMA)):
        for i, entry in enumerate(payload[key]):
            check_schema(f"{path}: {key}[{i}]", entry, schema, entry=True)
    return payload


def _cell_keys(payload: dict) -> dict[str, str]:
    return {c["path"]: json.dumps(jsonable(c), sort_keys=True) for c in payload.get("cells", [])}


def _differences(mine: dict[str, str], theirs: dict[str, str]) -> dict[str, list[str]]:
    """The cells ``mine`` adds to, drops from and changes in ``theirs`` (path -> settings)."""
    return {
        "adds": sorted(set(mine) - set(theirs)),
        "drops": sorted(set(theirs) - set(mine)),
        "changes": sorted(k for k in set(mine) & set(theirs) if mine[k] != theirs[k]),
    }


def _describe(differences: dict[str, list[str]]) -> str:
    return "; ".join(f"{label} {len(x)} cell(s), e.g. {x[0]}" for label, x in differences.items() if x)


def extend_grid(root: Path, grid: Grid) -> Grid:
    """The sweep stored in ``root`` with ``grid``'s cells added (``clarify sweep --extend``).

    The union is expanded from both grids' blocks, so each cell's directory is named by what varies
    over the union; an extension that would rename, change or drop a stored cell is refused (its
    run directory would be orphaned), e.g. a second profile when the stored cells' paths name none.
    """
    stored = load_sweep(root)
    if stored is None:
        return grid
    try:
        blocks = [Block(**b) for b in stored.get("blocks", [])]
    except TypeError as exc:
        raise ClarifyError(f"{root / SWEEP_FILE}: its blocks cannot be read ({exc})") from None
    union_blocks = blocks + grid.blocks
    check_size(union_blocks)
    cells = expand(union_blocks)
    for cell in cells:
        check_cell(cell)
    union = Grid(union_blocks, stored.get("preset") if grid.preset in (None, stored.get("preset")) else None,
                 cells, grid.notes)
    differences = _differences(_cell_keys(grid_payload(union)), _cell_keys(stored))
    touched = differences["drops"] + differences["changes"]
    if touched:
        raise ClarifyError(
            f"{root}: this grid would move {len(touched)} of the stored cells to other directories or change them "
            f"(e.g. {touched[0]}; a cell's path names what varies over the whole sweep); use another --out"
        )
    return union


def compare_with_stored(root: Path, stored: Any, payload: dict, extend: bool) -> bool:
    """True when ``payload`` adds cells to the stored sweep (allowed with ``extend`` only), False when it
    asks for the same cells; any other grid is a one-line ClarifyError."""
    if not isinstance(stored, dict) or "cells" not in stored:
        raise ClarifyError(f"{root / SWEEP_FILE}: not a sweep file")
    differences = _differences(_cell_keys(payload), _cell_keys(stored))
    if not any(differences.values()):
        return False
    if extend and not differences["drops"] and not differences["changes"]:
        return True
    raise ClarifyError(
        f"{root} holds another sweep (this grid {_describe(differences)}); "
        "use another --out, the same grid, or --extend to add cells"
    )


def check_or_write_sweep_file(root: Path, grid: Grid, command: list[str], extend: bool = False) -> bool:
    """Write ``sweep.json`` (returns False) or check that the stored one asks for the same cells
    (returns True); another grid is a one-line ClarifyError. With ``extend``, ``grid`` may add
    cells to the stored ones (it is then the union from ``extend_grid``) and the file is rewritten."""
    path = root / SWEEP_FILE
    payload = grid_payload(grid)
    stored = load_sweep(root)
    if stored is None:
        write_json(path, {**payload, "created": now(), "command": command})
        return False
    if compare_with_stored(root, stored, payload, extend):
        extensions = [*stored.get("extended", []), {"time": now(), "command": command}]
        write_json(path, {**payload, "created": stored.get("created"), "command": stored.get("command"),
                          "extended": extensions})
    return True


# -- cells.jsonl, error.json ----------------------------------------------------------------------


def log_cell(root: Path, **record: Any) -> None:
    """Append one line to ``cells.jsonl``, a log for people that no command reads back; a partial last line
    (a kill mid-write, a cut by hand) is ended first so that this record stays a line of its own."""
    line = json.dumps(jsonable({"time": now(), **record})) + "\n"
    with contextlib.suppress(OSError), open(root / CELLS_LOG, "a+b") as f:
        f.seek(0, os.SEEK_END)
        if f.tell():
            f.seek(-1, os.SEEK_END)
            if f.read(1) != b"\n":
                line = "\n" + line
        f.write(line.encode())
        f.flush()
        os.fsync(f.fileno())


def record_failure(run_root: Path, cell: dict | None, message: str, trace: str = "") -> None:
    """``error.json`` in the run's directory: what failed, when, the cell (a sweep's) and the traceback."""
    record: dict[str, Any] = {"error": message, "time": now()}
    if cell is not None:
        record["cell"] = cell
    with contextlib.suppress(Exception):
        run_root.mkdir(parents=True, exist_ok=True)
        write_json(run_root / ERROR_FILE, {**record, "traceback": trace})


def read_error_file(path: Path) -> dict:
    return check_schema(str(path), read_json(path), ERROR_SCHEMA)
