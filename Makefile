# kcbf: the two commands of the README.
#   make demo   set up a virtual environment, train the Dubins model, run the obstacle scenario (into the
#               fixed folders $(RUN)/*, replaced at every run: overwrite=true)
#   make test   set up the same environment, lint (ruff), build the documentation site and run the default
#               test suite
#   make docs   the documentation site from docs/ and the docstrings, into site/ (warnings are errors)
# CI also runs
#   make test-lowest   a fresh environment with the lowest version pyproject.toml allows of every direct
#                      dependency (torch stays at $(TORCH_VERSION)) and a fast subset of the tests
# Elsewhere than on our build machines, get the CPU build of PyTorch with
#   make demo TORCH_PIP_ARGS="--index-url https://download.pytorch.org/whl/cpu"
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
TORCH_VERSION ?= 2.13.0
TORCH_PIP_ARGS ?=
RUN ?= runs/demo
LOWEST_VENV ?= .venv-lowest
UV_PIP_ARGS ?=
# the default suite on up to 4 processes (pytest-xdist), one test module per process at a time (module
# fixtures stay shared); TEST_WORKERS= runs it in one process
TEST_WORKERS ?= -n auto --maxprocesses 4 --dist loadfile
# test-lowest: the solvers, the filter, checkpoints, configs and launchers, the packaged data, the run outputs
# (TensorBoard, figures, GIF), one pipeline run on recorded data (~2 min)
LOWEST_TESTS ?= tests/test_qp.py tests/test_active_set.py tests/test_filter.py tests/test_checkpoint.py \
	tests/test_config.py tests/test_reference_data.py tests/test_launcher.py tests/test_data_io.py \
	tests/test_outputs.py tests/test_learned_dictionaries.py::test_sweep_launchers_compose \
	tests/test_pipeline.py::test_train_from_recorded_npz_and_reference_mat

.PHONY: setup demo test test-all test-lowest docs bench bench-swarm bench-landing landing clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet $(TORCH_PIP_ARGS) torch==$(TORCH_VERSION)
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $@

demo: setup
	$(BIN)/python train.py experiment=dubins_obstacle hydra.run.dir=$(RUN)/train overwrite=true
	$(BIN)/python eval.py experiment=dubins_obstacle checkpoint=$(RUN)/train/controller.pt hydra.run.dir=$(RUN)/eval \
		overwrite=true
	$(BIN)/python eval.py experiment=dubins_robotarium checkpoint=$(RUN)/train/controller.pt \
		hydra.run.dir=$(RUN)/eval_robotarium overwrite=true
	@echo "plots: $(RUN)/eval/path.png $(RUN)/eval_robotarium/path.png; TensorBoard: $(BIN)/tensorboard --logdir $(RUN)"

test: setup docs
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -m "not slow" -q $(TEST_WORKERS)

test-all: setup
	$(BIN)/python -m pytest -q

$(VENV)/.docs-installed: $(VENV)/.installed
	$(BIN)/python -m pip install --quiet -e ".[docs]"
	touch $@

docs: $(VENV)/.docs-installed
	NO_MKDOCS_2_WARNING=1 $(BIN)/python -m mkdocs build --strict --quiet

# uv resolves "lowest-direct": the floor of every dependency kcbf declares, the newest of what those need.
# Elsewhere than on our build machines, UV_PIP_ARGS="--index-url URL" names a mirror of PyPI.
test-lowest:
	rm -rf $(LOWEST_VENV)
	$(PYTHON) -m venv $(LOWEST_VENV)
	$(LOWEST_VENV)/bin/python -m pip install --quiet uv
	$(LOWEST_VENV)/bin/python -m pip install --quiet $(TORCH_PIP_ARGS) torch==$(TORCH_VERSION)
	echo "torch==$(TORCH_VERSION)" > $(LOWEST_VENV)/torch-constraint.txt
	$(LOWEST_VENV)/bin/uv pip install --quiet --python $(LOWEST_VENV)/bin/python --resolution lowest-direct \
		-c $(LOWEST_VENV)/torch-constraint.txt $(UV_PIP_ARGS) -e ".[test]"
	$(LOWEST_VENV)/bin/uv pip list --python $(LOWEST_VENV)/bin/python
	$(LOWEST_VENV)/bin/python -m pytest -m "not slow" -q -p no:cacheprovider $(LOWEST_TESTS)

# make bench: every speed figure side by side (~12 min on 2 cores; make bench BENCH_ARGS=--quick: ~5 min)
BENCH_ARGS ?=
bench: setup
	$(BIN)/python -m pip install --quiet -e ".[bench]"
	$(BIN)/python bench/run_all.py $(BENCH_ARGS)

bench-landing: setup
	$(BIN)/python bench/bench_landing.py

landing: setup
	$(BIN)/python train.py experiment=quadrotor_landing hydra.run.dir=runs/landing/train overwrite=true
	$(BIN)/python eval.py experiment=quadrotor_landing checkpoint=runs/landing/train/controller.pt \
		hydra.run.dir=runs/landing/eval overwrite=true

bench-swarm: setup
	$(BIN)/python bench/bench_swarm.py --scenario swap --agents 5 10 20 50

clean:
	rm -rf $(VENV) runs outputs multirun site $(LOWEST_VENV)
