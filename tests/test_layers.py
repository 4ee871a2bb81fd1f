"""The package's layering, read from its source (``ast``): no import cycle, no module reading another
module's private names, no JAX private module."""

from __future__ import annotations

import ast
import os

import pytest

ROOT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "jaxsusp")
#: NamedTuple's public API, which is spelled with an underscore
NAMEDTUPLE_API = {"_replace", "_asdict", "_fields", "_make", "_field_defaults"}


def _modules() -> dict[str, str]:
    """Every module of the package: dotted name -> file."""
    out = {}
    for folder, _, files in os.walk(ROOT):
        for f in files:
            if f.endswith(".py"):
                path = os.path.join(folder, f)
                name = os.path.relpath(path, os.path.dirname(ROOT))[:-3].replace(os.sep, ".")
                out[name[: -len(".__init__")] if name.endswith(".__init__") else name] = path
    return out


MODULES = _modules()
TREES = {name: ast.parse(open(path).read(), path) for name, path in MODULES.items()}


def _package(module: str) -> str:
    """The package a module belongs to (a package's ``__init__`` belongs to itself)."""
    return module if MODULES[module].endswith("__init__.py") else module.rsplit(".", 1)[0]


def _target(module: str, node: ast.ImportFrom) -> str:
    """The absolute module name of a ``from ... import`` (relative levels resolved)."""
    if not node.level:
        return node.module or ""
    parts = _package(module).split(".")
    base = ".".join(parts[: len(parts) - node.level + 1])
    return f"{base}.{node.module}" if node.module else base


def _imports(module: str):
    """``(line, imported module, name or None)`` for every import in ``module``, local ones included."""
    for node in ast.walk(TREES[module]):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name, None
        elif isinstance(node, ast.ImportFrom):
            target = _target(module, node)
            for a in node.names:
                yield node.lineno, target, a.name


def _graph() -> dict[str, set[str]]:
    """The package's modules -> the package modules each imports (at module level or in a function)."""
    edges = {m: set() for m in MODULES}
    for m in MODULES:
        for _, target, name in _imports(m):
            sub = f"{target}.{name}" if name else None
            if sub in MODULES:
                edges[m].add(sub)                 # ``from . import road``: the module road
            elif target in MODULES:
                edges[m].add(target)
    return edges


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def _siblings(module: str, target: str) -> bool:
    """Whether ``target`` is ``module``'s own subpackage or a module of it (below the top level)."""
    package = _package(module)
    return package != "jaxsusp" and (target == package or target.startswith(package + "."))


def _defined(tree: ast.Module) -> set[str]:
    """The names a module defines itself: functions, classes, assigned names and attributes, keywords."""
    names = set()
    for n in ast.walk(tree):
        if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(n.name)
        elif isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store):
            names.add(n.id)
        elif isinstance(n, ast.Attribute) and isinstance(n.ctx, ast.Store):
            names.add(n.attr)
        elif isinstance(n, ast.keyword) and n.arg:
            names.add(n.arg)
    return names


def test_the_import_graph_has_no_cycle():
    edges = _graph()
    # a package's __init__ importing its own submodules is no cycle: a submodule's import of its
    # package runs the __init__ first in any case
    for m in MODULES:
        edges[m] = {t for t in edges[m] if not (MODULES[m].endswith("__init__.py") and t.startswith(m + "."))}
    state, path, cycles = {}, [], []

    def visit(m):
        state[m] = "open"
        path.append(m)
        for t in sorted(edges[m]):
            if state.get(t) == "open":
                cycles.append(" -> ".join(path[path.index(t):] + [t]))
            elif t not in state:
                visit(t)
        path.pop()
        state[m] = "done"

    for m in sorted(MODULES):
        if m not in state:
            visit(m)
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_params_sits_below_the_model():
    edges = _graph()
    assert not edges["jaxsusp.params"] & {"jaxsusp.model", "jaxsusp.integrate", "jaxsusp.simulate"}


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_private_name_of_another_module(module):
    """A module reads only public names of the package's other modules (``from .x import _y``,
    ``x._y``, ``obj._y`` for a name it does not define), except among the modules of its own
    subpackage (``jaxsusp.native.*``): those share their internals."""
    tree = TREES[module]
    aliases, found = {}, []
    for line, target, name in _imports(module):
        if not target.startswith("jaxsusp") or name is None:
            continue
        sub = f"{target}.{name}"
        if sub in MODULES:
            aliases[name] = sub
        if _private(name) and sub not in MODULES and not _siblings(module, target):
            found.append(f"line {line}: from {target} import {name}")
    defined = _defined(tree)
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Attribute) and _private(node.attr)) or node.attr in NAMEDTUPLE_API:
            continue
        owner = node.value.id if isinstance(node.value, ast.Name) else None
        if owner in ("self", "cls"):
            continue
        if owner in aliases:
            if not _siblings(module, aliases[owner]):
                found.append(f"line {node.lineno}: {aliases[owner]}.{node.attr}")
        elif node.attr not in defined:
            found.append(f"line {node.lineno}: {ast.unparse(node)} (a name this module does not define)")
    assert not found, f"{module} reads private names of other modules:\n" + "\n".join(found)


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_jax_private_module(module):
    found = [f"line {line}: {target}" for line, target, _ in _imports(module)
             if target == "jax._src" or target.startswith("jax._src.")]
    found += [f"line {node.lineno}: {ast.unparse(node)}" for node in ast.walk(TREES[module])
              if isinstance(node, ast.Attribute) and node.attr == "_src"]
    assert not found, f"{module} uses JAX's private modules:\n" + "\n".join(found)
