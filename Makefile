# The two commands a newcomer needs. Both set up everything on a fresh Debian machine first:
# system libraries (only when missing), the virtual environment and the project.
PYTHON ?= $(shell command -v python3.11 || command -v python3.12 || command -v python3)
VENV := .venv
STAMP := $(VENV)/.forestslam-installed
DEMO_OUT ?= out/demo

.PHONY: demo test

demo: $(STAMP)
	$(VENV)/bin/forest-slam demo --out $(DEMO_OUT)

test: $(STAMP)
	$(VENV)/bin/python -m pytest -q tests

$(STAMP): pyproject.toml tools/install_system_deps.sh
	bash tools/install_system_deps.sh
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q -e '.[dev]'
	touch $(STAMP)
