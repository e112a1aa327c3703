"""Config helpers: field docs for ``--help``, nested dict overrides for profiles, JSON round trips.

Each config dataclass documents a field with a docstring on the line after it (or a trailing
comment); ``field_docs`` reads those from the source so ``--help`` shows them.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import textwrap
import typing
from functools import lru_cache
from typing import Any

from clarify.errors import ClarifyError


@lru_cache(maxsize=None)
def field_docs(cls: type) -> dict[str, str]:
    """Map field name → its one-line doc (attribute docstring or trailing comment)."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    lines = source.splitlines()
    body = ast.parse(source).body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, following in zip(body, body[1:] + [None]):
        if not isinstance(node, ast.AnnAssign) or not isinstance(node.target, ast.Name):
            continue
        name = node.target.id
        if (
            isinstance(following, ast.Expr)
            and isinstance(following.value, ast.Constant)
            and isinstance(following.value.value, str)
        ):
            docs[name] = " ".join(following.value.value.split())
        elif "#" in lines[node.lineno - 1]:
            docs[name] = lines[node.lineno - 1].split("#", 1)[1].strip()
    return docs


def to_dict(config: Any) -> dict:
    return dataclasses.asdict(config)


def _coerce(value: Any, annotation: Any, where: str) -> Any:
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        if value is None and type(None) in args:
            return None
        annotation = next(a for a in args if a is not type(None))
    try:
        if annotation is bool:
            if isinstance(value, str):
                if value.lower() in ("1", "true", "yes", "on"):
                    return True
                if value.lower() in ("0", "false", "no", "off"):
                    return False
                raise ValueError(value)
            return bool(value)
        if annotation in (int, float, str):
            if annotation is int and isinstance(value, float) and not value.is_integer():
                raise ValueError(value)
            result = annotation(value)
            if annotation is float and value is None:
                raise ValueError(value)
            return result
    except (TypeError, ValueError):
        raise ClarifyError(f"{where}: cannot use {value!r} as {getattr(annotation, '__name__', annotation)}") from None
    return value


def apply_overrides(config: Any, overrides: dict, where: str = "config") -> Any:
    """A copy of a (nested) config dataclass with ``overrides`` applied; unknown keys are errors."""
    hints = typing.get_type_hints(type(config))
    changes = {}
    names = {f.name for f in dataclasses.fields(config)}
    for key, value in overrides.items():
        if key not in names:
            raise ClarifyError(f"{where}: unknown setting {key!r}; known: {', '.join(sorted(names))}")
        current = getattr(config, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ClarifyError(f"{where}.{key}: expected a mapping of settings")
            changes[key] = apply_overrides(current, value, f"{where}.{key}")
        else:
            changes[key] = _coerce(value, hints[key], f"{where}.{key}")
    return dataclasses.replace(config, **changes)


def flat_fields(config: Any, prefix: str = "") -> list[tuple[str, Any, Any, str]]:
    """``(dotted_name, default, annotation, doc)`` for every leaf field of a nested config."""
    out = []
    hints = typing.get_type_hints(type(config))
    docs = field_docs(type(config))
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            out.extend(flat_fields(value, name + "."))
        else:
            out.append((name, value, hints[f.name], docs.get(f.name, "")))
    return out


def nest(dotted: dict[str, Any]) -> dict:
    """``{"a.b": 1}`` → ``{"a": {"b": 1}}``."""
    out: dict = {}
    for key, value in dotted.items():
        node = out
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    return out

