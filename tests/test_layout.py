"""The package layout: no import cycle, ``__all__`` everywhere, light imports."""

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "levjax"


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in sorted(ROOT.rglob("*.py"))}


def imports_of(name: str) -> set[str]:
    """levjax modules that ``name`` imports at its top level or inside functions."""
    tree = ast.parse(MODULES[name].read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
    return {m for m in out if m in MODULES and m != name}


def find_cycle(graph: dict) -> list | None:
    state, stack = {}, []

    def visit(u):
        state[u] = 1
        stack.append(u)
        for v in sorted(graph[u]):
            if state.get(v) == 1:
                return stack[stack.index(v) :] + [v]
            if v not in state and (c := visit(v)):
                return c
        state[u] = 2
        stack.pop()
        return None

    for u in sorted(graph):
        if u not in state and (c := visit(u)):
            return c
    return None


#: The layer order (levjax/__init__.py, docs/design.md): a package imports only packages
#: of lower layers and its own modules, never one of its own layer or above.
LAYERS = (
    ("_checks", "_fusion", "_io", "_sharding", "_train", "kernels", "linalg", "preprocessing"),
    ("gp",),
    ("approx",),
    ("leverage",),
    ("selection",),
    ("recipes", "nn"),
    ("expertise",),
    ("baselines",),
    ("sim",),
    ("data", "evaluate", "policies", "gym"),
    ("experiment",),
    ("cli",),
)
LAYER = {pkg: i for i, layer in enumerate(LAYERS) for pkg in layer}


def package_of(module: str) -> str:
    return module.split(".")[1] if "." in module else module


def arrows_against_layers(graph: dict) -> list[tuple[str, str]]:
    """``(importer, imported)`` module pairs whose packages break :data:`LAYERS`."""
    bad = []
    for m, deps in graph.items():
        a = package_of(m)
        for dep in sorted(deps):
            b = package_of(dep)
            if b in ("levjax", a):
                continue
            if b not in LAYER or a not in LAYER or LAYER[b] >= LAYER[a]:
                bad.append((m, dep))
    return bad


def test_every_package_has_a_layer():
    packages = {package_of(m) for m in MODULES} - {"levjax"}
    assert packages <= set(LAYER), sorted(packages - set(LAYER))


def test_imports_follow_the_layers():
    graph = {m: imports_of(m) for m in MODULES}
    assert arrows_against_layers(graph) == []


def test_layer_check_finds_a_planted_upward_import():
    graph = {m: imports_of(m) for m in MODULES}
    graph["levjax.recipes"] = graph["levjax.recipes"] | {"levjax.baselines"}  # upward
    graph["levjax.nn"] = graph["levjax.nn"] | {"levjax.recipes"}  # within one layer
    assert set(arrows_against_layers(graph)) == {
        ("levjax.nn", "levjax.recipes"),
        ("levjax.recipes", "levjax.baselines"),
    }


def test_recipes_load_no_learner():
    code = (
        "import sys, levjax.recipes; "
        "print(sorted(m for m in sys.modules if m in ('levjax.baselines', 'levjax.nn')))"
    )
    assert run_fresh(code) == "[]"


def test_cycle_finder_finds_a_planted_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycle():
    graph = {m: imports_of(m) for m in MODULES}
    # importing a submodule also runs its packages' __init__ (except the packages that
    # contain the importer, which are already running): count those edges too
    for m in list(graph):
        for dep in list(graph[m]):
            parts = dep.split(".")
            parents = {".".join(parts[:i]) for i in range(1, len(parts))}
            graph[m] |= {q for q in parents if not (m + ".").startswith(q + ".")}
    cycle = find_cycle(graph)
    assert cycle is None, " -> ".join(cycle)


@pytest.mark.parametrize("name", sorted(MODULES))
def test_every_module_has_all_and_its_names_exist(name):
    mod = importlib.import_module(name)
    assert hasattr(mod, "__all__"), f"{name} has no __all__"
    missing = [n for n in mod.__all__ if not hasattr(mod, n)]
    assert not missing, f"{name}.__all__ names missing attributes: {missing}"


def run_fresh(code: str) -> str:
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True
    )
    return out.stdout.strip()


def test_top_level_exposes_subpackages_lazily():
    code = (
        "import sys, levjax; before = 'jax' in sys.modules; f = levjax.gp.posterior; "
        "print(before, callable(f), 'levjax.experiment' in sys.modules)"
    )
    assert run_fresh(code) == "False True False"


def test_figures_import_no_learner():
    code = (
        "import sys, levjax.experiment.figures; "
        "print(sorted(m for m in sys.modules if m.startswith('levjax.')))"
    )
    loaded = eval(run_fresh(code))
    assert "levjax.experiment.figures" in loaded
    for heavy in ("levjax.leverage", "levjax.nn", "levjax.gp", "levjax.baselines"):
        assert heavy not in loaded, loaded
