"""Many runs: a grid of tasks x methods x seeds x skip rates (x budgets, profiles, any setting), on
local worker processes or on Ray.

``clarify sweep`` turns its options (or a ``--preset``) into a :class:`Grid`, expands it into
:class:`Cell` s — one run directory each under the sweep root — and builds every cell's config before
anything is written, so a bad grid fails in one line and leaves nothing behind. Then:

- ``sweep.json`` records the grid and its cells (a later call on the same root must ask for the same
  cells: it resumes; another grid is refused);
- each dataset a cell needs is generated once, under ``data/``, by whichever worker gets there
  first (a file lock keeps the others waiting), and shared by every cell that names it;
- a cell whose ``summary.json`` exists is skipped; an interrupted one is resumed by the pipeline
  from its last checkpoint; a failed one gets ``error.json`` (its error and traceback) and does not
  stop the others (a later call retries it);
- ``cells.jsonl`` logs when each cell is submitted, finishes, fails or is skipped as finished before (the
  sweep's history; a report does not need it: the run directories hold the results).

Layout::

    SWEEP_DIR/sweep.json  cells.jsonl  data/<task>-<source>-q<quality>-seed<s>[-<n>ep].h5
    SWEEP_DIR/<task>/<method>/eps<e>[_fb<N>][_<setting>=<value>...]/seed<s>/   (a run directory)

A path names only what varies over the grid (plus the skip rate and the seed), so a sweep over one
ablation switch reads ``dial-turn/clarify/eps0.5_use_amb_loss=false/seed0``.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import datetime
import json
import math
import os
import re
import shutil
import signal
import sys
import time
import traceback
import typing
import warnings
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from clarify.configs import (
    DERIVED_SETTINGS,
    METHOD_SETTINGS,
    PROFILES,
    SCRIPTED_SOURCES,
    SEED_LIMIT,
    RunConfig,
    as_dict,
    resolve,
)
from clarify.errors import ClarifyError
from clarify.errors import one_line as _one_line
from clarify.runs import DEFAULT_IGNORE, RunDir, RunLock, Schema, check_schema, jsonable, read_json, write_json

SWEEP_FILE = "sweep.json"
CELLS_LOG = "cells.jsonl"
ERROR_FILE = "error.json"
DATA_DIR = "data"
SWEEP_FORMAT = 1

MAX_SEEDS = 1_000
"""Seeds one sweep may ask for (the paper runs 6)."""
MAX_CELLS = 10_000
"""Cells one sweep may hold (the paper's Table 1 grid is 702); a larger study is several sweeps."""

# Settings with an option of their own in ``clarify sweep``; --set may not name them.
OWN_OPTIONS = {"task": "--tasks", "method": "--methods", "seed": "--seeds", "feedback": "--feedback",
               "teacher.skip_rate": "--skip-rates"}


# --------------------------------------------------------------------------------------------------
# Parsing the options
# --------------------------------------------------------------------------------------------------


def parse_list(text: str, what: str, convert: Callable[[str], Any] = str, limit: int = MAX_CELLS,
               unit: str = "values") -> list:
    """``"a,b,c"`` as a list (``convert`` applied to each item); ``"0-5"`` is a range for integers.

    More than ``limit`` values is a one-line ClarifyError, raised before a range is expanded.
    """
    items = [item.strip() for item in str(text).split(",") if item.strip()]
    if not items:
        raise ClarifyError(f"{what}: empty list")
    parts: list[range | Any] = []
    for item in items:
        if convert is int and re.fullmatch(r"\d+-\d+", item):
            low, high = map(int, item.split("-"))
            if high < low:
                raise ClarifyError(f"{what}: empty range {item!r}")
            parts.append(range(low, high + 1))
            continue
        try:
            parts.append(convert(item))
        except ValueError:
            raise ClarifyError(f"{what}: {item!r} is not a valid {convert.__name__}") from None
    count = sum(len(p) if isinstance(p, range) else 1 for p in parts)
    if count > limit:
        raise ClarifyError(f"{what}: {count:,} {unit}, more than the limit of {limit:,} {unit} per sweep")
    values = [v for p in parts for v in (p if isinstance(p, range) else (p,))]
    duplicates = sorted(str(v) for v, n in collections.Counter(values).items() if n > 1)
    if duplicates:
        raise ClarifyError(f"{what}: {', '.join(duplicates)} given more than once")
    return values


def _field_type(dotted: str) -> Any:
    """The declared type of a dotted RunConfig setting (``iql.num_updates`` -> int)."""
    cls: Any = RunConfig
    *sections, name = dotted.split(".")
    for section in sections:
        hints = typing.get_type_hints(cls)
        if section not in hints or not dataclasses.is_dataclass(hints[section]):
            raise ClarifyError(f"--set {dotted}: {section!r} is not a section of the run config")
        cls = hints[section]
    hints = typing.get_type_hints(cls)
    if name not in hints or dataclasses.is_dataclass(hints[name]):
        known = ", ".join(sorted(k for k, v in hints.items() if not dataclasses.is_dataclass(v)))
        where = ".".join(sections) or "the run config"
        raise ClarifyError(f"--set {dotted}: no setting {name!r} in {where}; known: {known}")
    return hints[name]


def _convert(text: str, kind: Any, dotted: str) -> Any:
    """``text`` as a value of the declared type ``kind`` (bool, int, float, str, Literal, X | None)."""
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin is typing.Literal:
        if text not in args:
            raise ClarifyError(f"--set {dotted}: {text!r} is not one of {', '.join(map(str, args))}")
        return text
    if args and type(None) in args:  # X | None
        if text.lower() in ("none", "null"):
            return None
        (kind,) = [a for a in args if a is not type(None)]
        return _convert(text, kind, dotted)
    if kind is bool:
        if text.lower() not in ("true", "false"):
            raise ClarifyError(f"--set {dotted}: expected true or false, got {text!r}")
        return text.lower() == "true"
    try:
        if kind is int:
            return int(text)
        if kind is float:
            value = float(text)
            if not math.isfinite(value):
                raise ValueError
            return value
    except ValueError:
        raise ClarifyError(f"--set {dotted}: {text!r} is not a valid {kind.__name__}") from None
    return text


def parse_set(text: str) -> tuple[str, list]:
    """``"section.name=v1,v2"`` -> (``"section.name"``, typed values); a setting the config lacks is an error."""
    if "=" not in text:
        raise ClarifyError(f"--set {text!r}: expected section.name=value[,value...]")
    dotted, values = (part.strip() for part in text.split("=", 1))
    if dotted in OWN_OPTIONS:
        raise ClarifyError(f"--set {dotted}: use {OWN_OPTIONS[dotted]} for this axis")
    if dotted in DERIVED_SETTINGS:
        source = DERIVED_SETTINGS[dotted]
        raise ClarifyError(f"--set {dotted}: a run always sets it to its {source}; use --set {source}=...")
    kind = _field_type(dotted)
    return dotted, parse_list(values, f"--set {dotted}", lambda item: _convert(item, kind, dotted))


def _nested(flat: dict[str, Any]) -> dict[str, Any]:
    """``{"a.b": 1}`` -> ``{"a": {"b": 1}}``."""
    out: dict[str, Any] = {}
    for dotted, value in flat.items():
        node = out
        *sections, name = dotted.split(".")
        for section in sections:
            node = node.setdefault(section, {})
        node[name] = value
    return out


# --------------------------------------------------------------------------------------------------
# The grid
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DataSpec:
    """One dataset file: generated once per sweep and shared by every cell that names it."""

    task: str
    source: str
    quality: float
    seed: int
    episodes: int | None = None
    """Scripted source: episodes to draw (None: the full size of the quality)."""
    steps: int | None = None
    """SAC source: transitions kept per SAC run (None: quality x 100,000)."""

    @property
    def filename(self) -> str:
        size = f"-{self.episodes}ep" if self.episodes is not None else ""
        size += f"-{self.steps}steps" if self.steps is not None else ""
        return f"{self.task}-{self.source}-q{self.quality:g}-seed{self.seed}{size}.h5"


@dataclass
class Block:
    """One cartesian product of axes (a preset may join several, e.g. Table 4's and Table 6's ablations)."""

    tasks: list[str]
    methods: list[str]
    seeds: list[int]
    skip_rates: list[float]
    feedback: list[int | None] = field(default_factory=lambda: [None])
    """Budgets N_total (0 = the task's budget from the paper's Table 8; None = the profile's)."""
    profiles: list[str] = field(default_factory=lambda: ["paper"])
    sets: dict[str, list] = field(default_factory=dict)
    """Dotted settings to vary (one value: a fixed override)."""
    source: str = "auto"
    """scripted, sac, or auto (scripted for Metaworld, sac for DMControl)."""
    quality: float | None = None
    """Dataset quality (None: the task's paper quality)."""
    episodes: int | None = None
    """Episodes per scripted dataset (None: the full size of the quality)."""
    steps: int | None = None
    """Transitions per SAC run of a SAC dataset (None: quality x 100,000)."""
    data_seed: int = 0


@dataclass(frozen=True)
class Cell:
    """One run of the grid: its settings, its dataset and its directory (relative to the sweep root)."""

    task: str
    method: str
    seed: int
    skip_rate: float
    feedback: int | None
    """None: the profile's budget."""
    profile: str
    overrides: tuple[tuple[str, Any], ...]
    data: DataSpec
    path: str = ""

    def config(self) -> RunConfig:
        return resolve(self.profile, _cell_settings(self.to_dict()))

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "task": self.task, "method": self.method, "seed": self.seed,
                "skip_rate": self.skip_rate, "feedback": self.feedback, "profile": self.profile,
                "overrides": dict(self.overrides), "data": dataclasses.asdict(self.data),
                "dataset": f"{DATA_DIR}/{self.data.filename}"}


def _asks_queries(method: str) -> bool:
    from clarify.methods import get_method

    spec = get_method(method)
    return getattr(spec, "feedback", getattr(spec, "selector", None)) is not None




def _default_source(task: str) -> str:
    from clarify.tasks import get_task

    return "scripted" if get_task(task).suite == "metaworld" else "sac"


def _value_tag(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        text = str(value).lower()
    else:
        text = f"{value:g}" if isinstance(value, float) else str(value)
    return re.sub(r"[^A-Za-z0-9._+-]", "-", text)


def expand(blocks: Iterable[Block]) -> list[Cell]:
    """Every cell of the blocks, in seed-major order (so an early stop leaves whole tables with fewer
    seeds), each with its directory. Methods that ask no queries (iql-gt) get one cell per
    (task, seed, profile, settings) at the first skip rate and budget: those do not change their run; a method
    gets one value of each ``--set`` axis it does not read (``configs.METHOD_SETTINGS``)."""
    from clarify.tasks import get_task

    cells: dict[tuple, Cell] = {}
    for block in blocks:
        for task in block.tasks:
            spec = get_task(task)
            source = _default_source(spec.name) if block.source == "auto" else block.source
            data = DataSpec(spec.name, source, spec.paper_quality if block.quality is None else float(block.quality),
                            block.data_seed, block.episodes if source in SCRIPTED_SOURCES else None,
                            block.steps if source == "sac" else None)
            for method in block.methods:
                queries = _asks_queries(method)
                skip_rates = block.skip_rates if queries else block.skip_rates[:1]
                budgets = block.feedback if queries else block.feedback[:1]
                combos = _combinations(_sets_read_by(method, block.sets))
                for profile in block.profiles:
                    for eps in skip_rates:
                        for budget in budgets:
                            for combo in combos:
                                for seed in block.seeds:
                                    cell = Cell(spec.name, method, seed, float(eps), budget, profile,
                                                tuple(sorted(combo)), data)
                                    cells.setdefault(dataclasses.astuple(cell), cell)
    ordered = sorted(cells.values(), key=lambda c: c.seed)  # stable: the grid's order within a seed
    return _with_paths(ordered)


def _sets_read_by(method: str, sets: dict[str, list]) -> dict[str, list]:
    """``sets`` with each axis that ``method`` does not read cut to its first value (the others would be
    the same run again)."""
    settings = METHOD_SETTINGS.get(method)
    if settings is None:
        return sets
    return {key: values if settings.reads_setting(key) else values[:1] for key, values in sets.items()}


def _combinations(sets: dict[str, list]) -> list[tuple]:
    combos: list[tuple] = [()]
    for key, values in sets.items():
        combos = [c + ((key, v),) for c in combos for v in values]
    return combos


def unread_axes(blocks: Iterable[Block]) -> list[tuple[str, list[str]]]:
    """The ``--set`` axes (two or more values) of each block that some of its methods do not read, as
    (key, those methods); a ClarifyError naming the key and why when none of the block's methods reads it."""
    found: dict[str, list[str]] = {}
    for block in blocks:
        for key, values in block.sets.items():
            if len(values) < 2:
                continue  # a fixed value a method ignores changes nothing and makes no extra cell
            ignoring = [m for m in block.methods if m in METHOD_SETTINGS and not METHOD_SETTINGS[m].reads_setting(key)]
            if ignoring and len(ignoring) == len(block.methods):
                reasons: dict[str, list[str]] = {}
                for method in ignoring:
                    reasons.setdefault(METHOD_SETTINGS[method].why_not(key), []).append(method)
                why = "; ".join(f"{', '.join(ms)}: {reason}" for reason, ms in reasons.items())
                raise ClarifyError(f"--set {key}: no method of the grid reads it ({why}), so its {len(values)} "
                                   "values would be the same run")
            for method in ignoring:
                if method not in found.setdefault(key, []):
                    found[key].append(method)
    return list(found.items())


def _with_paths(cells: list[Cell]) -> list[Cell]:
    """Give each cell a directory that names what varies over the grid."""
    def varies(get: Callable[[Cell], Any]) -> bool:
        return len({json.dumps(jsonable(get(c)), sort_keys=True) for c in cells}) > 1

    def varies_within_a_task(get: Callable[[Cell], Any]) -> bool:  # a task's quality and source are its own
        return any(len({get(c) for c in cells if c.task == task}) > 1 for task in {c.task for c in cells})

    all_keys = sorted({k for c in cells for k, _ in c.overrides})
    def override(key: str) -> Callable[[Cell], Any]:
        return lambda cell: dict(cell.overrides).get(key)

    varying_keys = [k for k in all_keys if varies(override(k))]
    short = {k: k.rsplit(".", 1)[-1] for k in varying_keys}
    if len(set(short.values())) < len(short):
        short = {k: k for k in varying_keys}
    show_profile, show_budget = varies(lambda c: c.profile), varies(lambda c: c.feedback)
    show_source = varies_within_a_task(lambda c: c.data.source)
    show_quality = varies_within_a_task(lambda c: c.data.quality)
    show_data = varies_within_a_task(lambda c: (c.data.seed, c.data.episodes, c.data.steps))
    out, seen = [], {}
    for cell in cells:
        tags = [cell.profile] if show_profile else []
        tags.append(f"eps{cell.skip_rate:g}")
        if show_budget:
            tags.append(f"fb{cell.feedback}")
        if show_source:
            tags.append(cell.data.source)
        if show_quality:
            tags.append(f"q{cell.data.quality:g}")
        if show_data:
            tags.append(f"data{cell.data.seed}-{cell.data.episodes or cell.data.steps or 'full'}")
        overrides = dict(cell.overrides)
        tags += [f"{short[k]}={_value_tag(overrides[k])}" for k in varying_keys if k in overrides]
        path = f"{cell.task}/{cell.method}/{'_'.join(tags)}/seed{cell.seed}"
        if path in seen:  # cannot happen for one cartesian block; guard against preset mistakes
            raise ClarifyError(f"two cells of the grid would share the directory {path}")
        seen[path] = cell
        out.append(dataclasses.replace(cell, path=path))
    return out


@dataclass
class Grid:
    blocks: list[Block]
    preset: str | None = None
    cells: list[Cell] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------------------------------
# Presets: the paper's grids (Tables 1-4 and 6), with its budgets and dataset qualities
# --------------------------------------------------------------------------------------------------

PAPER_SEEDS = [0, 1, 2, 3, 4, 5]
"""The paper runs 6 seeds (Section 5.1, Appendix C)."""
TABLE1_METHODS = ["iql-gt", "mr", "oprl", "pt", "oppo", "lire", "clarify"]
TABLE3_METHODS = ["clarify", "mr", "oprl", "pt"]
TABLE2_BUDGETS: list[int | None] = [100, 500, 1000, 2000]
ABLATION_TASKS = ["dial-turn", "sweep-into"]


def preset_blocks(name: str) -> list[Block]:
    """The paper's grid ``name``; budgets (0 = Table 8's, whatever the profile) and qualities (Table 7's) come
    from the task registry."""
    from clarify.tasks import task_names

    if name == "table1":
        return [Block(task_names(), TABLE1_METHODS, PAPER_SEEDS, [0.5, 0.7], feedback=[0])]
    if name == "table2":
        return [Block(["dial-turn", "sweep-into"], ["clarify", "mr"], PAPER_SEEDS, [0.5], feedback=TABLE2_BUDGETS)]
    if name == "table3":
        return [Block(["dial-turn", "hammer", "sweep-into", "walker-walk"], TABLE3_METHODS, PAPER_SEEDS, [0.5],
                      feedback=[0])]
    if name == "ablations":
        return [
            # Table 6: CLARIFY with and without L_amb and L_quad (both on: CLARIFY itself).
            Block(ABLATION_TASKS, ["clarify"], PAPER_SEEDS, [0.5], feedback=[0],
                  sets={"encoder.use_amb_loss": [True, False], "encoder.use_quad_loss": [True, False]}),
            # Table 4: rho_clr-density selection instead of rejection sampling (whose row is the cell above
            # with both losses on).
            Block(ABLATION_TASKS, ["clarify"], PAPER_SEEDS, [0.5], feedback=[0],
                  sets={"selection.selector": ["density"]}),
        ]
    raise ClarifyError(f"unknown preset {name!r}; known: table1, table2, table3, ablations")


def build_grid(
    tasks: str | None = None,
    methods: str | None = None,
    seeds: str | None = None,
    skip_rates: str | None = None,
    feedback: str | None = None,
    profile: str | None = None,
    sets: Iterable[str] = (),
    preset: str | None = None,
    source: str | None = None,
    quality: float | None = None,
    episodes: int | None = None,
    steps: int | None = None,
    data_seed: int | None = None,
) -> Grid:
    """The grid of ``clarify sweep``'s options (comma-separated strings as typed); an option given
    with ``preset`` replaces that axis in every block of the preset. Every cell's config is built and
    checked here; nothing is written."""
    from clarify.methods import METHODS

    axes: dict[str, Any] = {}
    if tasks is not None:
        axes["tasks"] = parse_list(tasks, "--tasks")
    if methods is not None:
        axes["methods"] = parse_list(methods, "--methods")
    if seeds is not None:
        axes["seeds"] = parse_list(seeds, "--seeds", int, limit=MAX_SEEDS, unit="seeds")
    if skip_rates is not None:
        axes["skip_rates"] = parse_list(skip_rates, "--skip-rates", float)
    if feedback is not None:
        axes["feedback"] = parse_list(feedback, "--feedback", int)
    if profile is not None:
        axes["profiles"] = parse_list(profile, "--profile")
    settings = dict(parse_set(text) for text in sets)
    if source is not None:
        if source not in ("auto", *SCRIPTED_SOURCES, "sac"):
            raise ClarifyError(f"--source must be auto, {', '.join(SCRIPTED_SOURCES)} or sac, got {source!r}")
        axes["source"] = source
    if quality is not None:
        if not (math.isfinite(quality) and quality > 0):
            raise ClarifyError(f"--quality must be > 0, got {quality}")
        axes["quality"] = quality
    if episodes is not None:
        if episodes < 1:
            raise ClarifyError(f"--episodes must be >= 1, got {episodes}")
        axes["episodes"] = episodes
    if steps is not None:
        if steps < 1:
            raise ClarifyError(f"--steps must be >= 1, got {steps}")
        axes["steps"] = steps
    if data_seed is not None:
        if not 0 <= data_seed < SEED_LIMIT:
            raise ClarifyError(f"--data-seed must be in [0, 2**32), got {data_seed}")
        axes["data_seed"] = data_seed

    notes: list[str] = []
    if preset is not None:
        blocks = preset_blocks(preset)
        missing = sorted({m for b in blocks for m in b.methods} - set(METHODS) - set(axes.get("methods", [])))
        if "methods" not in axes and missing:
            for block in blocks:
                block.methods = [m for m in block.methods if m in METHODS]
            notes.append(f"preset {preset}: leaving out {', '.join(missing)} (not implemented yet)")
        for block in blocks:
            for key, value in axes.items():
                setattr(block, key, value)
            block.sets = {**block.sets, **settings}
    else:
        needed = {"tasks": "--tasks", "methods": "--methods", "seeds": "--seeds", "skip_rates": "--skip-rates"}
        absent = [flag for key, flag in needed.items() if key not in axes]
        if absent:
            raise ClarifyError(f"sweep needs {', '.join(absent)} (or --preset)")
        blocks = [Block(**axes, sets=settings)]
    for block in blocks:
        for name in block.profiles:
            if name not in PROFILES:
                raise ClarifyError(f"unknown profile {name!r}; known: {', '.join(PROFILES)}")
        if not all(m for m in block.methods):
            raise ClarifyError("--methods: empty method name")
    for block in blocks:  # one-line errors for unknown names before any expansion
        for task in block.tasks:
            from clarify.tasks import get_task

            get_task(task)
        for method in block.methods:
            from clarify.methods import get_method

            get_method(method)
    unread = unread_axes(blocks)
    check_size(blocks)
    cells = expand(blocks)
    for cell in cells:
        check_cell(cell)
    queryless = sorted({c.method for c in cells if not _asks_queries(c.method)})
    if queryless and any(len(b.skip_rates) > 1 or len(b.feedback) > 1 for b in blocks):
        notes.append(f"{', '.join(queryless)} asks no queries: one cell per seed, at the first skip rate and budget")
    for key, ignoring in unread:
        notes.append(f"{key} changes nothing for {', '.join(ignoring)}: one cell per seed there, at its first value")
    return Grid(blocks, preset, cells, notes)


def grid_size(blocks: Iterable[Block]) -> int:
    """How many cells ``expand(blocks)`` makes at most (exactly, for blocks that do not overlap), without
    expanding them."""
    total = 0
    for block in blocks:
        per_task = sum((len(block.skip_rates) * len(block.feedback) if _asks_queries(m) else 1)
                       * math.prod(len(values) for values in _sets_read_by(m, block.sets).values())
                       for m in block.methods)
        total += len(block.tasks) * per_task * len(block.profiles) * len(block.seeds)
    return total


def check_size(blocks: Iterable[Block]) -> None:
    """A grid over :data:`MAX_SEEDS` seeds or :data:`MAX_CELLS` cells is one ClarifyError line, before expansion."""
    blocks = list(blocks)
    seeds = len({seed for block in blocks for seed in block.seeds})
    if seeds > MAX_SEEDS:
        raise ClarifyError(f"--seeds: {seeds:,} seeds, more than the limit of {MAX_SEEDS:,} seeds per sweep")
    cells = grid_size(blocks)
    if cells > MAX_CELLS:
        raise ClarifyError(f"the grid has {cells:,} cells, more than the limit of {MAX_CELLS:,} cells per sweep; "
                           "split it into several sweeps")


def check_cell(cell: Cell) -> RunConfig:
    """Build and check one cell's config without touching a file (a one-line ClarifyError naming the cell)."""
    try:
        config = cell.config()
        for key, value in cell.overrides:
            reached: Any = config
            for name in key.split("."):
                reached = getattr(reached, name)
            if reached != value:
                raise ClarifyError(f"--set {key}={_value_tag(value)} does not reach the run config (another setting "
                                   f"makes it {_value_tag(reached)})")
        check_composition(config)
        check_source(cell.data)
    except ClarifyError as error:
        raise ClarifyError(f"cell {cell.path}: {error}") from None
    return config


def check_composition(config: RunConfig) -> None:
    """The checks of ``methods.build_parts`` that need no dataset: the budget fits a round, and an explicit
    ``selection.selector`` exists and gets the embedding it reads. (The rest fails in the cell itself.)"""
    from clarify.methods import get_method
    from clarify.selection import make_selector
    from clarify.tasks import feedback_budget

    method = get_method(config.method)
    budget = feedback_budget(config.task, config.feedback)
    if _asks_queries(config.method) and budget < config.query_batch:
        raise ClarifyError(f"feedback budget {budget} is smaller than one round of M = {config.query_batch} "
                           "queries")
    if config.selection.selector:
        if not _asks_queries(config.method):
            raise ClarifyError(f"method {method.name!r} asks no queries; selection.selector does not apply")
        if not METHOD_SETTINGS[method.name].reads_setting("selection.selector"):
            raise ClarifyError(f"method {method.name!r} does not pick pairs with a selector; selection.selector "
                               "does not apply")
        selector = make_selector(config.selection.selector, config.selection)
        if selector.needs_embedding and not method.uses_encoder:
            raise ClarifyError(f"selector {selector.name!r} reads embeddings, but method {method.name!r} trains "
                               "no encoder")


def _sac_generator() -> Callable[..., Any] | None:
    try:
        from clarify.data import sac  # type: ignore[attr-defined]
    except ImportError:
        return None
    return getattr(sac, "generate_sac", None)


def check_source(data: DataSpec) -> None:
    from clarify.tasks import get_task

    spec = get_task(data.task)
    if data.source in SCRIPTED_SOURCES and spec.suite != "metaworld":
        raise ClarifyError(f"task {spec.name}: the {data.source} source covers Metaworld tasks only; use --source sac")
    if data.source == "sac" and _sac_generator() is None:
        raise ClarifyError(f"task {spec.name} needs SAC replay-buffer data, and the SAC generator is not available yet")
    if data.source not in (*SCRIPTED_SOURCES, "sac"):
        raise ClarifyError(f"unknown data source {data.source!r}")


# --------------------------------------------------------------------------------------------------
# sweep.json
# --------------------------------------------------------------------------------------------------


def grid_payload(grid: Grid) -> dict[str, Any]:
    return {
        "format": SWEEP_FORMAT,
        "preset": grid.preset,
        "blocks": [dataclasses.asdict(b) for b in grid.blocks],
        "cells": [c.to_dict() for c in grid.cells],
    }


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


def _compare_with_stored(root: Path, stored: Any, payload: dict, extend: bool) -> bool:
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
        write_json(path, {**payload, "created": _now(), "command": command})
        return False
    if _compare_with_stored(root, stored, payload, extend):
        extensions = [*stored.get("extended", []), {"time": _now(), "command": command}]
        write_json(path, {**payload, "created": stored.get("created"), "command": stored.get("command"),
                          "extended": extensions})
    return True


SWEEP_SCHEMA: Schema = {"format": "int", "preset?": "str|null", "blocks": "list", "cells": "list", "extended?": "list"}
BLOCK_SCHEMA: Schema = {"tasks": "list", "methods": "list", "seeds": "list", "skip_rates": "list", "feedback?": "list",
                        "profiles?": "list", "sets?": "object"}
CELL_SCHEMA: Schema = {"path": "str", "task": "str", "method": "str", "seed": "int", "skip_rate": "number",
                       "feedback": "int|null", "profile": "str", "overrides": "object", "data": "object",
                       "data.task": "str", "data.source": "str", "data.quality": "number", "data.seed": "int",
                       "data.episodes?": "int|null", "data.steps?": "int|null"}
ERROR_SCHEMA: Schema = {"error": "str", "cell?": "object"}
"""``error.json`` in a failed cell's directory."""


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


def read_error_file(path: Path) -> dict:
    return check_schema(str(path), read_json(path), ERROR_SCHEMA)


def _now() -> str:
    return datetime.datetime.now().astimezone().isoformat(timespec="seconds")


# --------------------------------------------------------------------------------------------------
# Work done in the workers (module-level functions: picklable for spawn and for Ray)
# --------------------------------------------------------------------------------------------------


def _die_with_parent(parent: int) -> None:
    """End this worker when the sweep process ``parent`` dies, even by SIGKILL, so that no orphan (hundreds of
    MB, a cell's lock, the pool's resource tracker, which waits for every worker) outlives the sweep: on
    Linux the kernel sends SIGKILL (PR_SET_PDEATHSIG), elsewhere a thread polls the parent's pid."""
    armed = False
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            import ctypes

            PR_SET_PDEATHSIG = 1
            armed = ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL) == 0
    if os.getppid() != parent:  # it died before the line above (a worker starts in seconds): no one will tell us
        os._exit(1)
    if not armed:
        import threading

        def watch() -> None:
            while os.getppid() == parent:
                time.sleep(1.0)
            os._exit(1)

        threading.Thread(target=watch, name="clarify-parent-watch", daemon=True).start()


def init_local_worker(threads: int, parent: int | None = None) -> None:
    """A local pool worker: it dies with the sweep, leaves Ctrl-C to it (the sweep stops its workers itself:
    a terminal sends SIGINT to the whole process group), and runs ``threads`` torch threads."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if parent is not None:
        _die_with_parent(parent)
    import threading

    from tqdm import tqdm

    # tqdm's default lock holds a multiprocessing RLock, a semaphore registered with the pool's resource tracker
    # that a worker killed on Ctrl-C cannot unregister (the tracker then warns of a leak); bars here are off.
    tqdm.set_lock(threading.RLock())
    import torch

    os.environ.setdefault("MUJOCO_GL", "egl")
    torch.set_num_threads(max(1, threads))


def _wait_for_lock(lock: RunLock, poll_s: float = 1.0) -> None:
    while True:
        try:
            lock.acquire()
            return
        except ClarifyError as error:
            if " is in use by " not in str(error):
                raise
            time.sleep(poll_s)


def ensure_dataset(data: dict, path: str) -> dict:
    """Generate ``path`` unless it exists; concurrent callers wait on its lock. Returns timing."""
    target = Path(path)
    start = time.time()
    if target.is_file():
        return {"generated": False, "seconds": 0.0}
    target.parent.mkdir(parents=True, exist_ok=True)
    lock = RunLock(target, directory=False)
    _wait_for_lock(lock)
    try:
        if target.is_file():  # another worker made it while we waited
            return {"generated": False, "seconds": time.time() - start}
        from clarify.data.io import save_dataset

        spec = DataSpec(**data)
        if spec.source in SCRIPTED_SOURCES:
            from clarify.data.scripted import generate_scripted

            dataset = generate_scripted(spec.task, quality=spec.quality, episodes=spec.episodes, seed=spec.seed,
                                        workers=1, progress=False, source=spec.source)
        else:
            generate = _sac_generator()
            if generate is None:
                raise ClarifyError("the SAC generator is not available")
            # Checkpoints beside the file: a killed sweep resumes the SAC training where it stopped.
            work = target.with_name(target.name + ".work")
            dataset = generate(spec.task, quality=spec.quality, steps=spec.steps, seed=spec.seed, progress=False,
                               work_dir=work)
            save_dataset(dataset, target)
            shutil.rmtree(work, ignore_errors=True)
            return {"generated": True, "seconds": time.time() - start}
        save_dataset(dataset, target)
    finally:
        lock.release()
    return {"generated": True, "seconds": time.time() - start}


def execute_cell(cell: dict, root: str, threads: int | None = None) -> dict:
    """Run (or resume) one cell; never raises: a failure is written to ``error.json`` and returned."""
    if threads is not None:
        import torch

        torch.set_num_threads(max(1, threads))
    run_root = Path(root) / cell["path"]
    error_path = run_root / ERROR_FILE
    start = time.time()
    try:
        with contextlib.suppress(FileNotFoundError):
            error_path.unlink()
        from clarify.pipeline import Run

        config = resolve(cell["profile"], _cell_settings(cell))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            run = Run(config, Path(root) / cell["dataset"], run_root, progress=False, profile=cell["profile"])
            summary = run.execute()
        return {"status": "finished", "seconds": time.time() - start, "last5_mean": summary["policy"]["last5_mean"]}
    except Exception as error:  # noqa: BLE001 - a cell's failure must not stop the sweep
        message = str(error) if isinstance(error, ClarifyError) else f"{type(error).__name__}: {error}"
        record_failure(run_root, cell, _one_line(message), traceback.format_exc())
        return {"status": "failed", "seconds": time.time() - start, "error": _one_line(message)}


def _cell_settings(cell: dict) -> dict:
    """A cell's nested overrides, applied by ``configs.resolve`` on top of its profile."""
    flat = {"task": cell["task"], "method": cell["method"], "seed": cell["seed"],
            "teacher.skip_rate": cell["skip_rate"], **cell["overrides"]}
    if cell["feedback"] is not None:
        flat["feedback"] = cell["feedback"]
    return _nested(flat)


def record_failure(run_root: Path, cell: dict, message: str, trace: str = "") -> None:
    """``error.json`` in the cell's directory: what failed, when, and the traceback."""
    with contextlib.suppress(Exception):
        run_root.mkdir(parents=True, exist_ok=True)
        write_json(run_root / ERROR_FILE, {"error": message, "time": _now(), "cell": cell, "traceback": trace})


# --------------------------------------------------------------------------------------------------
# Backends
# --------------------------------------------------------------------------------------------------


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


class LocalBackend:
    """A spawn-context process pool; each worker runs ``cores // workers`` torch threads."""

    name = "local"
    address: str | None = None
    hold_back = True
    """The pool runs what it is given first come, first served: the scheduler hands it a cell only
    when a worker is free, so cells start in grid order."""

    def __init__(self, workers: int | None = None):
        import concurrent.futures as cf
        import multiprocessing as mp

        cores = available_cores()
        self.workers = workers or cores
        self.threads = max(1, cores // self.workers)
        self._cf = cf
        self._context = mp.get_context("spawn")
        self._pool = self._new_pool()

    def _new_pool(self):
        return self._cf.ProcessPoolExecutor(self.workers, mp_context=self._context, initializer=init_local_worker,
                                            initargs=(self.threads, os.getpid()))

    def submit_data(self, data: dict, path: str):
        return self._pool.submit(ensure_dataset, data, path)

    def submit_cell(self, cell: dict, root: str, device: str):
        return self._pool.submit(execute_cell, cell, root, None)

    def wait(self, handles: list, timeout: float) -> list:
        done, _ = self._cf.wait(handles, timeout=timeout, return_when=self._cf.FIRST_COMPLETED)
        return list(done)

    def result(self, handle) -> Any:
        return handle.result()

    def broken(self, error: BaseException) -> bool:
        """A dead worker breaks the whole pool: start a new one for the cells still to run."""
        from concurrent.futures.process import BrokenProcessPool

        if isinstance(error, BrokenProcessPool):
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new_pool()
            return True
        return False

    def shutdown(self, interrupted: bool = False) -> None:
        """Stop the pool; ``interrupted``: kill its workers first and reap them, so that none is left behind and
        the pool's queues are closed before the interpreter exits (else its resource tracker reports leaked
        semaphores)."""
        if interrupted:
            processes = list((getattr(self._pool, "_processes", None) or {}).values())
            for process in processes:
                with contextlib.suppress(Exception):
                    process.kill()
            for process in processes:
                with contextlib.suppress(Exception):
                    process.join(timeout=10)
        self._pool.shutdown(wait=True, cancel_futures=True)


class RayBackend:
    """Each cell a Ray task asking for ``cpus`` CPUs (and a GPU when the cell runs on cuda).

    ``address`` joins an existing cluster (every node must see the sweep root at the same path and
    have this package installed); without one, a local Ray instance with ``workers`` CPUs starts.
    """

    name = "ray"
    hold_back = False
    """Ray gets every ready cell at once (in grid order), so that an autoscaling cluster sees them."""

    def __init__(self, address: str | None = None, workers: int | None = None, cpus_per_cell: float = 1.0,
                 temp_dir: str | None = None, gpus_per_cell: float = 1.0):
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        try:
            import ray
        except ImportError:
            raise ClarifyError("the ray backend needs Ray: pip install ray (the project's 'ray' extra)") from None
        self.ray = ray
        options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address:
            options["address"] = address
        else:
            options["num_cpus"] = workers or available_cores()
            if temp_dir:
                options["_temp_dir"] = os.path.abspath(temp_dir)  # not resolved: a short symlink stays short
        try:
            context = ray.init(**options)
        except Exception as error:  # noqa: BLE001 - a cluster that cannot be reached is a user error
            raise ClarifyError(f"ray: cannot start or join a cluster ({_one_line(str(error), 200)})") from None
        self.workers = int(ray.cluster_resources().get("CPU", 1) // cpus_per_cell) or 1
        self.address = getattr(context, "address_info", {}).get("address", address)
        self.cpus, self.gpus = cpus_per_cell, gpus_per_cell
        self.threads = max(1, int(cpus_per_cell))
        self._data_task = ray.remote(num_cpus=cpus_per_cell)(ensure_dataset)
        self._cell_task = ray.remote(execute_cell)

    def submit_data(self, data: dict, path: str):
        return self._data_task.remote(data, path)

    def submit_cell(self, cell: dict, root: str, device: str):
        gpus = self.gpus if device == "cuda" else 0  # a fraction lets several cells share one GPU
        return self._cell_task.options(num_cpus=self.cpus, num_gpus=gpus).remote(cell, root, self.threads)

    def wait(self, handles: list, timeout: float) -> list:
        done, _ = self.ray.wait(handles, num_returns=1, timeout=timeout)
        return list(done)

    def result(self, handle) -> Any:
        return self.ray.get(handle)

    def broken(self, error: BaseException) -> bool:
        return False

    def shutdown(self, interrupted: bool = False) -> None:
        self.ray.shutdown()


# --------------------------------------------------------------------------------------------------
# Progress
# --------------------------------------------------------------------------------------------------


def _duration(seconds: float | None) -> str:
    if seconds is None or not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    if seconds >= 3600:
        return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m"
    return f"{seconds // 60}m{seconds % 60:02d}s" if seconds >= 60 else f"{seconds}s"


class Progress:
    """Cells done / running / failed and an ETA: a tqdm bar on a terminal, plain lines otherwise."""

    def __init__(self, total: int, done: int, workers: int, live: bool | None = None, stream=None):
        self.total, self.done, self.failed, self.workers = total, done, 0, workers
        self.stream = stream or sys.stdout
        self.live = self.stream.isatty() if live is None else live
        self.durations: list[float] = []
        self._last = ""
        self._bar = None
        if self.live:
            from tqdm.auto import tqdm

            self._bar = tqdm(total=total, initial=done, unit="cell", desc="sweep", file=self.stream)

    def eta(self, running: int, pending: int) -> float | None:
        if not self.durations:
            return None
        per_cell = sum(self.durations) / len(self.durations)
        return per_cell * (pending + running / 2) / max(1, self.workers)

    def line(self, running: int, pending: int) -> str:
        return (f"{self.done + self.failed}/{self.total} cells: {self.done} done, {running} running, "
                f"{self.failed} failed, {pending} pending; ETA {_duration(self.eta(running, pending))}")

    def update(self, running: int, pending: int) -> None:
        if self._bar is not None:
            self._bar.n = self.done + self.failed
            self._bar.set_postfix_str(f"running {running}, failed {self.failed}, "
                                      f"ETA {_duration(self.eta(running, pending))}")
            return
        text = self.line(running, pending)
        if text.split(";")[0] != self._last.split(";")[0]:
            print(f"[{time.strftime('%H:%M:%S')}] {text}", file=self.stream, flush=True)
        self._last = text

    def note(self, text: str) -> None:
        if self._bar is not None:
            self._bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


# --------------------------------------------------------------------------------------------------
# The sweep
# --------------------------------------------------------------------------------------------------


@dataclass
class SweepResult:
    root: Path
    finished: list[str]
    failed: dict[str, str]
    skipped: list[str]
    wall_time_s: float


def _log_cell(root: Path, **record: Any) -> None:
    """Append one line to ``cells.jsonl``, a log for people that no command reads back; a partial last line
    (a kill mid-write, a cut by hand) is ended first so that this record stays a line of its own."""
    line = json.dumps(jsonable({"time": _now(), **record})) + "\n"
    with contextlib.suppress(OSError), open(root / CELLS_LOG, "a+b") as f:
        f.seek(0, os.SEEK_END)
        if f.tell():
            f.seek(-1, os.SEEK_END)
            if f.read(1) != b"\n":
                line = "\n" + line
        f.write(line.encode())
        f.flush()
        os.fsync(f.fileno())


def _finished_state(root: Path, cell: Cell) -> str | None:
    """None when the cell must run; "finished" when its summary exists for this config; else an error."""
    run = RunDir(root / cell.path)
    if not run.summary.is_file():
        return None
    if not run.config.is_file():
        return f"{run.root}: has summary.json but no config.json"
    payload = as_dict(cell.config())
    from clarify.tasks import feedback_budget

    payload["feedback"] = feedback_budget(cell.task, payload["feedback"])
    try:
        changed = run.config_differences(payload, ignore=(*DEFAULT_IGNORE, "dataset", "dataset_sha256"))
    except ClarifyError as error:
        return str(error)
    if changed:
        return f"{run.root} holds a run with a different config (differs in: {', '.join(changed)})"
    try:
        run.read_summary()  # a summary that does not hold what the pipeline writes is no finished run
    except ClarifyError as error:
        return str(error)
    return "finished"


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
    if (root / SWEEP_FILE).exists():
        if extend:
            grid = extend_grid(root, grid)
        _compare_with_stored(root, load_sweep(root), grid_payload(grid), extend)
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
    from clarify.runs import check_writable

    missing = []
    level = root
    while not level.exists() and level.parent != level:
        missing.append(level)
        level = level.parent
    check_writable(root)
    for folder in missing:  # deepest first
        with contextlib.suppress(OSError):
            folder.rmdir()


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
            state = _finished_state(root, cell)
            if state == "finished":
                skipped.append(cell.path)
                # Also when the sweep died between a summary and its "finished" line: the log stays complete.
                _log_cell(root, cell=cell.path, status="skipped", reason="finished before")
            elif state is not None:
                failed[cell.path] = state
                record_failure(root / cell.path, cell.to_dict(), state)
                _log_cell(root, cell=cell.path, status="failed", error=state)
            else:
                todo.append(cell)
        retry = sum((root / c.path / ERROR_FILE).is_file() for c in todo)
        engine: LocalBackend | RayBackend
        if backend == "ray":
            engine = RayBackend(ray_address, workers, cpus_per_cell, ray_temp_dir, gpus_per_cell)
        else:
            engine = LocalBackend(workers)
        finished: list[str] = []
        interrupted = False
        board: Progress | None = None
        sigint: Any = None
        try:
            where = f"Ray at {engine.address}" if backend == "ray" else f"{engine.workers} local worker process(es)"
            state = f" [extended by {added} cell(s)]" if added else " [resumed]" if resumed else ""
            print(f"sweep {root}: {len(grid.cells)} cells ({len(skipped)} finished before, {len(todo)} to run"
                  f"{f', {retry} of them failed before' if retry else ''}) on {where}, "
                  f"{engine.threads} torch thread(s) each{state}", file=stream, flush=True)
            board = Progress(len(grid.cells), len(skipped), engine.workers, progress, stream)
            board.failed = len(failed)
            _schedule(root, todo, engine, board, finished, failed)
        except KeyboardInterrupt:
            interrupted = True
            sigint = _ignore_interrupts()  # a second Ctrl-C must not cut the shutdown short
            raise
        finally:
            if board is not None:
                board.close()
            engine.shutdown(interrupted)
            if sigint is not None:
                signal.signal(signal.SIGINT, sigint)
    result = SweepResult(root, finished, failed, skipped, time.time() - start)
    print(f"sweep finished in {_duration(result.wall_time_s)}: {len(finished)} run, {len(skipped)} already finished, "
          f"{len(failed)} failed", file=stream, flush=True)
    for path, error in failed.items():
        print(f"  failed {path}: {error}", file=stream)
    return result


def _ignore_interrupts() -> Any:
    """Ignore SIGINT; returns the handler to restore (None off the main thread, where nothing changes)."""
    try:
        return signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:
        return None


def _schedule(root: Path, todo: list[Cell], engine, board: Progress, finished: list[str], failed: dict) -> None:
    """Datasets first (each once), then the cells in grid order (seed-major: a sweep stopped early
    leaves whole tables with fewer seeds), each as soon as a worker is free and its dataset exists."""
    by_data: dict[str, list[Cell]] = {}
    for cell in todo:
        by_data.setdefault(cell.data.filename, []).append(cell)
    in_flight: dict[Any, tuple[str, Any]] = {}  # handle -> ("data", filename) | ("cell", Cell)
    started: dict[str, float] = {}
    waiting = len(todo)
    queue = list(todo)  # the cells not yet submitted, in grid order
    ready: set[str] = set()  # datasets that exist

    def submit_cell(cell: Cell) -> None:
        handle = engine.submit_cell(cell.to_dict(), str(root), cell.config().device)
        in_flight[handle] = ("cell", cell)
        started[cell.path] = time.time()
        _log_cell(root, cell=cell.path, status="submitted")

    def fail(cell: Cell, message: str, recorded: bool = False) -> None:
        failed[cell.path] = message
        board.failed += 1
        if not recorded:
            record_failure(root / cell.path, cell.to_dict(), message)
        _log_cell(root, cell=cell.path, status="failed", error=message)
        board.note(f"failed  {cell.path}: {message}")

    def submit_data(filename: str) -> None:
        data = dataclasses.asdict(by_data[filename][0].data)
        in_flight[engine.submit_data(data, str(root / DATA_DIR / filename))] = ("data", filename)

    def fill_workers() -> None:
        limit = engine.workers if engine.hold_back else len(todo)
        while queue and sum(kind == "cell" for kind, _ in in_flight.values()) < limit:
            cell = next((c for c in queue if c.data.filename in ready), None)
            if cell is None:
                return
            queue.remove(cell)
            submit_cell(cell)

    for filename in by_data:
        submit_data(filename)
    while in_flight:
        running = sum(kind == "cell" for kind, _ in in_flight.values())
        board.update(min(running, engine.workers), waiting - min(running, engine.workers))
        for handle in engine.wait(list(in_flight), timeout=1.0):
            kind, what = in_flight.pop(handle)
            try:
                outcome = engine.result(handle)
                error = None
            except Exception as exc:  # noqa: BLE001 - a crashed worker fails its own work only
                outcome, error = None, exc
                if engine.broken(exc):  # resubmit the others that the dead pool took down with it
                    lost = list(in_flight.items())
                    in_flight.clear()
                    for _, (k, w) in lost:
                        if k == "cell":
                            submit_cell(w)
                        else:
                            submit_data(w)
            if kind == "data":
                if error is None:
                    if outcome.get("generated"):
                        board.note(f"dataset {what} generated in {_duration(outcome['seconds'])}")
                    ready.add(what)
                else:
                    message = f"dataset {DATA_DIR}/{what}: {_one_line(str(error))}"
                    for cell in by_data[what]:
                        queue.remove(cell)
                        waiting -= 1
                        fail(cell, message)
                fill_workers()
                continue
            cell = what
            waiting -= 1
            if error is not None:
                fail(cell, f"worker died: {_one_line(f'{type(error).__name__}: {error}')}")
            elif outcome["status"] == "failed":
                fail(cell, outcome["error"], recorded=True)
            else:
                finished.append(cell.path)
                board.done += 1
                board.durations.append(outcome["seconds"])
                _log_cell(root, cell=cell.path, status="finished", wall_s=round(outcome["seconds"], 1))
                score = outcome.get("last5_mean")
                board.note(f"done    {cell.path} in {_duration(outcome['seconds'])}"
                           + (f" (last-5 mean {score:.1f})" if score is not None else ""))
            fill_workers()
    board.update(0, 0)
