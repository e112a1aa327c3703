"""Finding runs and reading them back: one ``RunRecord`` per run directory, from its own files.

Every run directory found under a folder (by its config.json / summary.json, or a sweep cell's error.json)
becomes a RunRecord; the cells a sweep asked for that have no directory yet are records too, "missing"
(``grid``). Of a run, ``clarify report`` reads ``config.json`` (axes and settings), ``summary.json`` (what
it reports) and, for the figures, ``metrics.jsonl``; the human table also reads a human run's label
database (``tables.human_table``).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from clarify.errors import ClarifyError
from clarify.paper_results import TABLE1_METHODS
from clarify.report.grid import cell_config, data_folder, error_file, load_grid, read_error
from clarify.runs import RunDir, read_json

AXIS_KEYS = ("task", "method", "seed", "feedback", "teacher.skip_rate", "dataset", "dataset_sha256", "device",
             "profile")
"""config.json keys that are table axes or bookkeeping, not a method's settings."""


@dataclass
class RunRecord:
    """One run directory (or a sweep cell without one): where it stands and what it reports."""

    path: Path
    status: str
    """finished | failed | unfinished | missing"""
    task: str
    method: str
    seed: int
    skip_rate: float
    budget: int
    profile: str | None
    settings: dict[str, Any]
    """The resolved config, flattened to dotted keys, minus ``AXIS_KEYS``."""
    summary: dict | None = None
    error: str | None = None
    dataset_sha256: str | None = None
    variant: str = ""
    """Label of the settings that set this run apart from the method's other runs ("" = the profile's defaults)."""
    swept: bool = False
    """A sweep's cell list names this run: its sweep asked for this seed."""

    @property
    def matmul(self) -> str | None:
        """The hidden-layer matmul dtypes the run resolved (``summary.json["precision"]``), e.g. "float32" or
        "bfloat16 / bfloat16" (policy / encoder); None for a run that recorded none (OPPO, an older summary)."""
        precision = (self.summary or {}).get("precision")
        if not isinstance(precision, dict):
            return None
        parts = [str(precision[k]) for k in ("policy_matmul", "encoder_matmul") if precision.get(k)]
        return " / ".join(parts) or None

    def value(self, key: str) -> float | None:
        """policy: last-5-evaluation mean; clarity: % of labels answered; answered: clear labels;
        pair_accuracy: % of held-out pairs the final reward model orders as the true return does."""
        if self.summary is None:
            return None
        if key == "policy":
            return number(self.summary.get("policy", {}).get("last5_mean"))
        labels = self.summary.get("labels", {})
        if key == "answered":
            return number(labels.get("clear"))
        if key == "pair_accuracy":
            share = number((self.summary.get("reward") or {}).get("pair_accuracy"))
        else:
            share = number(labels.get("clarity_ratio"))
        return None if share is None else 100.0 * share


def number(x: Any) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) else None


def _flatten(payload: dict, prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in payload.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{dotted}."))
        else:
            flat[dotted] = value
    return flat


def _run_budget(task: str, feedback: int | None) -> int:
    """N_total of a run (``tasks.feedback_budget``: 0 or None is the paper's); a task this version does not know
    keeps its stored number."""
    from clarify.tasks import feedback_budget

    with contextlib.suppress(ClarifyError):
        return feedback_budget(task, feedback or 0)
    return feedback or 0


def paper_budget(task: str) -> int:
    """The task's budget in the paper's Table 8 (0 for a task this version does not know)."""
    return _run_budget(task, 0)


def _record_from_config(path: Path, config: dict, status: str, summary: dict | None = None,
                        error: str | None = None) -> RunRecord | None:
    if not isinstance(config.get("task"), str) or not isinstance(config.get("method"), str):
        return None
    flat = _flatten(config)
    summary = summary if isinstance(summary, dict) else None
    skip = flat.get("teacher.skip_rate", summary.get("skip_rate") if summary else None)
    return RunRecord(
        path=path, status=status, task=config["task"], method=config["method"], seed=int(config.get("seed", 0)),
        skip_rate=float(skip) if skip is not None else float("nan"),
        budget=int(_run_budget(config["task"], config.get("feedback"))), profile=config.get("profile"),
        settings={k: v for k, v in flat.items() if k not in AXIS_KEYS}, summary=summary, error=error,
        dataset_sha256=config.get("dataset_sha256"),
    )


def _read_run_dir(path: Path) -> RunRecord | None:
    """A record for a run directory, or None when ``path`` is not one of ours."""
    run = RunDir(path)
    if run.config.is_file() and not run.summary.is_file() and not error_file(path).is_file():
        raw = read_json(run.config)
        if isinstance(raw, dict) and "task" not in raw and "method" not in raw:
            return None  # another program's config.json
    # A file of ours that does not hold what we wrote is one error line, never a run shown as unfinished.
    summary = run.read_summary() if run.summary.is_file() else None
    config = run.read_config() if run.config.is_file() else None
    error = read_error(path) if summary is None else None
    status = "finished" if summary is not None else "failed" if error is not None else "unfinished"
    message = error["error"] if error is not None else None
    if config is None and error is not None and isinstance(error.get("cell"), dict):
        config = cell_config(error["cell"])
    if config is None and summary is not None:  # a summary alone: its axes, no settings
        config = {k: summary.get(k) for k in ("task", "method", "seed")}
        config["teacher"] = {"skip_rate": summary.get("skip_rate")}
    if config is None:
        return None
    return _record_from_config(path, config, status, summary, message)


def collect_runs(root: str | Path, skip: tuple[Path, ...] = ()) -> tuple[list[RunRecord], dict | None]:
    """Every run under ``root`` (each sweep's cells first, in its order; a sweep may lie in a subfolder, as
    ``results/`` holds several) and the payload of the sweep at ``root``, if any. A cell a sweep asked for
    that has no run directory yet is a "missing" record."""
    root = Path(root)
    if not root.is_dir():
        raise ClarifyError(f"{root}: not a directory")
    records: list[RunRecord] = []
    seen: set[Path] = set()
    skipped = {p.resolve() for p in skip}
    markers = {"config.json", "summary.json", error_file(root).name}
    found: list[RunRecord] = []  # run directories found by walking, after every sweep's cells
    top: dict | None = None
    for folder, subdirs, files in os.walk(root):
        here = Path(folder).resolve()
        if "sweep.json" in files and not markers & set(files):
            skipped.add(data_folder(here).resolve())
            sweep = load_grid(here)
            top = sweep if here == root.resolve() else top
            records += _sweep_cells(here, sweep, seen)
        subdirs[:] = sorted(d for d in subdirs if not d.startswith(".") and (here / d).resolve() not in skipped)
        if markers & set(files):
            subdirs[:] = []  # a run directory: its checkpoints/ and figures/ hold no runs
            if here not in seen and (record := _read_run_dir(here)) is not None:
                found.append(record)
                seen.add(here)
    records += found
    if not records:
        raise ClarifyError(f"{root}: no run directories found (no config.json or summary.json below it)")
    _label_variants(records)
    return records, top


def _sweep_cells(root: Path, sweep: dict | None, seen: set[Path]) -> list[RunRecord]:
    """The records of a sweep's cells, in its order (their run directories, or "missing" ones)."""
    records = []
    for cell in (sweep or {}).get("cells", []):
        path = (root / cell["path"]).resolve()
        record = _read_run_dir(path) if path.is_dir() else None
        if record is None:
            config = cell_config(cell)
            record = _record_from_config(path, config, "missing") if config else None
        if record is not None and path not in seen:
            record.swept = True
            records.append(record)
            seen.add(path)
    return records


def _label_variants(records: list[RunRecord]) -> None:
    """Label each run by the settings that set it apart from the method's other runs."""
    from clarify.configs import PROFILES, as_dict, resolve

    defaults: dict[str | None, dict] = {}
    for profile in {r.profile for r in records}:
        name = profile if profile in PROFILES else "paper"
        flat = _flatten(as_dict(resolve(name)))
        defaults[profile] = {k: v for k, v in flat.items() if k not in AXIS_KEYS}
    for method in {r.method for r in records}:
        runs = [r for r in records if r.method == method]
        variants = {json.dumps(r.settings, sort_keys=True, default=str): r for r in runs}
        if len(variants) == 1:
            continue
        # A key some configs lack was added to the code later: those runs had its default, so only
        # keys every config holds can tell runs apart.
        keys = sorted(set.intersection(*(set(r.settings) for r in variants.values())))
        differing = [k for k in keys
                     if len({json.dumps(r.settings.get(k), default=str) for r in variants.values()}) > 1]
        show_profile = len({r.profile for r in runs}) > 1
        short = {k: k.rsplit(".", 1)[-1] for k in differing}
        if len(set(short.values())) < len(short):
            short = {k: k for k in differing}
        for record in runs:
            base = defaults[record.profile]
            parts = [f"profile {record.profile}"] if show_profile else []
            changed = [k for k in differing if record.settings.get(k) != base.get(k)]
            if not show_profile or len(changed) <= 3:
                parts += [f"{short[k]}={_format_setting(record.settings.get(k))}" for k in changed]
            else:
                parts.append(f"{len(changed)} settings changed")
            record.variant = ", ".join(parts)


def _format_setting(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return str(value).lower()
    return f"{value:g}" if isinstance(value, float) else str(value)


def asks_queries(method: str, records: list[RunRecord]) -> bool:
    """The torch-free method metadata (``configs.method_info``); for a method name it does not know
    (runs of a method since removed), from the summaries: finished runs without a label ask none."""
    from clarify.configs import METHOD_INFO

    if method in METHOD_INFO:
        return METHOD_INFO[method].asks_queries
    totals = [(r.summary.get("labels") or {}).get("total") for r in records
              if r.method == method and r.summary is not None]
    return not totals or any(totals)


def task_order(task: str) -> tuple[int, str]:
    from clarify.tasks import task_names

    names = task_names()
    return (names.index(task) if task in names else len(names), task)


def method_order(method: str) -> tuple[int, str]:
    return (TABLE1_METHODS.index(method) if method in TABLE1_METHODS else len(TABLE1_METHODS), method)


def row_label(method: str, variant: str) -> str:
    return f"{method} ({variant})" if variant else method


def table_budget(records: list[RunRecord], task: str) -> int | None:
    """The budget Table 1 shows for a task: the paper's when runs have it, else the most common one."""
    budgets = [r.budget for r in records if r.task == task]
    if not budgets:
        return None
    paper = paper_budget(task)
    if paper in budgets:
        return paper
    return max(set(budgets), key=lambda b: (budgets.count(b), b))

