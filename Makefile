# Every target creates .venv from nothing when it is missing (only python3 is needed).
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.levjax-installed
OUT    ?= out
# the suite in two processes, whole files per process (module fixtures compile once)
PYTEST_PROCS ?= -n 2 --dist loadfile

.PHONY: demo examples reproduce tables test test-all test-large bench docs lint format clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[plot,progress,dev,docs,gym,bench,minari,box2d]'
	touch $(STAMP)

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
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy
	$(VENV)/bin/mkdocs build --strict --quiet --site-dir $(OUT)/site
	OPENBLAS_NUM_THREADS=1 $(PY) -m pytest -q $(PYTEST_PROCS) --durations=15

# the API reference and design notes, as a static site in $(OUT)/site
docs: $(STAMP)
	$(VENV)/bin/mkdocs build --strict --site-dir $(OUT)/site

# every test, the slow ones under the `large` marker included (pyproject.toml says why each
# is there), under XLA's default code generation (make test compiles for speed: conftest.py)
test-all: $(STAMP)
	LEVJAX_TEST_XLA_FLAGS= OPENBLAS_NUM_THREADS=1 $(PY) -m pytest -q $(PYTEST_PROCS) --durations=15 -m ''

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
	rm -rf $(VENV) $(OUT) .pytest_cache .ruff_cache
