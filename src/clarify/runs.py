"""Run-directory layout (DESIGN.md contract): config.json, metrics.jsonl, labels.npz, summary.json,
checkpoints/, figures/."""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any


def _jsonable(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if hasattr(value, "item") and callable(value.item):  # numpy / torch scalars
        return _jsonable(value.item())
    return value


def write_json(path: Path, payload: dict) -> None:
    """Atomic JSON write (temp file + rename): a reader never sees half a file."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(_jsonable(payload), indent=2) + "\n")
    os.replace(tmp, path)


class RunDir:
    """One run's directory."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    config = property(lambda self: self.root / "config.json")
    metrics = property(lambda self: self.root / "metrics.jsonl")
    labels = property(lambda self: self.root / "labels.npz")
    summary = property(lambda self: self.root / "summary.json")
    checkpoints = property(lambda self: self.root / "checkpoints")
    figures = property(lambda self: self.root / "figures")
    tensorboard = property(lambda self: self.root / "tensorboard")

    def create(self) -> None:
        for path in (self.root, self.checkpoints, self.figures):
            path.mkdir(parents=True, exist_ok=True)

    def is_finished(self) -> bool:
        return self.summary.is_file()

    def log(self, event: str, **fields: Any) -> dict:
        """Append one JSON object to metrics.jsonl."""
        record = {"event": event, "time": round(time.time(), 3), **fields}
        with self.metrics.open("a") as f:
            f.write(json.dumps(_jsonable(record)) + "\n")
        return record

    def read_metrics(self) -> list[dict]:
        if not self.metrics.is_file():
            return []
        return [json.loads(line) for line in self.metrics.read_text().splitlines() if line.strip()]

    def read_summary(self) -> dict:
        return json.loads(self.summary.read_text())

    def read_config(self) -> dict:
        return json.loads(self.config.read_text())
