# kcbf: the two commands of the README.
#   make demo   set up a virtual environment, train the Dubins model, run the obstacle scenario (into the
#               fixed folders $(RUN)/*, replaced at every run: overwrite=true)
#   make test   set up the same environment, build the documentation site and run the default test suite
#   make docs   the documentation site from docs/ and the docstrings, into site/ (warnings are errors)
# Elsewhere than on our build machines, get the CPU build of PyTorch with
#   make demo TORCH_PIP_ARGS="--index-url https://download.pytorch.org/whl/cpu"
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
TORCH_VERSION ?= 2.13.0
TORCH_PIP_ARGS ?=
RUN ?= runs/demo

.PHONY: setup demo test test-all docs bench bench-swarm bench-landing landing clean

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
	$(BIN)/python -m pytest -m "not slow" -q

test-all: setup
	$(BIN)/python -m pytest -q

$(VENV)/.docs-installed: $(VENV)/.installed
	$(BIN)/python -m pip install --quiet -e ".[docs]"
	touch $@

docs: $(VENV)/.docs-installed
	NO_MKDOCS_2_WARNING=1 $(BIN)/python -m mkdocs build --strict --quiet

bench: setup
	$(BIN)/python -m pip install --quiet -e ".[bench]"
	$(BIN)/python bench/table1.py
	$(BIN)/python bench/bench_filter.py

bench-landing: setup
	$(BIN)/python bench/bench_landing.py

landing: setup
	$(BIN)/python train.py experiment=quadrotor_landing hydra.run.dir=runs/landing/train overwrite=true
	$(BIN)/python eval.py experiment=quadrotor_landing checkpoint=runs/landing/train/controller.pt \
		hydra.run.dir=runs/landing/eval overwrite=true

bench-swarm: setup
	$(BIN)/python bench/bench_swarm.py --agents 5 10 20 50

clean:
	rm -rf $(VENV) runs outputs multirun site
