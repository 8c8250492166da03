# pirl: `make run` trains + evaluates the paper's system on a short budget; `make test` tests.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

# Ray gets its own environment (make test-ray): hydra-ray-launcher pins cloudpickle<3, below
# what joblib (the base install's launcher) declares.
RAY_VENV := $(VENV)/ray
RAY_STAMP := $(RAY_VENV)/.installed

.PHONY: install run test test-all test-ray lint bench reproduce reproduce-quick systems controls clean

install: $(STAMP)

# torch is pinned to the CPU wheel that these machines have locally (no multi-GB CUDA build).
# The slurm extra (hydra-submitit-launcher, submitit: 1 s) is installed for its tests.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[test,slurm]'
	touch $(STAMP)

$(RAY_STAMP): pyproject.toml
	test -x $(RAY_VENV)/bin/python || $(PY) -m venv $(RAY_VENV)
	$(RAY_VENV)/bin/python -m pip install -q --upgrade pip
	$(RAY_VENV)/bin/python -m pip install -q torch==2.13.0
	$(RAY_VENV)/bin/python -m pip install -q -e '.[test,slurm,ray]'
	touch $(RAY_STAMP)

# all the launcher tests with Ray installed (a local Ray instance; about 2 minutes)
test-ray: $(RAY_STAMP)
	$(RAY_VENV)/bin/python -m pytest -q tests/test_launchers.py

run: install
	$(BIN)/pirl train episodes=1000 hydra.run.dir=outputs/make-run
	$(BIN)/pirl evaluate outputs/make-run/checkpoint.h5

# two workers (pytest-xdist): about 3.5 min on the 2-core machine (a clean clone, 7b6387a)
test: install
	$(BIN)/python -m pytest -q -n 2 -m "not slow"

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

# every shipped system with its documented default against its ground truth
systems: install
	$(BIN)/pirl systems

# TD3-PIRL against DQN-PIRL (issues 13, 23): beard, interval with control-dependent noise
# (c = 0.5, 1, 2), planar without and with it, the same budget, every run against the DP over
# 11 control levels per input; then DQN-PIRL on 11 levels per input (the `_fine` experiments, issue 23 item 2)
controls: install
	$(BIN)/pirl systems algorithms=pirl,td3_pirl \
		systems=beard,interval_noisy,interval_noisy_c1,interval_noisy_c2,planar,planar_noisy \
		control_levels=11 out=docs/systems/controls
	$(BIN)/pirl systems algorithms=pirl \
		systems=interval_noisy_fine,interval_noisy_c1_fine,interval_noisy_c2_fine,planar_fine,planar_noisy_fine \
		control_levels=11 out=docs/systems/controls merge=true

clean:
	rm -rf $(VENV) build *.egg-info
