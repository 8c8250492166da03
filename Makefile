# pirl: `make run` trains + evaluates the paper's system on a short budget; `make test` tests.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install run test test-all lint bench reproduce reproduce-quick clean

install: $(STAMP)

# torch is pinned to the CPU wheel that these machines have locally (no multi-GB CUDA build).
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

run: install
	$(BIN)/pirl train episodes=1000 hydra.run.dir=outputs/make-run
	$(BIN)/pirl evaluate outputs/make-run/checkpoint.h5

test: install
	$(BIN)/python -m pytest -q -m "not slow"

test-all: install
	$(BIN)/python -m pytest -q

lint: install
	$(BIN)/ruff check pirl_cli tests benchmarks

bench: install
	$(BIN)/python benchmarks/bench_update.py --quick

reproduce: install
	$(BIN)/pirl reproduce

reproduce-quick: install
	$(BIN)/pirl reproduce quick=true

clean:
	rm -rf $(VENV) build *.egg-info
