# Every target creates .venv on its own. DDS never leaves this machine: discovery is limited to
# localhost and every run gets a domain id of its own (override with ROS_DOMAIN_ID=...).
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST
export ROS_DOMAIN_ID ?= $(shell echo $$(( ($$$$ % 80) + 10 )))
export PYTHONDONTWRITEBYTECODE := 1

.PHONY: venv demo test bench clean

$(VENV)/.installed: setup.py package.xml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[ros,test,bench,eval,build]'
	# compile the EKF's numba steps once now (numba caches them next to the sources), so that
	# the first demo does not lose its first seconds of odometry to the compiler
	$(PY) -m fiducial_ins_ros.ros.estimator_node --warm-up
	touch $@

venv: $(VENV)/.installed

demo: venv
	$(PY) -m fiducial_ins_ros.cli demo

# two pytest-xdist workers, whole files per worker (module fixtures built once), the slow files
# first (test/conftest.py: SLOW_FILES_FIRST, so both workers end together); each worker
# keeps to its own share of DDS domain ids (test/ros/ros_test_helpers.py)
test: venv
	$(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder test

bench: venv
	$(PY) bench/run_all.py

clean:
	rm -rf $(VENV) build install log *.egg-info
