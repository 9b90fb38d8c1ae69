# Two commands from a fresh clone: `make train DATASET=mbd` and `make test` (README.md).
# Every target creates .venv on first use and reinstalls the package when pyproject.toml changes.

PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed
PY := $(VENV)/bin/python

DATASETS := mbd dp cg

# Defaults (model, run and data folders) live in the Python CLIs; an empty variable is not passed.
MODEL ?=
DATA ?=
RUN ?=
STEPS ?=
PRESET ?=
RESUME ?=
QUICK ?=
MINUTES ?=
SEEDS ?=
SCENE ?=
FROM ?=
OUT ?=

# Argument checks run when the Makefile is read, so a typo fails at once (before any install).
# Models are checked by the Python CLI against maven_jax.models.REGISTRY (one-line error).
one_of = $(and $(filter 1,$(words $(1))),$(filter $(1),$(2)))
ifneq ($(filter train data,$(MAKECMDGOALS)),)
ifeq ($(call one_of,$(DATASET),$(DATASETS)),)
$(error unknown DATASET='$(DATASET)'; known: $(DATASETS))
endif
endif
ifneq ($(filter eval,$(MAKECMDGOALS)),)
ifeq ($(RUN)$(DATASET),)
$(error make eval needs RUN=<run dir> (or DATASET=... for runs/DATASET-MODEL))
endif
endif

.PHONY: help .venv test test-fast train data eval bench bench-scaling study simulate docs-check \
	clean-venv

help:
	@echo "make train DATASET=<$(DATASETS)> [MODEL=name] [STEPS=N] [RUN=dir] [DATA=dir]"
	@echo "           [PRESET=small|tiny|paper] [RESUME=1 to continue RUN from its last checkpoint,"
	@echo "            with STEPS=N to a new total of N steps]"
	@echo "           [MINUTES=m: wall-clock training budget]"
	@echo "make test | make test-fast | make data DATASET=... [DATA=dir]"
	@echo "make eval RUN=dir [DATA=other dataset dir]"
	@echo "make bench [QUICK=1] | make study [DATASET=mbd] [STEPS=N] [SEEDS=0,1,2]"
	@echo "make bench-scaling [QUICK=1] [FRAMES=N]: solver and models on the mbd bar refined 1-8x"
	@echo "make docs-check: are the generated pages in step with their JSON and newer than the code?"
	@echo "make simulate [RUN=dir|pretrained:NAME] [SCENE=scene.json | FROM=DATA:split:k] [STEPS=N]"
	@echo "              [OUT=dir]: a trained model on your own mesh and tool motion (docs/simulate.md)"
	@if [ -x $(PY) ]; then echo "models:"; $(PY) -m maven_jax.models; fi

.venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -e '.[dev]'
	touch $@

# Every pytest run prints its 15 slowest tests (pyproject.toml: --durations=15).
test: $(STAMP)
	$(VENV)/bin/pytest -n 2 --dist loadgroup -q
	$(VENV)/bin/ruff check .

# The unit and contract tests: everything but the tests tests/conftest.py marks slow (training,
# FEM generation, several processes).
test-fast: $(STAMP)
	$(VENV)/bin/pytest -n 2 --dist loadgroup -q -m "not slow"
	$(VENV)/bin/ruff check .

train: $(STAMP)
	$(PY) -m experiments.train --dataset $(DATASET) $(if $(MODEL),--model $(MODEL)) \
		$(if $(STEPS),--steps $(STEPS)) $(if $(MINUTES),--minutes $(MINUTES)) \
		$(if $(PRESET),--preset $(PRESET)) \
		$(if $(RESUME),--resume) $(if $(RUN),--run $(RUN)) $(if $(DATA),--data $(DATA))

data: $(STAMP)
	$(PY) -m experiments.train --dataset $(DATASET) --data-only \
		$(if $(PRESET),--preset $(PRESET)) $(if $(DATA),--data $(DATA))

eval: $(STAMP)
	$(PY) -m experiments.evaluate $(if $(RUN),--run $(RUN),--dataset $(DATASET)) \
		$(if $(MODEL),--model $(MODEL)) $(if $(DATA),--data $(DATA))

study: $(STAMP)
	$(PY) -m experiments.research.study $(if $(DATASET),--dataset $(DATASET)) \
		$(if $(SEEDS),--seeds $(SEEDS)) $(if $(STEPS),--steps $(STEPS)) $(if $(DATA),--data $(DATA))

simulate: $(STAMP)
	$(PY) -m experiments.simulate $(if $(RUN),--run $(RUN)) $(if $(SCENE),--scene $(SCENE)) \
		$(if $(FROM),--from $(FROM)) $(if $(STEPS),--steps $(STEPS)) $(if $(OUT),--out $(OUT))

bench: $(STAMP)
	$(PY) -m experiments.research.benchmark $(if $(QUICK),--quick)

bench-scaling: $(STAMP)
	$(PY) -m experiments.research.benchmark.scaling $(if $(QUICK),--quick) \
		$(if $(FRAMES),--frames $(FRAMES))

# The generated pages (docs/study.md, docs/benchmarks.md, docs/benchmarks_scaling.md) against
# their JSON, and each JSON's recorded code hash against the code now: one line per problem,
# exit 1. Not part of `make test` (a page goes stale whenever the code it times changes).
docs-check: $(STAMP)
	$(PY) -m experiments.research.docs_check

clean-venv:
	rm -rf $(VENV)
