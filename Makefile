# softrom — every target sets up its own virtual environment first.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
CONFIG ?= diamond
STORE  ?= artifacts
JOBS   ?= 2

.PHONY: install test demo bench paper lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q

demo: $(STAMP)
	$(BIN)/softrom run --config $(CONFIG) --store $(STORE) --jobs $(JOBS)
	$(BIN)/softrom compare --config $(CONFIG) --store $(STORE) --task figure8

paper: $(STAMP)
	$(BIN)/softrom run --config diamond-paper --store $(STORE) --jobs $(JOBS)
	$(BIN)/softrom compare --config diamond-paper --store $(STORE) --task figure8

bench: $(STAMP)
	$(BIN)/softrom bench fem --json
	$(BIN)/softrom bench pipeline --config $(CONFIG) --json
	$(BIN)/softrom bench control --config $(CONFIG) --json
	$(BIN)/softrom bench store --json

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache reports *.egg-info
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
