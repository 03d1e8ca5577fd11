# fidel_ros: two commands do everything on a fresh Debian 12 / Python 3.11 machine:
#   make demo   set up, then run the main job (the monitor on simulated episodes)
#   make test   set up, then run the whole test suite
# `make setup` alone builds .venv/ and install/; it is idempotent and quick when nothing changed.

SHELL := /bin/bash
.SHELLFLAGS := -o pipefail -c
PYTHON ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
DEPS_STAMP := $(VENV)/.fidel-deps
BUILD_STAMP := install/.fidel-build
PYTEST_ARGS ?=
# MuJoCo picks its OpenGL backend at first import: off-screen, never a window.
export MUJOCO_GL ?= egl

.PHONY: setup test test-fast demo lint clean system-deps

setup: $(BUILD_STAMP)

system-deps:
	@bash scripts/system_deps.sh

$(DEPS_STAMP): requirements/ros-jazzy.txt requirements/python.txt requirements/sim.txt requirements/ray.txt scripts/fix_wheel_cmake.py scripts/system_deps.sh
	@bash scripts/system_deps.sh
	@test -x $(VPY) || $(PYTHON) -m venv $(VENV)
	$(VPY) -m pip install --quiet --disable-pip-version-check \
	    -r requirements/ros-jazzy.txt -r requirements/python.txt -r requirements/sim.txt \
	    -r requirements/ray.txt \
	    2>&1 | (grep -v 'is ignored: it is neither a file nor a directory' || true)
	$(VPY) scripts/fix_wheel_cmake.py
	@touch $@

$(BUILD_STAMP): $(DEPS_STAMP) package.xml setup.py setup.cfg msg_defs/package.xml msg_defs/CMakeLists.txt $(wildcard msg_defs/msg/*.msg)
	@bash scripts/colcon_build.sh
	@touch $@

# mypy first (mypy.ini): a type error fails the run before the suite starts.
test: setup
	@bash -c 'source scripts/env.sh && python -m mypy && python -m pytest test benchmarks $(PYTEST_ARGS)'

# Everything except the scenario tests marked slow.
test-fast: setup
	@bash -c 'source scripts/env.sh && python -m pytest test benchmarks -m "not slow" $(PYTEST_ARGS)'

demo: setup
	@bash -c 'source scripts/env.sh && fidel demo $(DEMO_ARGS)'

lint: setup
	@bash -c 'source scripts/env.sh && python -m flake8 fidel_ros test benchmarks scripts setup.py'

clean:
	rm -rf build install log
