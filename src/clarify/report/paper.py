"""``clarify report --paper``: the paper's number for each table cell and how it is printed beside ours.

The numbers are ``clarify.paper_results`` (transcribed from the paper); each lookup takes a cell's
coordinates and returns (mean, std) as the paper prints them, std None where the paper gives none
(Table 3), or None where the paper has no such cell.
"""

from __future__ import annotations

from collections.abc import Iterable

from clarify.paper_results import TABLE1, TABLE2, TABLE2_NOTES, TABLE3, TABLE4, TABLE6

Reference = tuple[float, float | None]
"""(mean, std) of a paper cell; std None where the paper prints none."""


def table1_reference(skip: float | None, method: str, task: str) -> Reference | None:
    if method == "iql-gt":  # the paper's IQL row: the true reward, no skip rate
        return TABLE1[None]["iql-gt"].get(task)
    return TABLE1.get(skip, {}).get(method, {}).get(task)


def table3_reference(skip: float | None, method: str, task: str) -> Reference | None:
    value = TABLE3.get(method, {}).get(task) if skip == 0.5 else None
    return (value, None) if value is not None else None


def table2_reference(skip: float, task: str, method: str, budget: int) -> Reference | None:
    """Table 2 is at skip rate 0.5 only."""
    return TABLE2.get(task, {}).get(method, {}).get(budget) if skip == 0.5 else None


def table2_notes(methods: Iterable[str]) -> list[str]:
    """The caveats on the paper's Table 2 numbers of ``methods`` (those whose numbers a table prints)."""
    return [TABLE2_NOTES[m] for m in sorted(methods) if m in TABLE2_NOTES]


def table4_reference(selector: str, task: str) -> Reference | None:
    return TABLE4.get(selector, {}).get(task)


def table6_reference(losses: tuple[bool, bool], task: str) -> Reference | None:
    return TABLE6.get(losses, {}).get(task)


def beside(reference: Reference, suffix: str = "") -> str:
    """The paper's number as a cell prints it after ours: `` (paper 77.50 ± 7.37)``."""
    mean, std = reference
    spread = f" ± {std:.2f}" if std is not None else ""  # as printed in the paper
    return f" (paper {mean:.2f}{suffix}{spread})"
