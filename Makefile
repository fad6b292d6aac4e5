# Two commands a user needs (see README): `make demo` and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup demo test lint networks bench clean

setup: $(STAMP)

# torch first, pinned to the CPU build on this machine's disk; the range in pyproject then adds nothing.
$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

demo: setup
	$(VENV)/bin/tsdit-sumo run networks/grid/grid.sumocfg --policy tsdit --learned all --steps 600 --out runs/demo

test: setup
	$(VENV)/bin/python -m pytest -q

lint: setup
	$(VENV)/bin/ruff check bridge model tools tests

networks: setup
	$(PY) tools/make_networks.py

bench: setup
	$(PY) tools/bench.py --out runs/bench.json

clean:
	rm -rf runs
