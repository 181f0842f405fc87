"""The package's layers (see ``permqn/__init__.py``): each imports only the layers below it, no two
modules import each other (directly or through others), and no module imports another module's
private (``_name``) names. Read off the source with :mod:`ast`, lazy imports included."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "permqn"
#: Lowest first; a module may import its own layer and those before it.
LAYERS = ("common", "world", "paper", "envs", "planners", "evaluation", "learners", "cli")
#: The documented public modules (re-exports) sit above every layer; nothing inside imports them.
FACADES = ("permqn", "permqn.maps", "permqn.rewards", "permqn.replay", "permqn.memory", "permqn.gym",
           "permqn.pettingzoo")


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


MODULES = _modules()


def _imports(name: str) -> list[tuple[str, list[str], int]]:
    """``(module, imported names, line)`` for every ``permqn`` import in a module."""
    tree = ast.parse(MODULES[name].read_text())
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, [], node.lineno) for a in node.names if a.name.startswith("permqn")]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("permqn"):
            names = []
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                if sub in MODULES:  # ``from permqn.world import kernels`` imports a module
                    found.append((sub, [], node.lineno))
                else:
                    names.append(a.name)
            if names:
                found.append((node.module, names, node.lineno))
    return found


def _layer(name: str) -> int:
    if name in FACADES:
        return len(LAYERS)
    return LAYERS.index(name.split(".")[1])


def test_every_module_is_in_a_layer():
    for name in MODULES:
        assert name in FACADES or name.split(".")[1] in LAYERS, f"{name}: in no layer of permqn/__init__.py"


@pytest.mark.parametrize("name", sorted(n for n in MODULES if n not in FACADES))
def test_imports_only_lower_layers_and_no_private_names(name):
    for module, names, line in _imports(name):
        assert module in MODULES, f"{name}:{line} imports {module}, which does not exist"
        assert module not in FACADES, f"{name}:{line} imports the public re-export {module}: import its layer's module"
        assert _layer(module) <= _layer(name), (
            f"{name}:{line} imports {module}: layer {LAYERS[_layer(module)]} is above {LAYERS[_layer(name)]}")
        private = [n for n in names if n.startswith("_")]
        assert not private, f"{name}:{line} imports private names {private} from {module}"


def _private_module_attributes(name: str) -> list[str]:
    """``module._name`` reads of an imported permqn module (``kernels._njit`` and the like)."""
    tree = ast.parse(MODULES[name].read_text())
    aliases = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("permqn"):
            for a in node.names:
                if f"{node.module}.{a.name}" in MODULES:
                    aliases[a.asname or a.name] = f"{node.module}.{a.name}"
    return [f"{aliases[n.value.id]}.{n.attr} (line {n.lineno})" for n in ast.walk(tree)
            if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name) and n.value.id in aliases
            and n.attr.startswith("_") and not n.attr.startswith("__")]


@pytest.mark.parametrize("name", sorted(MODULES))
def test_no_private_attribute_of_another_module(name):
    assert not _private_module_attributes(name), f"{name} reads private names: {_private_module_attributes(name)}"


def test_no_import_cycles():
    graph = {n: {m for m, _, _ in _imports(n) if m in MODULES and m != n} for n in MODULES}
    # a package's __init__ is imported with each of its submodules: not an edge back
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                cycle = stack[stack.index(m):] + [m]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)
