# Every command a person runs. Each target creates or updates .venv as needed.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
HOST   ?= 127.0.0.1
PORT   ?= 8000

.PHONY: serve test lint format data preview bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# Runtime install (no torch): what `make serve` needs.
$(VENV)/.serve-stamp: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	touch $@

# Full install: training, export and the test tools.
$(VENV)/.dev-stamp: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[train,dev]'
	touch $@ $(VENV)/.serve-stamp

serve: $(VENV)/.serve-stamp
	$(BIN)/parco serve --host $(HOST) --port $(PORT)

test: $(VENV)/.dev-stamp
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

lint: $(VENV)/.dev-stamp
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(VENV)/.dev-stamp
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

data: $(VENV)/.serve-stamp
	$(BIN)/parco data generate --out data/default

preview: $(VENV)/.dev-stamp
	$(BIN)/parco data preview --data data/default --out data/default/preview.png

bench: $(VENV)/.dev-stamp
	$(BIN)/parco bench --out bench/results.json

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache *.egg-info
