"""The examples in the public docstrings run and print what they say, in float64 (the
suite's setting) and in float32 (JAX's default, which the README promises works too).

Every module of the package is searched (no hand list to forget one); a module whose
docstrings hold no example is skipped, and at least the main ones must hold one."""

import doctest
import importlib
import pkgutil

import jax
import pytest

import levjax

OPTIONAL = {"levjax.gym": "gymnasium"}


def _modules():
    names = [levjax.__name__]
    for info in pkgutil.walk_packages(levjax.__path__, prefix="levjax."):
        names.append(info.name)
    return sorted(names)


def _examples(module) -> int:
    finder = doctest.DocTestFinder(exclude_empty=True)
    return sum(len(t.examples) for t in finder.find(module, module.__name__))


MODULES = _modules()
MUST_HAVE = [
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
]


@pytest.mark.parametrize("x64", [True, False], ids=["float64", "float32"])
@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name, x64):
    if name in OPTIONAL:
        pytest.importorskip(OPTIONAL[name])
    module = importlib.import_module(name)
    if not _examples(module):
        if name in MUST_HAVE:
            pytest.fail(f"{name} has no docstring example")
        pytest.skip("no examples")
    with jax.enable_x64(x64):
        result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0 and result.failed == 0


def test_every_main_module_is_searched():
    assert set(MUST_HAVE) <= set(MODULES)
