# The commands a user types. Everything installs what it needs first (scripts/setup.sh is
# idempotent: a second run that finds everything in place takes seconds).
SHELL := /bin/bash
VENV := .venv
PRESET ?= smoke
export LIBTORCH_USE_PYTORCH := 1
export PATH := $(CURDIR)/$(VENV)/bin:$(PATH)
export VIRTUAL_ENV := $(CURDIR)/$(VENV)

.PHONY: setup test test-rust test-python benchmark doctor clean

setup:
	bash scripts/setup.sh

test: setup test-rust test-python

test-rust:
	cargo test --release --manifest-path policy/Cargo.toml

test-python:
	$(VENV)/bin/python -m pytest -q tests

doctor: setup
	$(VENV)/bin/harness doctor

# Until training and evaluation exist, the benchmark is the pipeline that does exist:
# the doctor, then the scripted experts of the built tasks through `harness tasks check`.
benchmark: setup
	bash scripts/benchmark.sh $(PRESET)

clean:
	rm -rf target $(VENV)
