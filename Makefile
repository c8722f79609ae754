# Two commands on a fresh machine with Python 3.11 and a C compiler:
#   make demo   -- the 6-DOF adaptive-like control demo (identification + GPI tracking)
#   make test   -- the whole test suite
#   make docs   -- the HTML reference (docs/_build/html/index.html)
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test bench docs lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/msd-casadi demo --out demo_out

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) -m pip install --quiet -e ".[test,bench]"
	$(PY) benchmarks/run.py

# the HTML reference in docs/_build/html (executes the notebooks; warnings are errors)
docs: $(STAMP)
	$(PY) -m pip install --quiet -e ".[docs]"
	$(PY) docs/build.py docs/_build --jobs 2

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

clean:
	rm -rf $(VENV) demo_out bench_out docs/_build .pytest_cache
