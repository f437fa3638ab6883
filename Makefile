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

# The SocketCAN tests, in a throw-away QEMU guest with vcan0 (tests/vcan/README.md). Numba code compiled
# here for a generic CPU is cached where the guest finds it, so the guest loads it instead of recompiling.
.PHONY: test-vcan
VCAN_VM_ARGS ?= --timeout 900
test-vcan: export NUMBA_CPU_NAME = generic
test-vcan: export NUMBA_CACHE_DIR ?= $(CURDIR)/.cache/numba
test-vcan: $(STAMP)
	$(VENV)/bin/python tests/vcan/numba_cache_check.py fill
	tests/vcan-vm $(VCAN_VM_ARGS) -- tests/vcan/guest-suite $(PYTEST_ARGS)
