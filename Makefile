# softrom — every target sets up its own virtual environment first.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
CONFIG ?= diamond
STORE  ?= artifacts
JOBS   ?= 2
# Folder of the ASL Trunk's recordings for `bench real` (skipped when empty).
REAL_DATA ?=

.PHONY: install test demo bench paper lint lock docs clean

# Installs the exact versions of constraints.txt, so every install (and CI) gets the same
# packages; `make lock` refreshes them.
$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

# Newest releases allowed by pyproject.toml, resolved in a scratch venv, written as pins.
lock:
	rm -rf .lock-venv
	$(PYTHON) -m venv .lock-venv
	.lock-venv/bin/python -m pip install --quiet --upgrade pip
	.lock-venv/bin/python -m pip install --quiet ".[test]"
	{ echo "# Exact versions of every dependency, used by 'make install' and CI (pip -c)."; \
	  echo "# Refresh with 'make lock' (a fresh venv, newest releases allowed by pyproject.toml)."; \
	  .lock-venv/bin/python -m pip freeze --exclude-editable | grep -iv '^softrom'; } > constraints.txt
	rm -rf .lock-venv

# The config reference and the artifact contents are generated from the declarations.
docs: $(STAMP)
	$(BIN)/softrom config --reference > docs/config.md
	$(BIN)/python -m softrom.core.artifacts docs/design.md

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
	$(BIN)/softrom bench ssmr --config $(CONFIG) --json
	$(BIN)/softrom bench store --json
	$(BIN)/softrom bench scale --json
	@if [ -n "$(REAL_DATA)" ]; then $(BIN)/softrom bench real --data "$(REAL_DATA)" --json; \
	else echo "bench real: skipped (set REAL_DATA to the ASL Trunk's recordings)"; fi

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) .lock-venv .pytest_cache .ruff_cache reports *.egg-info
	find . -name __pycache__ -type d -prune -exec rm -rf {} +
