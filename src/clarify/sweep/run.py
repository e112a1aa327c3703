"""``clarify sweep``: every check before anything is written (:func:`check_sweep_dir`, all that ``--dry-run``
does), then, under the sweep root's lock, ``sweep.json``, the cells that finished before (asked of
``pipeline.Run``), and the rest run by :func:`clarify.sweep.schedule.run_jobs` with ``cells.jsonl``,
``error.json`` and the progress lines kept on the way."""

from __future__ import annotations

import contextlib
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from clarify.errors import ClarifyError
from clarify.runs import RUN_FILES, RunLock, check_writable, owner_file
from clarify.sweep.executor import make_executor, stopped_on_exit
from clarify.sweep.grid import DATA_DIR, Cell, Grid
from clarify.sweep.progress import Progress, duration
from clarify.sweep.schedule import DatasetReady, Event, Outcome, Started, Waiting, run_jobs
from clarify.sweep.sweepfile import (
    ERROR_FILE,
    SWEEP_FILE,
    check_or_write_sweep_file,
    compare_with_stored,
    extend_grid,
    grid_payload,
    load_sweep,
    log_cell,
    record_failure,
)


@dataclass
class SweepResult:
    root: Path
    finished: list[str]
    failed: dict[str, str]
    skipped: list[str]
    wall_time_s: float


def check_sweep_dir(root: Path, grid: Grid, extend: bool = False, *, backend: str = "local",
                    workers: int | None = None, cpus_per_cell: float = 1.0, gpus_per_cell: float = 1.0) -> Grid:
    """The grid a sweep in ``root`` would run (the union with the stored one for ``extend``), or the
    ClarifyError it would stop with: every check :func:`run_sweep` makes before it writes, so
    ``--dry-run`` (which calls this alone) passes exactly when the sweep would start. Nothing is left
    behind (the folder's writability is probed with a file that is removed, in folders that are removed)."""
    if backend not in ("local", "ray"):
        raise ClarifyError(f"--backend must be local or ray, got {backend!r}")
    if workers is not None and workers < 1:
        raise ClarifyError(f"--workers must be >= 1, got {workers}")
    if cpus_per_cell <= 0:
        raise ClarifyError(f"--cpus-per-cell must be > 0, got {cpus_per_cell}")
    if gpus_per_cell <= 0 or (gpus_per_cell > 1 and not float(gpus_per_cell).is_integer()):  # Ray's rule
        raise ClarifyError(f"--gpus-per-cell must be a fraction in (0, 1] or a whole number, got {gpus_per_cell}")
    if root.exists() and not root.is_dir():
        raise ClarifyError(f"{root}: exists and is not a directory")
    if found := owner_file(root, RUN_FILES):
        raise ClarifyError(f"--out {root} holds a run ({found}), not a sweep; choose another folder")
    if (root / SWEEP_FILE).exists():
        if extend:
            grid = extend_grid(root, grid)
        compare_with_stored(root, load_sweep(root), grid_payload(grid), extend)
    if backend == "local":
        _check_devices(grid)
    _probe_writable(root)
    return grid


def _check_devices(grid: Grid) -> None:
    """Local cells run on this machine: a cuda cell needs CUDA here (every such cell would fail alike)."""
    first = {(c.profile, dict(c.overrides).get("device")): c for c in reversed(grid.cells)}  # what sets the device
    cuda = next((c for c in first.values() if c.config().device == "cuda"), None)
    if cuda is None:
        return
    import torch

    if not torch.cuda.is_available():
        raise ClarifyError(f"cell {cuda.path}: device 'cuda' requested but CUDA is not available here (the local "
                           "backend runs every cell on this machine)")


def _probe_writable(root: Path) -> None:
    """:func:`clarify.runs.check_writable` on ``root``, then remove the folders it created."""
    missing = []
    level = root
    while not level.exists() and level.parent != level:
        missing.append(level)
        level = level.parent
    check_writable(root)
    for folder in missing:  # deepest first
        with contextlib.suppress(OSError):
            folder.rmdir()


def prior_state(root: Path, cell: Cell) -> tuple[bool, str | None]:
    """What a sweep finds of ``cell`` before running it: (finished, None) or (False, why it fails at once: a
    directory holding another run, a spoilt file). ``run_sweep`` and ``--dry-run`` decide alike."""
    try:
        return finished_before(root, cell), None
    except ClarifyError as problem:
        return False, str(problem)


def finished_before(root: Path, cell: Cell) -> bool:
    """Whether the cell's run directory holds its finished run (``pipeline.Run`` answers, as it would when the
    cell ran); a directory holding another run or a spoilt file is its ClarifyError."""
    from clarify.pipeline import Run

    return Run.finished_summary(cell.config(), root / cell.path, cell.profile) is not None


def run_sweep(
    grid: Grid,
    out: str | Path,
    backend: str = "local",
    workers: int | None = None,
    ray_address: str | None = None,
    ray_temp_dir: str | None = None,
    cpus_per_cell: float = 1.0,
    gpus_per_cell: float = 1.0,
    progress: bool | None = None,
    stream=None,
    command: list[str] | None = None,
    extend: bool = False,
) -> SweepResult:
    """Run every cell of ``grid`` under ``out`` (resuming what an earlier call left unfinished).

    ``extend``: add ``grid``'s cells to the sweep already in ``out`` and run the union's unfinished cells."""
    stream = stream or sys.stdout
    root = Path(out).resolve()
    # Refuse bad options, another grid or a folder we cannot write before taking any lock or writing anything.
    check_sweep_dir(root, grid, extend, backend=backend, workers=workers, cpus_per_cell=cpus_per_cell,
                    gpus_per_cell=gpus_per_cell)
    start = time.time()
    finished: list[str] = []
    with RunLock(root, directory=True):
        stored = load_sweep(root)
        if extend:  # again, under the lock: the stored grid is the one to extend
            grid = extend_grid(root, grid)
        resumed = check_or_write_sweep_file(root, grid, command or sys.argv, extend)
        added = len(grid.cells) - len(stored["cells"]) if stored is not None else 0
        (root / DATA_DIR).mkdir(exist_ok=True)
        for note in grid.notes:
            print(f"note: {note}", file=stream)

        skipped, todo, failed = [], [], {}
        for cell in grid.cells:
            done, problem = prior_state(root, cell)
            if problem is not None:
                failed[cell.path] = problem
                record_failure(root / cell.path, cell.to_dict(), problem)
                log_cell(root, cell=cell.path, status="failed", error=problem)
                continue
            if done:
                skipped.append(cell.path)
                # Also when the sweep died between a summary and its "finished" line: the log stays complete.
                log_cell(root, cell=cell.path, status="skipped", reason="finished before")
            else:
                todo.append(cell)
        retry = sum((root / c.path / ERROR_FILE).is_file() for c in todo)
        with stopped_on_exit(make_executor(backend, workers, ray_address, ray_temp_dir, cpus_per_cell,
                                           gpus_per_cell)) as executor:
            state = f" [extended by {added} cell(s)]" if added else " [resumed]" if resumed else ""
            print(f"sweep {root}: {len(grid.cells)} cells ({len(skipped)} finished before, {len(todo)} to run"
                  f"{f', {retry} of them failed before' if retry else ''}) on {executor.where}, "
                  f"{executor.threads} torch thread(s) each{state}", file=stream, flush=True)
            board = Progress(len(grid.cells), len(skipped), executor.workers, progress, stream)
            board.failed = len(failed)
            try:
                for event in run_jobs([cell.job() for cell in todo], root, executor):
                    _keep_books(root, event, board, finished, failed)
            finally:
                board.close()
    result = SweepResult(root, finished, failed, skipped, time.time() - start)
    print(f"sweep finished in {duration(result.wall_time_s)}: {len(finished)} run, {len(skipped)} already finished, "
          f"{len(failed)} failed", file=stream, flush=True)
    for path, error in failed.items():
        print(f"  failed {path}: {error}", file=stream)
    return result


def _keep_books(root: Path, event: Event, board: Progress, finished: list[str], failed: dict[str, str]) -> None:
    """One event of the schedule into ``cells.jsonl``, ``error.json``, the progress board and the result."""
    if isinstance(event, Waiting):
        board.update(event.running, event.pending)
    elif isinstance(event, Started):
        log_cell(root, cell=event.job.path, status="submitted")
    elif isinstance(event, DatasetReady):
        if event.generated:
            board.note(f"dataset {Path(event.dataset).name} generated in {duration(event.seconds)}")
    elif isinstance(event, Outcome) and event.error is not None:
        path = event.job.path
        failed[path] = event.error
        board.failed += 1
        if not event.recorded:
            record_failure(root / path, event.job.record, event.error)
        log_cell(root, cell=path, status="failed", error=event.error)
        board.note(f"failed  {path}: {event.error}")
    elif isinstance(event, Outcome):
        path = event.job.path
        finished.append(path)
        board.done += 1
        board.durations.append(event.seconds)
        log_cell(root, cell=path, status="finished", wall_s=round(event.seconds, 1))
        board.note(f"done    {path} in {duration(event.seconds)}"
                   + (f" (last-5 mean {event.score:.1f})" if event.score is not None else ""))
