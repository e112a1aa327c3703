"""Running an experiment (a list of :class:`~clarify.sweep.grid.Job` s) on an executor: first each dataset the
jobs name, once; then each job, in the order given, as soon as its dataset exists and a slot is free.

:func:`run_jobs` is a plain loop over futures that yields what happens as it happens (a job started, a
dataset ready, a job's outcome, and a :class:`Waiting` tick about once a second); its caller keeps the books.
Every job ends in exactly one :class:`Outcome`.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import time
import traceback
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from clarify.errors import ClarifyError, one_line
from clarify.sweep.datasets import ensure_dataset
from clarify.sweep.executor import Executor
from clarify.sweep.grid import Job
from clarify.sweep.sweepfile import ERROR_FILE, record_failure


@dataclass(frozen=True)
class Started:
    job: Job


@dataclass(frozen=True)
class DatasetReady:
    dataset: str
    """The file, relative to the root."""
    generated: bool
    """False: it existed (or another process made it while this one waited)."""
    seconds: float


@dataclass(frozen=True)
class Outcome:
    job: Job
    seconds: float = 0.0
    error: str | None = None
    """None: finished."""
    recorded: bool = False
    """The error is in the job's ``error.json`` already (written where the job ran, with its traceback)."""
    score: float | None = None
    """The run's last-5 mean."""


@dataclass(frozen=True)
class Waiting:
    running: int
    pending: int
    """Jobs not yet ended and not running (their dataset is being made, or no slot is free)."""


Event = Started | DatasetReady | Outcome | Waiting


def execute_job(job: Job, root: str) -> dict:
    """Run (or resume) one job in its directory; never raises: a failure is written to ``error.json`` and
    returned. A module-level function of picklable arguments (a spawned worker, a Ray task)."""
    run_root = Path(root) / job.path
    start = time.time()
    try:
        with contextlib.suppress(FileNotFoundError):
            (run_root / ERROR_FILE).unlink()
        from clarify.pipeline import Run

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            run = Run(job.config, Path(root) / job.dataset, run_root, progress=False, profile=job.profile)
            summary = run.execute()
        return {"status": "finished", "seconds": time.time() - start, "last5_mean": summary["policy"]["last5_mean"]}
    except Exception as error:  # noqa: BLE001 - a job's failure must not stop the others
        message = one_line(str(error) if isinstance(error, ClarifyError) else f"{type(error).__name__}: {error}")
        record_failure(run_root, job.record, message, traceback.format_exc())
        return {"status": "failed", "seconds": time.time() - start, "error": message}


def run_jobs(jobs: list[Job], root: Path, executor: Executor, poll_s: float = 1.0) -> Iterator[Event]:
    """Make the datasets of ``jobs`` (under ``root``), run the jobs, and yield each event (see the module)."""
    users: dict[str, list[Job]] = {}
    for job in jobs:
        users.setdefault(job.dataset, []).append(job)
    queue = list(jobs)  # not yet submitted, in the order given
    ready: set[str] = set()  # datasets that exist
    in_flight: dict[cf.Future, Job | str] = {}  # a job, or the dataset being made
    unfinished = len(jobs)

    def submit(work: Job | str) -> cf.Future:
        if isinstance(work, str):
            return executor.submit(ensure_dataset, dataclasses.asdict(users[work][0].data), str(root / work))
        return executor.submit(execute_job, work, str(root), gpu=work.config.device == "cuda")

    for dataset in users:
        in_flight[submit(dataset)] = dataset
    while in_flight:
        running = min(sum(isinstance(w, Job) for w in in_flight.values()), executor.workers)
        yield Waiting(running, unfinished - running)
        done, _ = cf.wait(in_flight, timeout=poll_s, return_when=cf.FIRST_COMPLETED)
        for future in [f for f in in_flight if f in done]:  # in the order submitted
            work = in_flight.pop(future)
            try:
                result, error = future.result(), None
            except Exception as exc:  # noqa: BLE001 - a crashed worker fails its own work only
                result, error = None, exc
                if executor.recover(exc):  # the dead pool took the others down with it: resubmit them
                    lost = list(in_flight.values())
                    in_flight.clear()
                    for other in lost:
                        in_flight[submit(other)] = other
            if isinstance(work, str):
                if error is None:
                    ready.add(work)
                    yield DatasetReady(work, bool(result.get("generated")), result["seconds"])
                    continue
                for job in users[work]:
                    queue.remove(job)
                    unfinished -= 1
                    yield Outcome(job, error=f"dataset {work}: {one_line(str(error))}")
                continue
            unfinished -= 1
            if error is not None:
                yield Outcome(work, error=f"worker died: {one_line(f'{type(error).__name__}: {error}')}")
            else:
                yield Outcome(work, result["seconds"], result.get("error"), recorded=True,
                              score=result.get("last5_mean"))
        free = len(queue) if executor.slots is None else executor.slots - sum(
            isinstance(w, Job) for w in in_flight.values())
        for job in [j for j in queue if j.dataset in ready][:max(0, free)]:
            queue.remove(job)
            in_flight[submit(job)] = job
            yield Started(job)
    yield Waiting(0, 0)
