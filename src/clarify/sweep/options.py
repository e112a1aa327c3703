"""``clarify sweep``'s options as a :class:`~clarify.sweep.grid.Grid`: comma-separated lists and ranges,
``--set section.name=v1,v2`` typed from the config dataclasses, a ``--preset`` with axes replaced, and
every cell's config built and checked before anything is written."""

from __future__ import annotations

import collections
import dataclasses
import math
import re
import typing
from collections.abc import Callable, Iterable
from typing import Any

from clarify.configs import DERIVED_SETTINGS, PROFILES, SCRIPTED_SOURCES, SEED_LIMIT, RunConfig
from clarify.errors import ClarifyError
from clarify.sweep.checks import MAX_CELLS, MAX_SEEDS, check_cell, check_size, unread_axes
from clarify.sweep.grid import Block, Grid, asks_queries, expand
from clarify.sweep.presets import preset_blocks

# Settings with an option of their own in ``clarify sweep``; --set may not name them.
OWN_OPTIONS = {"task": "--tasks", "method": "--methods", "seed": "--seeds", "feedback": "--feedback",
               "teacher.skip_rate": "--skip-rates"}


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
    queryless = sorted({c.method for c in cells if not asks_queries(c.method)})
    if queryless and any(len(b.skip_rates) > 1 or len(b.feedback) > 1 for b in blocks):
        notes.append(f"{', '.join(queryless)} asks no queries: one cell per seed, at the first skip rate and budget")
    for key, ignoring in unread:
        notes.append(f"{key} changes nothing for {', '.join(ignoring)}: one cell per seed there, at its first value")
    return Grid(blocks, preset, cells, notes)
