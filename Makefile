SHELL := /bin/bash
# keyloc: two commands do all the set-up. `make demo` runs the main job; `make test` runs the test suite.
# Both create .venv, install the pinned versions (requirements.lock) and check the system libraries.

PY_SYS  ?= $(shell command -v python3.11 || command -v python3)
VENV    := .venv
PY      := $(VENV)/bin/python
STAMP   := $(VENV)/.keyloc-installed
export PYOPENGL_PLATFORM ?= egl
export MPLBACKEND ?= Agg

.PHONY: all setup system demo test test-slow bench lint format clean

all: test

# torch 2.14.1 + torchvision 0.29.1 lie on this machine's disk (pip takes them from there). pyrender 0.1.45 ships
# inside keyloc (third_party/pyrender): its PyPI release pins PyOpenGL==3.1.0, which forbids OSMesa (see
# third_party/README.md). requirements.lock pins setuptools too: the venv's bundled 65.5 cannot build keyloc.
# Each pip step fails the target when pip fails (grep only hides the index warnings).
$(STAMP): requirements.lock pyproject.toml
	@test -x $(PY) || $(PY_SYS) -m venv $(VENV)
	$(PY) -m pip install -q -r requirements.lock 2>&1 | grep -v "^WARNING: Location" ; test $${PIPESTATUS[0]} -eq 0
	$(PY) -m pip install -q --no-deps --no-build-isolation -e . 2>&1 | grep -v "^WARNING: Location" ; test $${PIPESTATUS[0]} -eq 0
	@# an older .venv has PyPI's pyrender, which would shadow the vendored copy
	@if $(PY) -m pip show -q pyrender >/dev/null 2>&1; then $(PY) -m pip uninstall -q -y pyrender; fi
	$(PY) -c "import torch, torchvision, cv2, zmq, pyrender, trimesh; assert 'third_party' in pyrender.__file__"
	@touch $(STAMP)

setup: system $(STAMP)

system:
	@bash scripts/check_system.sh

demo: setup
	KEYLOC_THREADS=1 $(VENV)/bin/keyloc demo $(DEMO_ARGS)

test: setup
	$(PY) -m pytest -q -ra --durations=15 $(PYTEST_ARGS)

test-slow: setup
	$(PY) -m pytest -q -ra -m slow $(PYTEST_ARGS)

bench: setup
	$(PY) bench/run_all.py

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: setup
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
