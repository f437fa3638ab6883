# The two commands of the README: `make demo` runs the main job, `make test` runs the tests.
# Both create the virtual environment in .venv and install the project into it on first use.
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: demo test venv bench

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q -e '.[test,bench]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/rig demo

test: $(STAMP)
	$(VENV)/bin/python -m pytest $(PYTEST_ARGS)
