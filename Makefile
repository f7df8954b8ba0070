# Every target creates .venv from nothing when it is missing (only python3 >= 3.11 is needed).
# What it installs is exactly locks/levjax.txt (every package pinned, with its hashes), so a
# tool's or a library's next release cannot change what `make test` runs; `make lock`
# regenerates the lock from pyproject.toml's ranges (docs/guide.md, "Installs").
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.levjax-installed
OUT    ?= out
EXTRAS := plot,progress,dev,docs,gym,bench,minari,box2d,highway
LOCK   := locks/levjax.txt
# uv (itself locked, in locks/uv.txt) resolves and installs; it lives in its own venv
TOOLS  := .venv-tools
UV     := $(TOOLS)/bin/uv
# the suite in two processes, whole files per process (module fixtures compile once), the
# longest files first (tests/conftest.py, LONGEST_FIRST) instead of xdist's order by test count
PYTEST_PROCS ?= -n 2 --dist loadfile --no-loadscope-reorder
# Python writes bytecode even where the environment says not to (PYTHONDONTWRITEBYTECODE,
# which some machines set): otherwise every interpreter the suite starts compiles levjax's
# sources and pytest rewrites every test module again (measured: collection 8.8 -> 5.8 s a
# process); the files go to the checkout's __pycache__/ folders, which git ignores
PYTEST := OPENBLAS_NUM_THREADS=1 PYTHONDONTWRITEBYTECODE= $(PY) -m pytest -q $(PYTEST_PROCS) --durations=15

.PHONY: demo examples reproduce tables test test-all test-large test-newest test-oldest \
	check bench docs lint format lock clean

$(UV): locks/uv.txt
	$(PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 11) and "levjax needs Python >= 3.11; this is " + sys.version.split()[0])'
	$(PYTHON) -m venv $(TOOLS)
	$(TOOLS)/bin/python -m pip install --quiet --require-hashes --no-deps -r locks/uv.txt
	touch $(UV)

# the venv from the lock: exactly its packages (uv pip sync removes anything else), then
# levjax itself, editable, built with the lock's hatchling. Compiled to bytecode once, at
# install, as pip does (uv does not by default): where PYTHONDONTWRITEBYTECODE is set, every
# interpreter would otherwise compile jax, flax and numpy from source again (measured: an
# import of levjax 3.5 -> 2.0 s; the suite starts 2 workers and ~12 interpreters)
$(STAMP): $(LOCK) pyproject.toml Makefile $(UV)
	test -x $(PY) || $(UV) venv --quiet --python $(PYTHON) $(VENV)
	$(UV) pip sync --quiet --python $(PY) --require-hashes --compile-bytecode $(LOCK)
	$(UV) pip install --quiet --python $(PY) --no-deps --no-build-isolation -e .
	touch $(STAMP)

# the lock, from pyproject.toml's ranges (newest releases they allow, for Python >= 3.11 on
# every platform), the build backend included
lock: $(UV)
	$(UV) pip compile pyproject.toml locks/build.in -c locks/constraints.txt --all-extras --universal \
	  --python-version 3.11 --generate-hashes --upgrade --quiet -o $(LOCK)
	$(UV) pip compile locks/uv.in --universal --python-version 3.11 --generate-hashes \
	  --upgrade --quiet -o locks/uv.txt

demo: $(STAMP)
	$(VENV)/bin/levjax demo --out $(OUT)/demo

examples: $(STAMP)
	$(PY) examples/toy_regression.py --out $(OUT)
	$(PY) examples/driving.py --out $(OUT)

reproduce: $(STAMP)
	$(VENV)/bin/levjax reproduce --scale paper --out $(OUT)/paper

# README.md's result tables, regenerated from the results committed in examples/results/
tables: $(STAMP)
	$(PY) examples/results/tables.py

test: $(STAMP)
	$(MAKE) --no-print-directory check VENV=$(VENV)

# the lint, the type check, the docs and the suite in the venv $(VENV)
check:
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy
	$(VENV)/bin/mkdocs build --strict --quiet --site-dir $(OUT)/site
	$(PYTEST)

# the same checks with the newest releases pyproject.toml's ranges allow today (not the
# lock), in their own venv: a new release that breaks levjax shows here before users meet
# it; then `make lock` takes it in once it passes
test-newest: $(UV)
	rm -rf .venv-newest
	$(UV) venv --quiet --python $(PYTHON) .venv-newest
	$(UV) pip install --quiet --python .venv-newest/bin/python --upgrade --compile-bytecode \
	  -e '.[$(EXTRAS)]'
	$(MAKE) --no-print-directory check VENV=.venv-newest

# the suite with levjax's own dependencies (jax, flax, optax, numpy, threadpoolctl) at the
# lower bounds pyproject.toml claims (locks/floors.py), the test tools and extras the newest
# releases that fit them
test-oldest: $(UV)
	rm -rf .venv-oldest
	$(UV) venv --quiet --python $(PYTHON) .venv-oldest
	$(PYTHON) locks/floors.py > .venv-oldest/floors.txt
	$(UV) pip install --quiet --python .venv-oldest/bin/python -c .venv-oldest/floors.txt --compile-bytecode \
	  -e '.[$(EXTRAS)]'
	OPENBLAS_NUM_THREADS=1 .venv-oldest/bin/python -m pytest -q $(PYTEST_PROCS)

# the API reference and design notes, as a static site in $(OUT)/site
docs: $(STAMP)
	$(VENV)/bin/mkdocs build --strict --site-dir $(OUT)/site

# every test, the slow ones under the `large` marker included (pyproject.toml says why each
# is there), under XLA's default code generation (make test compiles for speed: conftest.py)
test-all: $(STAMP)
	LEVJAX_TEST_XLA_FLAGS= $(PYTEST) -m ''

test-large: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(PY) -m pytest -q -m large

bench: $(STAMP)
	$(PY) benchmarks/gp_lml.py --quick
	$(PY) benchmarks/leverage.py --quick
	$(PY) benchmarks/simulator.py --quick
	$(PY) benchmarks/training.py --quick
	$(PY) benchmarks/gym_env.py --quick
	$(PY) benchmarks/expertise.py --quick
	$(PY) benchmarks/scale.py --quick

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

clean:
	rm -rf $(VENV) $(TOOLS) .venv-newest .venv-oldest $(OUT) .pytest_cache .ruff_cache
