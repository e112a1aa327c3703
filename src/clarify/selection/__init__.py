"""Query selectors behind one small interface (``Selector.select``) and their registry."""

from __future__ import annotations

from clarify.configs import SelectionConfig
from clarify.errors import ClarifyError
from clarify.selection.base import DisagreementSelector, UniformSelector
from clarify.selection.rejection import DensitySelector, RejectionSelector
from clarify.selection.types import SelectionContext, SelectionResult, Selector

SELECTORS: dict[str, type] = {
    cls.name: cls for cls in (UniformSelector, DisagreementSelector, RejectionSelector, DensitySelector)
}


def make_selector(name: str, config: SelectionConfig) -> Selector:
    if name not in SELECTORS:
        raise ClarifyError(f"unknown selector {name!r}; known: {', '.join(SELECTORS)}")
    return SELECTORS[name](config)


__all__ = ["SELECTORS", "SelectionContext", "SelectionResult", "Selector", "make_selector"]
