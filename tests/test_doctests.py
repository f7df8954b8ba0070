"""The examples in the public docstrings run and print what they say, in float32: JAX's
default, as a reader who pastes them runs them. The suite's process is float64, so
``tests/test_float32.py::test_the_float32_pass`` reruns this module (with that one) in a
fresh interpreter with x64 off, where the examples run (once: their float64 run would
only repeat the compilations).

Every module of the package is searched (no hand list to forget one); the main modules
must hold examples."""

import doctest
import importlib
import pkgutil

import jax
import pytest

import levjax

MUST_HAVE = {
    "levjax.kernels",
    "levjax.gp",
    "levjax.linalg",
    "levjax.approx",
    "levjax.leverage",
    "levjax.selection",
    "levjax.nn",
    "levjax.baselines",
    "levjax.evaluate",
    "levjax.policies",
    "levjax.recipes",
    "levjax.preprocessing",
}


def _with_examples():
    """``(name, module)`` of every importable levjax module whose docstrings hold
    examples (a module needing a missing optional extra is left out)."""
    finder = doctest.DocTestFinder(exclude_empty=True)
    names = [levjax.__name__]
    names += [m.name for m in pkgutil.walk_packages(levjax.__path__, prefix="levjax.")]
    found = {}
    for name in sorted(names):
        try:
            module = importlib.import_module(name)
        except ImportError:  # e.g. levjax.gym without gymnasium
            continue
        if _absent(getattr(module, "__doctest_requires__", ())):  # examples need an extra
            continue
        if sum(len(t.examples) for t in finder.find(module, name)):
            found[name] = module
    return found


def _absent(names) -> list[str]:
    out = []
    for name in names:
        try:
            importlib.import_module(name)
        except ImportError:
            out.append(name)
    return out


MODULES = _with_examples()


@pytest.mark.skipif(jax.config.jax_enable_x64, reason="runs in the float32 interpreter")
@pytest.mark.parametrize("name", sorted(MODULES))
def test_docstring_examples(name):
    result = doctest.testmod(MODULES[name], optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0


def test_the_main_modules_have_examples():
    """Each of :data:`MUST_HAVE` (a module, or a package whose modules hold the code)."""

    def covered(name):
        return any(m == name or m.startswith(name + ".") for m in MODULES)

    assert [m for m in sorted(MUST_HAVE) if not covered(m)] == []


def test_doctest_modules_collect_without_the_optional_extras(tmp_path):
    """``pytest --doctest-modules levjax`` in an environment without the extras (the
    examples of the modules that need them selected): the examples that need one are
    skipped (the root conftest.py reads
    ``__doctest_requires__``) and a module that imports one is left out, instead of
    failing the run. The extras are hidden by modules of the same name that raise."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    for name in ("minari", "gymnasium"):
        (tmp_path / f"{name}.py").write_text(f"raise ImportError('{name} is hidden')\n")
    root = Path(__file__).resolve().parent.parent
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "--doctest-modules",
            *("-q", "-rs", "-p", "no:cacheprovider", "-p", "no:xdist"),
            *("levjax", "-k", "from_minari or gym"),
        ],
        capture_output=True,
        text=True,
        cwd=root,
        env=dict(os.environ, PYTHONPATH=str(tmp_path), LEVJAX_TEST_X64="0"),
        timeout=600,
    )
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    assert "error" not in run.stdout.lower().splitlines()[-1], run.stdout[-2000:]
    assert "needs minari, gymnasium" in run.stdout, run.stdout[-2000:]


def test_the_readme_tour_calls_the_api_as_it_is():
    """README.md's tour (too slow for the suite to run: it collects and rates 4,000
    demonstrations) calls only names that exist, with arguments their signatures bind,
    and a learner only with options it takes: a renamed function or option fails here."""
    import ast
    import inspect
    import re
    from pathlib import Path

    from levjax import baselines

    text = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    tree = ast.parse(code)
    modules = {
        a.asname or a.name: importlib.import_module(f"levjax.{a.name}")
        for node in ast.walk(tree)
        if isinstance(node, ast.ImportFrom) and node.module == "levjax"
        for a in node.names
    }
    checked = 0
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)):
            continue
        owner = node.func.value
        if not (isinstance(owner, ast.Name) and owner.id in modules):
            continue
        fn = getattr(modules[owner.id], node.func.attr)  # AttributeError: renamed
        kwargs = {k.arg: None for k in node.keywords if k.arg}
        inspect.signature(fn).bind(*[None] * len(node.args), **kwargs)  # TypeError: changed
        if fn is baselines.make_policy and isinstance(node.args[0], ast.Constant):
            spec = baselines.get_learner(node.args[0].value)
            assert set(kwargs) - {"key"} <= set(spec.options), kwargs
        checked += 1
    assert checked >= 6
