# hairlook: the few verbs people type. `make demo` and `make test` do all set-up on a fresh Debian 12 machine.
SHELL := /bin/bash
ROOT := $(abspath .)
VENV := $(ROOT)/.venv
PY := $(VENV)/bin/python
BUILD := $(ROOT)/build
HAIRPT := $(BUILD)/hairpt
PYTHON_BOOT ?= python3

.PHONY: all setup system venv build demo lint test test-all bench clean trixie-runtime

all: build

system:
	./scripts/setup_system.sh

$(VENV)/.stamp: pyproject.toml
	test -x $(PY) || $(PYTHON_BOOT) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

venv: $(VENV)/.stamp

setup: system venv

build: setup
	cmake -S renderer_cpp -B $(BUILD) -G Ninja -DCMAKE_BUILD_TYPE=Release
	cmake --build $(BUILD)

demo: build
	HAIRLOOK_HAIRPT=$(HAIRPT) $(VENV)/bin/hairlook render examples/demo_job.json --out out/demo
	@echo "demo: EXR at out/demo/render.exr, preview out/demo/render.png, metrics out/demo/metrics.json"

# ruff and the import layering (pyproject.toml [tool.importlinter]) first: a layering break fails the suite.
lint: venv
	$(VENV)/bin/ruff check service tests
	$(VENV)/bin/lint-imports

test: build lint
	HAIRLOOK_HAIRPT=$(HAIRPT) $(PY) -m pytest -q -m "not slow" tests

test-all: build lint
	HAIRLOOK_HAIRPT=$(HAIRPT) $(PY) -m pytest -q tests

# Optional, not part of demo or test: hairpt built against Debian trixie's Mesa 26.1 lavapipe, in a root outside
# the repository (docs/TRIXIE.md: measured not worth it for the default geometry; kept for re-checking).
trixie-runtime: venv
	./scripts/trixie_runtime.sh

clean:
	rm -rf $(BUILD) out
