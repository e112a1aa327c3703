"""The grid as data: :class:`Block` s (cartesian products of axes) expand into :class:`Cell` s, each a run
directory under the sweep root with its config and its dataset (:class:`DataSpec`); an experiment is the
list of their :class:`Job` s (run path, RunConfig, dataset).

A path names only what varies over the grid (plus the skip rate and the seed), so a sweep over one
ablation switch reads ``dial-turn/clarify/eps0.5_use_amb_loss=false/seed0``. Cells are stored in
``sweep.json`` as :meth:`Cell.to_dict` writes them; :func:`cell_settings` turns a stored cell back into
the overrides of its config.
"""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from clarify.configs import METHOD_SETTINGS, SCRIPTED_SOURCES, RunConfig, method_info, resolve
from clarify.errors import ClarifyError
from clarify.runs import jsonable

DATA_DIR = "data"
"""The sweep root's folder of datasets, shared by every cell that names one."""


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
class Job:
    """One run of an experiment (a sweep's cell, a demo's run): what :mod:`clarify.sweep.schedule` runs."""

    path: str
    """Run directory, relative to the experiment's root."""
    config: RunConfig
    profile: str
    """The profile ``config`` was resolved from (recorded in its config.json)."""
    data: DataSpec
    dataset: str
    """Dataset file, relative to the root (made from ``data`` once, by the first job that needs it)."""
    record: dict | None = field(default=None, compare=False)
    """What a failure's ``error.json`` records as the job: a sweep cell's entry in ``sweep.json``."""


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
        return resolve(self.profile, cell_settings(self.to_dict()))

    def job(self) -> Job:
        return Job(self.path, self.config(), self.profile, self.data, f"{DATA_DIR}/{self.data.filename}",
                   self.to_dict())

    def to_dict(self) -> dict[str, Any]:
        """The cell as ``sweep.json`` stores it (and ``error.json`` records it)."""
        return {"path": self.path, "task": self.task, "method": self.method, "seed": self.seed,
                "skip_rate": self.skip_rate, "feedback": self.feedback, "profile": self.profile,
                "overrides": dict(self.overrides), "data": dataclasses.asdict(self.data),
                "dataset": f"{DATA_DIR}/{self.data.filename}"}


@dataclass
class Grid:
    blocks: list[Block]
    preset: str | None = None
    cells: list[Cell] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def nested(flat: dict[str, Any]) -> dict[str, Any]:
    """``{"a.b": 1}`` -> ``{"a": {"b": 1}}``."""
    out: dict[str, Any] = {}
    for dotted, value in flat.items():
        node = out
        *sections, name = dotted.split(".")
        for section in sections:
            node = node.setdefault(section, {})
        node[name] = value
    return out


def cell_settings(cell: dict) -> dict:
    """A stored cell's nested overrides (:meth:`Cell.to_dict`), applied by ``configs.resolve`` on top of its
    profile."""
    flat = {"task": cell["task"], "method": cell["method"], "seed": cell["seed"],
            "teacher.skip_rate": cell["skip_rate"], **cell["overrides"]}
    if cell["feedback"] is not None:
        flat["feedback"] = cell["feedback"]
    return nested(flat)


def asks_queries(method: str) -> bool:
    """Whether ``method`` asks the teacher (methods that do not ignore the skip rate and the budget)."""
    return method_info(method).asks_queries


def default_source(task: str) -> str:
    from clarify.tasks import get_task

    return "scripted" if get_task(task).suite == "metaworld" else "sac"


def value_tag(value: Any) -> str:
    """``value`` as it reads in a path (``true``, ``0.5``, ``density``)."""
    if isinstance(value, bool) or value is None:
        text = str(value).lower()
    else:
        text = f"{value:g}" if isinstance(value, float) else str(value)
    return re.sub(r"[^A-Za-z0-9._+-]", "-", text)


def sets_read_by(method: str, sets: dict[str, list]) -> dict[str, list]:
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
            source = default_source(spec.name) if block.source == "auto" else block.source
            data = DataSpec(spec.name, source, spec.paper_quality if block.quality is None else float(block.quality),
                            block.data_seed, block.episodes if source in SCRIPTED_SOURCES else None,
                            block.steps if source == "sac" else None)
            for method in block.methods:
                queries = asks_queries(method)
                skip_rates = block.skip_rates if queries else block.skip_rates[:1]
                budgets = block.feedback if queries else block.feedback[:1]
                combos = _combinations(sets_read_by(method, block.sets))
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
        tags += [f"{short[k]}={value_tag(overrides[k])}" for k in varying_keys if k in overrides]
        path = f"{cell.task}/{cell.method}/{'_'.join(tags)}/seed{cell.seed}"
        if path in seen:  # cannot happen for one cartesian block; guard against preset mistakes
            raise ClarifyError(f"two cells of the grid would share the directory {path}")
        seen[path] = cell
        out.append(dataclasses.replace(cell, path=path))
    return out
