"""Query selectors behind one small interface (``Selector.select``)."""

from clarify.selection.base import SelectionConfig, SelectionContext, SelectionResult, Selector, make_selector

__all__ = ["SelectionConfig", "SelectionContext", "SelectionResult", "Selector", "make_selector"]
