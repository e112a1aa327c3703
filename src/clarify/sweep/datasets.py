"""Making an experiment's datasets: each file once, by whichever worker gets there first, under a file lock
(``clarify.runs.RunLock``: a second maker waits for the holder, a killed holder's lock is free)."""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from clarify.configs import SCRIPTED_SOURCES
from clarify.errors import ClarifyError
from clarify.runs import RunLock
from clarify.sweep.grid import DataSpec


def sac_generator() -> Callable[..., Any] | None:
    """``clarify.data.sac.generate_sac``, or None where it is not available."""
    try:
        from clarify.data import sac  # type: ignore[attr-defined]
    except ImportError:
        return None
    return getattr(sac, "generate_sac", None)


def ensure_dataset(data: dict, path: str) -> dict:
    """Generate the dataset ``data`` (a :class:`DataSpec` as a dict) into ``path`` unless it
    exists; concurrent callers wait on its lock. Returns ``{"generated": bool, "seconds": float}``.

    A module-level function of plain arguments: picklable for a spawned worker and for Ray."""
    target = Path(path)
    start = time.time()
    if target.is_file():
        return {"generated": False, "seconds": 0.0}
    target.parent.mkdir(parents=True, exist_ok=True)
    lock = RunLock(target, directory=False).wait()
    try:
        if target.is_file():  # another worker made it while we waited
            return {"generated": False, "seconds": time.time() - start}
        _generate(DataSpec(**data), target)
    finally:
        lock.release()
    return {"generated": True, "seconds": time.time() - start}


def _generate(spec: DataSpec, target: Path) -> None:
    from clarify.data.io import save_dataset

    if spec.source in SCRIPTED_SOURCES:
        from clarify.data.scripted import generate_scripted

        dataset = generate_scripted(spec.task, quality=spec.quality, episodes=spec.episodes, seed=spec.seed,
                                    workers=1, progress=False, source=spec.source)
        save_dataset(dataset, target)
        return
    generate = sac_generator()
    if generate is None:
        raise ClarifyError("the SAC generator is not available")
    # Checkpoints beside the file: a killed sweep resumes the SAC training where it stopped.
    work = target.with_name(target.name + ".work")
    dataset = generate(spec.task, quality=spec.quality, steps=spec.steps, seed=spec.seed, progress=False,
                       work_dir=work)
    save_dataset(dataset, target)
    shutil.rmtree(work, ignore_errors=True)
