# The commands a user types. Everything installs what it needs first (scripts/setup.sh is
# idempotent: a second run that finds everything in place takes seconds).
SHELL := /bin/bash
VENV := .venv
PRESET ?= cpu
export LIBTORCH_USE_PYTORCH := 1
export PATH := $(CURDIR)/$(VENV)/bin:$(PATH)
export VIRTUAL_ENV := $(CURDIR)/$(VENV)

.PHONY: setup test test-rust test-python benchmark ablation doctor clean

setup:
	bash scripts/setup.sh

test: setup test-rust test-python

test-rust:
	cargo test --release --manifest-path policy/Cargo.toml

test-python:
	$(VENV)/bin/python -m pytest -q --durations=30 tests

doctor: setup
	$(VENV)/bin/harness doctor

# demos -> training -> evaluation -> report for every built task and method, one resumable
# sweep (benchmarks/$(PRESET).toml); TASKS="a b" restricts it to some tasks.
benchmark: setup
	TASKS="$(TASKS)" bash scripts/benchmark.sh $(PRESET)

# one factor of one method varied on a benchmark's tasks (benchmarks/ablations/*.toml),
# reported in results/ablations/NAME; TASKS="a b" restricts it to some of its tasks
ablation: setup
	TASKS="$(TASKS)" bash scripts/ablation.sh $(SPEC)

clean:
	rm -rf target $(VENV)
