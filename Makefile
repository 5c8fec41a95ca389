# srsa_jax: every job is a make target over the `srsa` CLI in the project's virtual environment.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
SRSA := $(BIN)/srsa

TASK ?= proc-round8-w12-d15-c0.50-f0.5
TASKS ?= procedural
ENVS ?=
STEPS ?=
SEED ?= 0
REWARD ?= dense
INIT ?=
PRESET ?= gpu
OUT ?= runs/$(TASK)

.PHONY: install test lint train eval library bench-env bench-train bench-matrix experiments clean-cache

install:  ## create .venv and install the package with its test tools
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[dev]'

test:  ## ruff, then the CPU test suite
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

lint:
	$(BIN)/ruff check .

train:  ## make train TASK=<id> [ENVS= STEPS= SEED= REWARD=dense|sparse INIT= PRESET=gpu|cpu-smoke]
	$(SRSA) train --task $(TASK) --preset $(PRESET) --seed $(SEED) --reward $(REWARD) \
		$(if $(ENVS),--envs $(ENVS)) $(if $(STEPS),--steps $(STEPS)) $(if $(INIT),--init $(INIT)) \
		--out $(OUT)

library:  ## make library TASKS=<set>
	$(SRSA) library build --tasks $(TASKS) --preset $(PRESET)

bench-env:
	$(BIN)/python -m envs.bench

bench-train:
	$(BIN)/python -m srsa_jax.agents.bench

bench-matrix:
	$(BIN)/python -m srsa_jax.transfer_bench
