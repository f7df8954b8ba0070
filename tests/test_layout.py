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


def imports_of(name: str, *, typing: bool = False) -> set[str]:
    """levjax modules that ``name`` imports at its top level or inside functions, relative
    imports resolved; those under ``if TYPE_CHECKING:`` (which never run) only with
    ``typing``."""
    tree = ast.parse(MODULES[name].read_text())
    typing_only = {
        id(n)
        for node in ast.walk(tree)
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING"
        for n in ast.walk(node)
    }
    package = name if MODULES[name].name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if id(node) in typing_only and not typing:
            continue
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # from . import x / from ..m import x
                up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(up + ([base] if base else []))
            out.add(base)
            out |= {f"{base}.{a.name}" for a in node.names}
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


#: The package graph, stated once: each levjax package and the levjax packages it may
#: import directly (top-level and function-level imports alike; its own modules always).
#: It must stay acyclic; docs/design.md renders it (:func:`render_graph`), and
#: :func:`arrows_against_graph` finds every import it does not allow.
GRAPH = {
    "_checks": (),
    "variants": (),
    "_fusion": (),
    "_io": (),
    "_sharding": (),
    "_train": (),
    "_trees": (),
    "_views": (),
    "_groups": ("_checks",),
    "kernels": ("_checks",),
    "linalg": ("_checks",),
    "preprocessing": ("_checks",),
    "_blr": ("linalg",),
    "gp": ("_checks", "_fusion", "_groups", "kernels", "linalg", "preprocessing"),
    "approx": ("_blr", "_checks", "gp", "kernels", "linalg"),
    "leverage": ("_blr", "_checks", "_groups", "_sharding", "approx", "gp", "kernels", "linalg"),
    "selection": ("_checks", "_groups", "gp", "leverage", "linalg"),
    "recipes": (
        *("_checks", "_groups", "approx", "gp", "kernels", "leverage", "preprocessing"),
        "selection",
    ),
    "nn": ("_checks", "_groups", "_io", "_train", "_trees", "kernels", "preprocessing"),
    "expertise": ("_checks", "_train", "_trees", "nn", "preprocessing"),
    "baselines": (
        *("_checks", "_trees", "approx", "expertise", "gp", "kernels", "linalg", "nn"),
        "preprocessing",
    ),
    "sim": ("_checks", "_sharding", "_views"),
    "data": ("_checks", "_io", "_trees", "sim"),
    "evaluate": ("_checks", "sim"),
    "gym": ("_checks", "_trees", "sim"),
    "policies": ("_io", "baselines", "nn", "sim"),
    "experiment": (
        *("_checks", "_io", "approx", "baselines", "data", "evaluate", "expertise", "gp"),
        *("kernels", "nn", "policies", "preprocessing", "recipes", "selection", "sim"),
        *("_trees", "_views", "variants"),
    ),
    "cli": (
        *("_io", "approx", "baselines", "data", "evaluate", "experiment", "kernels"),
        *("linalg", "policies", "recipes", "sim", "variants"),
    ),
}


def package_of(module: str) -> str:
    return module.split(".")[1] if "." in module else module


def arrows_against_graph(graph: dict, allowed: dict = GRAPH) -> list[tuple[str, str]]:
    """``(importer, imported)`` module pairs whose packages' arrow ``allowed`` lacks."""
    bad = []
    for m, deps in graph.items():
        a = package_of(m)
        for dep in sorted(deps):
            b = package_of(dep)
            if b in ("levjax", a):
                continue
            if b not in allowed.get(a, ()):
                bad.append((m, dep))
    return bad


def depths(allowed: dict = GRAPH) -> dict:
    """Each package's depth in the graph: 0 without arrows, else one more than the
    deepest package it may import (the layers a reader sees)."""
    out: dict = {}

    def depth(p):
        if p not in out:
            out[p] = 1 + max((depth(q) for q in allowed[p]), default=-1)
        return out[p]

    for p in allowed:
        depth(p)
    return out


def render_graph(allowed: dict = GRAPH) -> str:
    """The markdown table of ``allowed`` that docs/design.md carries: packages by depth,
    each with the packages it may import."""
    d = depths(allowed)
    lines = ["| depth | package | may import |", "|---|---|---|"]
    for p in sorted(allowed, key=lambda p: (d[p], p)):
        deps = ", ".join(f"`{q}`" for q in sorted(allowed[p])) or "—"
        lines.append(f"| {d[p]} | `{p}` | {deps} |")
    return "\n".join(lines) + "\n"


def test_every_package_is_in_the_graph_and_the_graph_is_acyclic():
    packages = {package_of(m) for m in MODULES} - {"levjax"}
    assert packages == set(GRAPH), sorted(packages ^ set(GRAPH))
    assert all(set(v) <= set(GRAPH) for v in GRAPH.values())
    assert find_cycle({p: set(v) for p, v in GRAPH.items()}) is None


def test_imports_follow_the_graph():
    graph = {m: imports_of(m) for m in MODULES}
    assert arrows_against_graph(graph) == []


def test_graph_check_finds_planted_imports():
    graph = {m: imports_of(m) for m in MODULES}
    graph["levjax.recipes"] = graph["levjax.recipes"] | {"levjax.baselines"}  # upward
    graph["levjax.nn"] = graph["levjax.nn"] | {"levjax.recipes"}  # sideways
    graph["levjax.sim.env"] = graph["levjax.sim.env"] | {"levjax.kernels"}  # not an arrow
    assert set(arrows_against_graph(graph)) == {
        ("levjax.nn", "levjax.recipes"),
        ("levjax.recipes", "levjax.baselines"),
        ("levjax.sim.env", "levjax.kernels"),
    }
    assert find_cycle({p: set(v) for p, v in (GRAPH | {"_checks": ("cli",)}).items()})


def test_design_doc_draws_the_graph():
    text = (ROOT.parent / "docs" / "design.md").read_text()
    start, end = "<!-- package graph -->\n", "<!-- end package graph -->"
    assert start in text and end in text
    drawn = text[text.index(start) + len(start) : text.index(end)]
    assert drawn == render_graph(), "docs/design.md's package graph is stale:\n" + render_graph()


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
    """None of any kind: imports that only type checkers follow count too."""
    graph = {m: imports_of(m, typing=True) for m in MODULES}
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


SCRIPTS = sorted(
    p
    for d in ("benchmarks", "examples")
    for p in (ROOT.parent / d).rglob("*.py")
    if "results" not in p.parts
)


def private_crossings(path: Path, module: str | None) -> list[str]:
    """The ways ``path`` reaches behind another module's back: an underscore name
    imported from a levjax module or read off one (``gp._x``), and a private module
    (``levjax.pkg._m``) imported from outside ``levjax.pkg`` (by a script: any private
    module). ``module`` is the file's own module name (None for a script)."""
    tree = ast.parse(path.read_text())
    own_pkg = None if module is None else module.split(".")[:2]
    bad, bound = [], set()

    def private_module(name: str) -> bool:
        parts = name.split(".")
        hidden = [i for i, p in enumerate(parts) if p.startswith("_") and not p.startswith("__")]
        if not hidden:
            return False
        if module is None:
            return True
        return parts[: hidden[0]] != own_pkg[: hidden[0]]

    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("levjax"):
            for a in node.names:
                full = f"{node.module}.{a.name}"
                if a.name.startswith("_") and not a.name.startswith("__"):
                    if full not in MODULES:
                        bad.append(f"{node.lineno}: imports {a.name} from {node.module}")
                        continue
                if private_module(full if full in MODULES else node.module):
                    bad.append(f"{node.lineno}: imports the private module of {full}")
                bound.add(a.asname or a.name)
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("levjax"):
                    if private_module(a.name):
                        bad.append(f"{node.lineno}: imports the private module {a.name}")
                    bound.add(a.asname or a.name.split(".")[0])
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Name)
            and node.value.id in bound
            and node.attr.startswith("_")
            and not node.attr.startswith("__")
        ):
            bad.append(f"{node.lineno}: reads {node.value.id}.{node.attr}")
    return bad


def test_no_module_reaches_into_another_modules_private_names():
    found = {m: private_crossings(p, m) for m, p in MODULES.items()}
    found |= {str(p.relative_to(ROOT.parent)): private_crossings(p, None) for p in SCRIPTS}
    assert {k: v for k, v in found.items() if v} == {}


def test_private_boundary_check_finds_planted_crossings(tmp_path):
    planted = tmp_path / "planted.py"
    planted.write_text(
        "from levjax.gp._core import lml_jit\n"  # another package's private module
        "from levjax.leverage import _blocks\n"  # the same, as a module
        "from levjax.nn import _model\n"  # the same, from a script's point of view
        "from levjax import gp\n"
        "gp._something\n"  # an underscore attribute of a levjax module
    )
    as_leverage = private_crossings(planted, "levjax.leverage.anything")
    assert [line.split(":")[0] for line in as_leverage] == ["1", "3", "5"]
    assert len(private_crossings(planted, None)) == 4
    assert private_crossings(planted, "levjax.gp.other")[0].startswith("2:")
