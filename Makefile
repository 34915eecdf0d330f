# mambatrack_ros: `make test` and `make demo` set everything up on first use (a .venv with the ROS 2 wheels,
# vision_msgs built into it, the package in editable mode, its scan kernel compiled by setup.py), then do their job.
# Later runs find the stamps under .venv/.stamps and go straight to the job.

SHELL := /bin/bash
.SHELLFLAGS := -eu -o pipefail -c
.DEFAULT_GOAL := help

PYTHON ?= python3
VENV   := $(CURDIR)/.venv
VPY    := $(VENV)/bin/python
STAMPS := $(VENV)/.stamps
PYTEST_ARGS ?=
DEMO_ARGS ?=

# The DDS environment (loopback only, a random domain unless ROS_DOMAIN_ID is set, Fast DDS with the
# shared-memory profile) is set by mambatrack_ros/ros_env.py for the tests (test/conftest.py) and the demo;
# `make demo ROS_DOMAIN_ID=0` still works, as make exports command-line variables to its recipes.

# Only what changes the built types; editing the build tooling does not reinstall over a venv in use.
VISION_MSGS_SRC := $(wildcard interfaces/vision_msgs/msg/*.msg) interfaces/vision_msgs/CMakeLists.txt \
                   interfaces/vision_msgs/package.xml
KERNEL_SRC      := $(wildcard mambatrack_ros/model/csrc/*.cpp)
MODEL_SRC       := $(wildcard mambatrack_ros/model/*.py)

.PHONY: help test demo venv vision_msgs shm-clean clean distclean

help:
	@echo "make test         set up .venv if needed, lint (ruff), then run the test suite (PYTEST_ARGS=... to narrow it)"
	@echo "make demo         set up .venv if needed, then run the embedded demo (DEMO_ARGS=... passes options)"
	@echo "make venv         only the set-up: .venv, vision_msgs, package (compiles the scan kernel), ONNX graphs"
	@echo "make vision_msgs  build vision_msgs into .venv unless it already imports"
	@echo "make shm-clean    remove Fast DDS shared-memory files left by crashed processes"
	@echo "make clean        remove build/ and the set-up stamps (keeps .venv)"
	@echo "make distclean    clean, and delete .venv"

# Lint first (ruff, rules in pyproject.toml: the ament_flake8 / ament_pep257 checks), then the tests.
test: venv
	$(VENV)/bin/ruff check .
	$(VENV)/bin/pytest $(PYTEST_ARGS)

demo: venv
	$(VENV)/bin/mambatrack-demo $(DEMO_ARGS)

venv: $(STAMPS)/deps $(STAMPS)/package $(STAMPS)/onnx $(STAMPS)/vision_msgs

vision_msgs: $(STAMPS)/vision_msgs

$(STAMPS)/deps: requirements.txt
	@test -x $(VPY) || { echo "creating $(VENV) with $(PYTHON)"; $(PYTHON) -m venv $(VENV); }
	$(VPY) -m pip install -q -r requirements.txt
	@mkdir -p $(@D) && touch $@

# setup.py compiles the scan kernel against the venv's torch, hence no build isolation (whose env has no
# torch); then the kernel must load, so a broken build fails here and not as a slow tracker later.
$(STAMPS)/package: setup.py setup.cfg package.xml $(KERNEL_SRC) $(STAMPS)/deps
	$(VPY) -m pip install -q --no-deps --no-build-isolation -e .
	$(VPY) -c "import sys; from mambatrack_ros.model import selective_scan as s; \
	  s.fast_scan_available() or sys.exit(f'scan kernel: {s.fast_scan_error()}')"
	@touch $@

# The shipped weights' ONNX graphs go into the user's cache, so the first node start does not export them (about
# 2 s); again whenever the model code or the weights change, as the cache's keys do.
$(STAMPS)/onnx: $(MODEL_SRC) mambatrack_ros/weights/tiny.pt $(STAMPS)/package
	$(VPY) -m mambatrack_ros.model.onnx_parts tiny
	@touch $@

# --rebuild only when the stamp exists, i.e. the interface sources changed since the last build.
$(STAMPS)/vision_msgs: $(VISION_MSGS_SRC) $(STAMPS)/deps
	PYTHON=$(VPY) tools/build_vision_msgs.sh $(if $(wildcard $@),--rebuild)
	@touch $@

shm-clean:
	$(VENV)/bin/fastdds shm clean

clean:
	rm -rf build $(STAMPS) mambatrack_ros/model/_scan_*.so

distclean: clean
	rm -rf $(VENV)
