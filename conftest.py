"""Collection rules for every pytest run in this repository, ``pytest --doctest-modules
levjax`` included: a module whose examples need an optional extra says so in
``__doctest_requires__`` (a tuple of top-level module names), and without them its
examples are skipped, and a module that cannot even be imported without them is not
collected, instead of failing the run. ``tests/test_doctests.py`` reads the same
attribute (``doctest_requirements``)."""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import pytest

__all__ = ["doctest_requirements", "missing"]


def doctest_requirements(path: Path) -> tuple[str, ...]:
    """The ``__doctest_requires__`` a module's source assigns (read without importing it)."""
    try:
        tree = ast.parse(path.read_text())
    except (OSError, SyntaxError, ValueError):
        return ()
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == "__doctest_requires__" for t in node.targets
        ):
            return tuple(ast.literal_eval(node.value))
    return ()


def missing(names) -> list[str]:
    """Those of ``names`` that cannot be imported here."""
    out = []
    for name in names:
        try:
            found = importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):
            found = False
        if not found:
            out.append(name)
            continue
        try:
            importlib.import_module(name)
        except ImportError:
            out.append(name)
    return out


def pytest_ignore_collect(collection_path: Path, config):
    """Leave out a levjax module that imports a missing extra at module level."""
    if collection_path.suffix != ".py" or "levjax" not in collection_path.parts:
        return None
    source = doctest_requirements(collection_path)
    if source and missing(source) and _imports_at_top(collection_path, source):
        return True
    return None


def _imports_at_top(path: Path, names) -> bool:
    tree = ast.parse(path.read_text())
    for node in tree.body:
        if isinstance(node, ast.Import) and any(a.name.split(".")[0] in names for a in node.names):
            return True
        if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] in names:
            return True
    return False


def pytest_collection_modifyitems(config, items):
    """Skip the examples of a module whose ``__doctest_requires__`` are missing."""
    for item in items:
        if type(item).__name__ != "DoctestItem":
            continue
        absent = missing(doctest_requirements(Path(str(item.fspath))))
        if absent:
            item.add_marker(pytest.mark.skip(reason=f"needs {', '.join(absent)}"))
