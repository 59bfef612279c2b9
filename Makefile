# The handful of commands a contributor needs. `make help` lists them.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: help setup run demo test test-all lint format typecheck protos bench wheel clean

help:
	@echo "make setup      create .venv and install tadpole with every extra (CPU torch 2.13.0)"
	@echo "make run        setup, then the default job: tadpole run (reward server, learner, actors)"
	@echo "make demo       setup, build the tiny model, serve it over gRPC and score a frame"
	@echo "make test       setup, then the default test suite (CPU, no weights, no network)"
	@echo "make test-all   the default suite plus the slow tests: whole jobs as real processes,"
	@echo "                wheel installs, README jobs, a two-node Ray cluster (CI runs this)"
	@echo "make lint       ruff check + format check;  make typecheck: mypy"
	@echo "make protos     regenerate the gRPC stubs from tadpole/protos/*.proto"
	@echo "make bench      print the CPU benchmark figures"
	@echo "make wheel      build dist/tadpole_rl-VERSION-py3-none-any.whl (pip install it anywhere)"

$(STAMP): pyproject.toml setup.py
	test -d $(VENV) || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e ".[all,ray,dev,sb3,rllib,cleanrl]"
	touch $(STAMP)

setup: $(STAMP)

run: $(STAMP)
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(BIN)/tadpole run $(ARGS)

demo: $(STAMP)
	$(BIN)/python scripts/demo.py

test: $(STAMP)
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(BIN)/python -m pytest -m "not slow"

test-all: $(STAMP)
	MUJOCO_GL=$${MUJOCO_GL:-egl} $(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

typecheck: $(STAMP)
	$(BIN)/mypy tadpole

protos: $(STAMP)
	$(BIN)/python tadpole/protos/build.py

bench: $(STAMP)
	$(BIN)/tadpole bench all

# No venv needed: pip builds the wheel in an isolated environment (setuptools, grpcio-tools
# for the stubs). WHEEL_FLAGS=--no-build-isolation builds it with the current Python's.
WHEEL_FLAGS ?=
wheel:
	$(PY) -m pip wheel --no-deps $(WHEEL_FLAGS) -w dist .

clean:
	rm -rf build dist *.egg-info .pytest_cache .ruff_cache .mypy_cache tadpole/protos/*_pb2*.py tadpole/protos/*_pb2.pyi
