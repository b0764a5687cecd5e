# Task runner. `make demo` and `make test` are the README's two fresh-machine commands:
# both set everything up first (idempotent, seconds when nothing changed).
SHELL := /bin/bash
.SHELLFLAGS := -eo pipefail -c
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
REQ_STAMP := $(VENV)/.req-$(shell sha1sum requirements.txt | cut -c1-12)
SOURCES := setup.py setup.cfg package.xml $(shell find tie_ros config bags resource -type f -not -path '*/__pycache__/*' 2>/dev/null)

# Keep every cache and log inside the project, never in $HOME.
export WARP_CACHE_PATH := $(CURDIR)/.cache/warp
export ROS_LOG_DIR := $(CURDIR)/.cache/ros_log
export MPLCONFIGDIR := $(CURDIR)/.cache/matplotlib
export PIP_CACHE_DIR := $(CURDIR)/.cache/pip
export NUMBA_CACHE_DIR := $(CURDIR)/.cache/numba
export PYTHONDONTWRITEBYTECODE := 1

.PHONY: setup demo test bench clean
setup: install/.built

$(REQ_STAMP): requirements.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --disable-pip-version-check -r requirements.txt
	touch $(VENV)/COLCON_IGNORE
	rm -f $(VENV)/.req-* && touch $@

# colcon builds the ament_python package into install/ exactly as in a ROS 2 workspace.
install/.built: $(REQ_STAMP) $(SOURCES)
	PATH=$(CURDIR)/$(BIN):$$PATH $(BIN)/colcon --log-base .cache/colcon_log build \
		--base-paths . --build-base build --install-base install 2>&1 | tail -n 4
	source install/setup.bash && $(BIN)/python -P -c "from tie_ros.models import kernel_warm_up; kernel_warm_up.warm_up()"  # numba cache for the installed copy
	for exe in install/tie_ros/lib/tie_ros/*; do ln -sf "$(CURDIR)/$$exe" $(BIN)/; done  # on PATH once the venv is active
	touch $@

demo: setup
	bash scripts/demo.sh

test: setup
	$(BIN)/python -m pytest -n 2 test

bench: setup
	$(BIN)/python -m tie_ros.tools.bench_models

clean:
	rm -rf build install .cache
