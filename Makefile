# Everything sets itself up: a fresh machine needs only python3 and pip.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# The torch build to install when the venv has none (CI installs the CPU wheel before calling make).
TORCH ?= torch==2.13.0
# Cassie's MJCF comes from MuJoCo Menagerie; a local checkout next to the project is used when present.
MENAGERIE_ROOT ?= $(abspath ../shared/menagerie)
export MENAGERIE_ROOT
PYTEST_ARGS ?=

.PHONY: setup test demo lint bench bench-speed clean

$(VENV)/.installed: setup.cfg pyproject.toml _sb3_vsmbrl_build.py
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -c "import torch" 2>/dev/null || $(PY) -m pip install --quiet "$(TORCH)"
	$(PY) -m pip install --quiet -e ".[zoo,cassie,test,lint,bench]"
	touch $@

setup: $(VENV)/.installed

test: setup
	$(PY) -m pytest tests -q $(PYTEST_ARGS)

demo: setup
	$(PY) -m sb3_vsmbrl.demo

# The paper's learning comparison at CPU budgets (hours; finished runs are skipped on restart): docs/benchmarks.md
bench: setup
	$(PY) -m sb3_vsmbrl.benchmark learn --preset cpu

# The two top-level modules: the zoo's start-up hook and the build step that installs it.
TOP_MODULES := _sb3_vsmbrl_zoo_hook.py _sb3_vsmbrl_build.py

lint: setup
	$(VENV)/bin/ruff check sb3_vsmbrl tests $(TOP_MODULES)
	$(VENV)/bin/black --check -l 127 sb3_vsmbrl tests $(TOP_MODULES)
	$(VENV)/bin/mypy sb3_vsmbrl $(TOP_MODULES)

clean:
	rm -rf $(VENV) build dist *.egg-info demo_out
