# mambatrack_ros: `make test` and `make demo` set everything up on first use (a .venv with the ROS 2 wheels,
# vision_msgs built into it, the package in editable mode, the compiled scan kernel), then do their job.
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

# DDS stays on this machine, with the shared-memory profile (1 MB camera frames otherwise go over UDP).
# A random domain per make run, unless you set one (e.g. `make demo ROS_DOMAIN_ID=0` to watch it).
ifeq ($(origin ROS_DOMAIN_ID),undefined)
ROS_DOMAIN_ID := $(shell shuf -i 1-101 -n 1)
endif
export ROS_DOMAIN_ID
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST
export FASTRTPS_DEFAULT_PROFILES_FILE ?= $(CURDIR)/params/fastdds.xml
export RMW_IMPLEMENTATION ?= rmw_fastrtps_cpp
# The compiled scan kernel is cached per checkout: checkouts that share ~/.cache/torch_extensions rebuild
# over each other (same module name, other sources or torch), and a process killed while holding torch's
# build lock there leaves every later one waiting on it for ever.
export TORCH_EXTENSIONS_DIR ?= $(VENV)/torch_extensions

# Only what changes the built types; editing the build tooling does not reinstall over a venv in use.
VISION_MSGS_SRC := $(wildcard interfaces/vision_msgs/msg/*.msg) interfaces/vision_msgs/CMakeLists.txt \
                   interfaces/vision_msgs/package.xml
FAST_SCAN_SRC   := $(wildcard mambatrack_ros/model/selective_scan.py mambatrack_ros/model/csrc/*.cpp)

.PHONY: help test demo venv vision_msgs fast_scan shm-clean clean distclean

help:
	@echo "make test         set up .venv if needed, then run the test suite (PYTEST_ARGS=... to narrow it)"
	@echo "make demo         set up .venv if needed, then run the embedded demo (DEMO_ARGS=... passes options)"
	@echo "make venv         only the set-up: .venv, vision_msgs, package, scan kernel"
	@echo "make vision_msgs  build vision_msgs into .venv unless it already imports"
	@echo "make shm-clean    remove Fast DDS shared-memory files left by crashed processes"
	@echo "make clean        remove build/ and the set-up stamps (keeps .venv)"
	@echo "make distclean    clean, and delete .venv"

test: venv
	$(VENV)/bin/pytest $(PYTEST_ARGS)

demo: venv
	$(VENV)/bin/mambatrack-demo $(DEMO_ARGS)

venv: $(STAMPS)/deps $(STAMPS)/package $(STAMPS)/vision_msgs $(STAMPS)/fast_scan

vision_msgs: $(STAMPS)/vision_msgs

fast_scan: $(STAMPS)/fast_scan

$(STAMPS)/deps: requirements.txt
	@test -x $(VPY) || { echo "creating $(VENV) with $(PYTHON)"; $(PYTHON) -m venv $(VENV); }
	$(VPY) -m pip install -q -r requirements.txt
	@mkdir -p $(@D) && touch $@

$(STAMPS)/package: setup.py setup.cfg package.xml $(STAMPS)/deps
	$(VPY) -m pip install -q --no-deps -e .
	@touch $@

# --rebuild only when the stamp exists, i.e. the interface sources changed since the last build.
$(STAMPS)/vision_msgs: $(VISION_MSGS_SRC) $(STAMPS)/deps
	PYTHON=$(VPY) tools/build_vision_msgs.sh $(if $(wildcard $@),--rebuild)
	@touch $@

# Pre-builds the JIT selective-scan kernel once per change of its sources (cached per machine).
$(STAMPS)/fast_scan: $(FAST_SCAN_SRC) $(STAMPS)/package
	$(VPY) -c "from mambatrack_ros.model.selective_scan import build_fast_scan; build_fast_scan()"
	@touch $@

shm-clean:
	$(VENV)/bin/fastdds shm clean

clean:
	rm -rf build $(STAMPS)

distclean: clean
	rm -rf $(VENV)
