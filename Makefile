# doe_ros developer entry points. `make demo` runs the main job, `make test` the test suite;
# both build the virtual environment first (idempotent: a second run only checks a stamp).

VENV      ?= .venv
PYTHON    ?= python3
PIP        = $(VENV)/bin/pip
STAMP      = $(VENV)/.doe_ros-installed
# The wheels' bootstrapper sets the library path; ament_index lookups need the prefix too.
export AMENT_PREFIX_PATH := $(abspath $(VENV))
export PIP_DISABLE_PIP_VERSION_CHECK := 1

.PHONY: venv demo test bench clean-venv

venv: $(STAMP)

$(STAMP): setup.py setup.cfg constraints.txt
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	@# torch first and explicitly: the CPU wheel on local disk, never a CUDA build pulled in by a dependency.
	$(PIP) install -q -c constraints.txt torch==2.13.0
	$(PIP) install -q -c constraints.txt -e '.[wheels,test]'
	touch $(STAMP)

demo: venv
	$(VENV)/bin/doe-ros demo

test: venv
	VENV=$(VENV) tools/run_tests.sh

bench: venv
	$(VENV)/bin/doe-ros bench all

clean-venv:
	rm -rf $(VENV)
