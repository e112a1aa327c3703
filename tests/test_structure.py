"""The house plan holds: imports flow down DESIGN.md's table of rooms, and no module imports another in a cycle."""

import ast
from pathlib import Path

import clarify

PACKAGE = Path(clarify.__file__).parent
FOUNDATION = {"errors", "configs", "seeds", "nets", "runs", "paper_results"}
"""Rooms anything may import: they import nothing of ours but each other's errors."""
BELOW = {
    "errors": set(),
    "seeds": set(),
    "configs": {"errors"},
    "nets": {"errors"},
    "runs": {"errors"},
    "tasks": {"errors"},
    "data": {"tasks"},
    "feedback": {"data"},
    "reward": {"data", "feedback"},
    "embedding": {"data", "feedback"},
    "selection": {"data", "feedback", "reward", "embedding"},
    "policy": {"tasks", "data", "feedback"},
    "methods": {"tasks", "data", "feedback", "reward", "embedding", "selection", "policy"},
    "pipeline": {"tasks", "data", "feedback", "reward", "embedding", "selection", "policy", "methods"},
    "report": {"tasks", "data", "feedback", "reward", "embedding", "selection", "policy", "methods", "pipeline",
               "sweep", "label_app"},
    "sweep": {"tasks", "data", "feedback", "reward", "embedding", "selection", "policy", "methods", "pipeline"},
    "probe": {"tasks", "data", "feedback", "reward", "embedding", "selection", "policy", "methods", "pipeline"},
    "label_app": {"tasks", "data", "feedback", "methods", "pipeline"},
}
"""What each room may import besides the foundation (rooms not listed, such as cli and demo, may import anything)."""


def _modules() -> dict[str, Path]:
    return {
        ".".join(("clarify", *path.relative_to(PACKAGE).with_suffix("").parts)).removesuffix(".__init__"): path
        for path in PACKAGE.rglob("*.py")
    }


def _imports(path: Path) -> set[str]:
    """Every ``clarify.*`` module a file imports, lazily inside functions included."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module == "clarify":  # from clarify import runs
            found |= {f"clarify.{alias.name}" for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("clarify"):
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names if alias.name.startswith("clarify")}
    return found


def _room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "clarify"


def test_imports_flow_down_the_rooms():
    violations = []
    for module, path in _modules().items():
        room = _room(module)
        if room not in BELOW:
            continue
        allowed = BELOW[room] | FOUNDATION | {room}
        if room in FOUNDATION:
            allowed = BELOW[room] | {room}
        for target in _imports(path):
            if _room(target) not in allowed:
                violations.append(f"{module} imports {target}")
    assert not violations, violations


def test_no_import_cycles():
    modules = _modules()
    graph = {m: {t for t in _imports(p) if t in modules and t != m} for m, p in modules.items()}
    state: dict[str, int] = {}
    cycles = []

    def visit(node, stack):
        state[node] = 1
        stack.append(node)
        for nxt in graph[node]:
            if state.get(nxt) == 1:
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, stack)
        stack.pop()
        state[node] = 2

    for node in graph:
        if node not in state:
            visit(node, [])
    assert not cycles, cycles


def test_report_is_imported_only_from_above():
    for module, path in _modules().items():
        if _room(module) in BELOW and _room(module) != "report":
            assert not any(_room(t) == "report" for t in _imports(path)), module


PRIVATE_IMPORTS_BEING_REMOVED = {
    ("clarify.label_app.calibration", "clarify.label_app.service._uvicorn"): "label_app is being edited in parallel",
}
"""Private names one module still takes from another, each with the change that removes it; none may be added."""


def _private_names_used(path: Path) -> set[str]:
    """``clarify.x._name`` for every private name of another module that a file imports or reads as an attribute
    (``from clarify.x import _name``, ``from clarify import x`` then ``x._name``)."""
    modules_bound: dict[str, str] = {}  # local name -> clarify module
    found = set()
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "clarify":
            for alias in node.names:
                if alias.name.startswith("_") and not alias.name.startswith("__"):
                    found.add(f"{node.module}.{alias.name}")
                modules_bound[alias.asname or alias.name] = f"{node.module}.{alias.name}"
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "clarify":
                    modules_bound[alias.asname or alias.name] = alias.name
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and node.attr.startswith("_")
            and not node.attr.startswith("__")
            and isinstance(node.value, ast.Name)
            and node.value.id in modules_bound
        ):
            found.add(f"{modules_bound[node.value.id]}.{node.attr}")
    return found


def test_no_module_imports_another_modules_private_name():
    used = {
        (module, name)
        for module, path in _modules().items()
        for name in _private_names_used(path)
        if not name.startswith(module + ".")
    }
    assert sorted(used - set(PRIVATE_IMPORTS_BEING_REMOVED)) == []
    assert sorted(set(PRIVATE_IMPORTS_BEING_REMOVED) - used) == [], "gone: drop it from PRIVATE_IMPORTS_BEING_REMOVED"
