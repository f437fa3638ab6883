# The two commands of the README: `make demo` runs the main job, `make test` runs the tests.
# Both create the virtual environment in .venv and install the project into it on first use.
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast venv bench docs lint

# Numba's cache directory is keyed by the packages' sources inside the package (rollover/numba_cache.py), so
# every entry point, `make` or not, starts a fresh cache after any edit; an explicit NUMBA_CACHE_DIR is kept.

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q -e '.[test,bench,gym]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/rig demo

# `make test` runs every test in two passes: first those that do not run the emulated car in real time, spread
# over TEST_WORKERS processes (pytest-xdist; auto: one per core), then the real-time ones (marked hil) in one
# process, one at a time, so that no test of this suite competes with them for the CPU. TEST_MARKS narrows both
# passes (CI: "not socketcan"); PYTEST_ARGS goes to both. Fails if either pass fails (a pass that selects no
# test is not a failure).
TEST_WORKERS ?= auto
TEST_MARKS ?=
marks_and = $(if $(strip $(TEST_MARKS)), and ($(TEST_MARKS)))
test: $(STAMP)
	@rc=0; \
	$(VENV)/bin/python -m pytest -n $(TEST_WORKERS) -m "not hil$(marks_and)" $(PYTEST_ARGS) || [ $$? -eq 5 ] || rc=1; \
	$(VENV)/bin/python -m pytest -m "hil$(marks_and)" $(PYTEST_ARGS) || [ $$? -eq 5 ] || rc=1; \
	exit $$rc

# The fast subset (docs/development.md, its measured time there): no test of the emulated car in real time (hil),
# none of seconds of computation (slow), no SocketCAN; on one worker per core. `make test` runs every test.
test-fast: $(STAMP)
	$(VENV)/bin/python -m pytest -n $(TEST_WORKERS) -m "not slow and not hil and not socketcan" $(PYTEST_ARGS)

# The extras of the docs and lint targets, installed into the same .venv on first use.
$(VENV)/.docs: pyproject.toml $(STAMP)
	$(VENV)/bin/pip install -q -e '.[docs]'
	touch $@
$(VENV)/.lint: pyproject.toml $(STAMP)
	$(VENV)/bin/pip install -q -e '.[lint]'
	touch $@

# The documentation site (docs/, mkdocs.yml), warnings as errors. The CLI and configuration references are
# generated from the code at build time by docs/gen_reference.py (a mkdocs hook), never committed.
DOCS_SITE ?= build/site
docs: $(VENV)/.docs
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --quiet -d $(DOCS_SITE)

# ruff on the whole tree (pyproject's [tool.ruff] excludes .cache, build, site), mypy strict on the code
# annotated throughout: runformat, rollover, sim and rig/control/interface.py ([tool.mypy] in pyproject.toml).
LINT_PATHS ?= .
MYPY_PATHS ?= runformat rollover sim rig/control/interface.py
lint: $(VENV)/.lint
	$(VENV)/bin/ruff check $(LINT_PATHS)
	$(VENV)/bin/mypy $(MYPY_PATHS)

# The SocketCAN tests, in a throw-away QEMU guest with vcan0 (tests/vcan/README.md). Numba code compiled
# here for a generic CPU is cached where the guest finds it, so the guest loads it instead of recompiling.
.PHONY: test-vcan
VCAN_VM_ARGS ?= --timeout 900
test-vcan: export NUMBA_CPU_NAME = generic
test-vcan: export NUMBA_CACHE_DIR ?= $(shell $(PYTHON) rollover/numba_cache.py)
test-vcan: $(STAMP)
	$(VENV)/bin/python tests/vcan/numba_cache_check.py fill
	tests/vcan-vm $(VCAN_VM_ARGS) -- tests/vcan/guest-suite $(PYTEST_ARGS)
