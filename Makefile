# Every command a person runs. Each target creates or updates .venv as needed.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
# `make serve HOST=0.0.0.0 PORT=9000` passes flags; otherwise PARCO_HOST / PARCO_PORT or the defaults
# (127.0.0.1:8000) apply.
HOST   ?=
PORT   ?=

.PHONY: serve test lint format data data-broad preview bench loadtest fuzz clean proto demo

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
	$(BIN)/parco serve $(if $(HOST),--host $(HOST)) $(if $(PORT),--port $(PORT))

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

# A scored set of 12-frame episodes, 8192 true surface points per frame:
# $(call scored_set,SCENE,EPISODES,HELD_OUT,SEED,OUT) (the held-out episodes are the ones scored).
scored_set = $(BIN)/parco data generate --scene $(1) --sequences $(2) --val-sequences $(3) --frames 12 \
	--seed $(4) --surface-points 8192 --camera all --chunk 12 --out $(5)

# Format v2: the broad training set (320 + 8 held-out episodes x 32 frames; the step-12,500 model trained
# on episodes 0-151 of a 160-episode run of the same seeds, its fine-tune on all 320), the two test
# suites, and four draws of the two selection sets (in-distribution and shifted), from seeds the
# training set never uses. Each is resumable: run it again after an interruption.
data-broad: $(VENV)/.serve-stamp
	$(BIN)/parco data generate --scene broad --sequences 328 --val-sequences 8 --frames 32 --seed 100 \
		--surface-points 2048 --camera all --store-points 2048 --chunk 32 --out data/broad
	$(call scored_set,broad,24,23,200,data/suite_in)
	$(call scored_set,shifted,24,23,300,data/suite_shifted)
	$(call scored_set,broad,49,48,400,data/select)
	$(call scored_set,shifted,49,48,500,data/select_shifted)
	$(call scored_set,broad,49,48,600,data/select2)
	$(call scored_set,shifted,49,48,700,data/select2_shifted)
	$(call scored_set,broad,49,48,800,data/select3)
	$(call scored_set,shifted,49,48,900,data/select3_shifted)
	$(call scored_set,broad,49,48,1000,data/select4)
	$(call scored_set,shifted,49,48,1100,data/select4_shifted)

preview: $(VENV)/.dev-stamp
	$(BIN)/parco data preview --data data/default --out data/default/preview.png

bench: $(VENV)/.dev-stamp
	$(BIN)/parco bench --out bench/results.json

# 16 sessions x 10 fps for 60 s against a fresh `parco serve` on loopback (bench/loadtest.py).
loadtest: $(VENV)/.serve-stamp
	$(BIN)/python -m parco.bench.loadtest --sessions 16 --fps 10 --duration 60 --out bench/loadtest.json

# The bundled model serving a simulated held-out sequence, streamed into a session: open the URL it prints
# (the live viewer). `make demo PORT=9000`; Ctrl-C stops it.
demo: $(VENV)/.serve-stamp
	$(BIN)/parco demo $(if $(HOST),--host $(HOST)) $(if $(PORT),--port $(PORT)) --loop

# A longer schemathesis campaign than the one in `make test` (tests/service/test_fuzz.py).
fuzz: $(VENV)/.dev-stamp
	PARCO_FUZZ_EXAMPLES=$${PARCO_FUZZ_EXAMPLES:-150} PARCO_FUZZ_SEED=$${PARCO_FUZZ_SEED:-1} \
		$(BIN)/python -m pytest -q -p no:cacheprovider tests/service/test_fuzz.py

# Regenerate the committed gRPC stubs of proto/parco/v1/*.proto (tests/service/test_grpc_stubs.py fails
# when they are stale).
proto: $(VENV)/.dev-stamp
	$(BIN)/python proto/generate.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache *.egg-info
