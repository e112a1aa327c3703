"""The checks a grid passes before anything is written: its size (counted, never expanded), axes no method
reads, and each cell's config, composition and data source — each a one-line ClarifyError."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

from clarify.configs import METHOD_SETTINGS, SCRIPTED_SOURCES, RunConfig
from clarify.errors import ClarifyError
from clarify.sweep.datasets import sac_generator
from clarify.sweep.grid import Block, Cell, DataSpec, asks_queries, sets_read_by, value_tag

MAX_SEEDS = 1_000
"""Seeds one sweep may ask for (the paper runs 6)."""
MAX_CELLS = 10_000
"""Cells one sweep may hold (the paper's Table 1 grid is 702); a larger study is several sweeps."""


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


def grid_size(blocks: Iterable[Block]) -> int:
    """How many cells ``expand(blocks)`` makes at most (exactly, for blocks that do not overlap), without
    expanding them."""
    total = 0
    for block in blocks:
        per_task = sum((len(block.skip_rates) * len(block.feedback) if asks_queries(m) else 1)
                       * math.prod(len(values) for values in sets_read_by(m, block.sets).values())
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
                raise ClarifyError(f"--set {key}={value_tag(value)} does not reach the run config (another setting "
                                   f"makes it {value_tag(reached)})")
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
    if asks_queries(config.method) and budget < config.query_batch:
        raise ClarifyError(f"feedback budget {budget} is smaller than one round of M = {config.query_batch} "
                           "queries")
    if config.selection.selector:
        if not asks_queries(config.method):
            raise ClarifyError(f"method {method.name!r} asks no queries; selection.selector does not apply")
        if not METHOD_SETTINGS[method.name].reads_setting("selection.selector"):
            raise ClarifyError(f"method {method.name!r} does not pick pairs with a selector; selection.selector "
                               "does not apply")
        selector = make_selector(config.selection.selector, config.selection)
        if selector.needs_embedding and not method.uses_encoder:
            raise ClarifyError(f"selector {selector.name!r} reads embeddings, but method {method.name!r} trains "
                               "no encoder")


def check_source(data: DataSpec) -> None:
    from clarify.tasks import get_task

    spec = get_task(data.task)
    if data.source in SCRIPTED_SOURCES and spec.suite != "metaworld":
        raise ClarifyError(f"task {spec.name}: the {data.source} source covers Metaworld tasks only; use --source sac")
    if data.source == "sac" and sac_generator() is None:
        raise ClarifyError(f"task {spec.name} needs SAC replay-buffer data, and the SAC generator is not available yet")
    if data.source not in (*SCRIPTED_SOURCES, "sac"):
        raise ClarifyError(f"unknown data source {data.source!r}")
