# Two commands on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/companion demo --out out/demo

lint: $(STAMP)
	$(PY) -m ruff check companion sim_bridge tools tests
	$(PY) -m ruff format --check companion sim_bridge tools tests
	$(PY) -m mypy

test: $(STAMP) lint
	$(PY) -m pytest

bench: $(STAMP)
	$(VENV)/bin/companion bench tick

clean:
	rm -rf $(VENV) out .pytest_cache .mypy_cache .ruff_cache
