# AGRO firmware: every target runs inside .venv, created by `make setup`.
PY      ?= $(shell command -v python3.11 2>/dev/null || command -v python3)
VENV    ?= .venv
BIN     := $(VENV)/bin
PYTEST_ARGS ?= -n 2
# DURATIONS=N (CI: 30): pytest's N slowest tests and the N slowest files (tests/conftest.py).
DURATIONS ?=
TIMES   := $(if $(DURATIONS),--durations=$(DURATIONS) --durations-min=1 --file-durations=$(DURATIONS))

.PHONY: setup test test-slow vcan-test lint sim hil replay bench run check-config clean

$(BIN)/agro: pyproject.toml
	@$(PY) -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null || \
		{ echo "need Python >= 3.11 (found '$(PY)'); run: make setup PY=/path/to/python3.11" >&2; exit 1; }
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	@touch $@

setup: $(BIN)/agro

# Real-time HIL tests start three processes each; they run alone after the parallel pass so
# the other workers do not starve them of the machine's two cores. Tests marked `slow` (long
# property runs, benchmarks) are left to `make test-slow`, which CI runs too (.ci/run).
test: setup
	$(BIN)/pytest $(PYTEST_ARGS) $(TIMES) -m "not realtime and not slow"
	$(BIN)/pytest $(TIMES) -m realtime

test-slow: setup
	$(BIN)/pytest $(PYTEST_ARGS) $(TIMES) -m "slow and not realtime"

# Tests marked socketcan, on vcan0/vcan1: here when the kernel has them, else in a throw-away
# qemu VM (tests/vm/, docs/vcan.md). Exit status = the tests'.
vcan-test: setup
	tests/vm/vcan-test.sh

lint: setup
	$(BIN)/ruff check firmware_py drivers hil tests
	$(BIN)/mypy
	$(BIN)/lint-imports --no-cache --no-logo

sim: setup
	$(BIN)/agro sim

hil: setup
	$(BIN)/agro hil --scenario paper --mode lockstep

replay: setup
	@test -n "$(LOG)" || { echo "usage: make replay LOG=path/to/flight-dir" >&2; exit 2; }
	$(BIN)/agro replay $(LOG)

bench: setup
	$(BIN)/agro bench

check-config: setup
	$(BIN)/agro check-config --config config/agro.toml

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache build *.egg-info
