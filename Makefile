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

$(VENV)/.stamp: pyproject.toml docker/constraints.txt
	test -x $(PY) || $(PYTHON_BOOT) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c docker/constraints.txt -e '.[dev]'  # the run-time packages at their pinned, tested versions
	touch $@

venv: $(VENV)/.stamp

setup: system venv

build: setup
	cmake -S renderer_cpp -B $(BUILD) -G Ninja -DCMAKE_BUILD_TYPE=Release
	cmake --build $(BUILD)

# The service demo (scripts/demo.py): hairlook serve on the embedded queue (data in out/demo-service), the demo
# job and a 2x2 wedge submitted over HTTP with progress, then served until Ctrl-C. DEMO_PORT picks the port (a
# busy one falls back to a free one); DEMO_EXIT=1 stops once the jobs are done (exit 1 if any did not succeed).
DEMO_PORT ?= 8000
DEMO_EXIT ?=

demo: build
	HAIRLOOK_HAIRPT=$(HAIRPT) $(PY) scripts/demo.py --port $(DEMO_PORT) $(if $(filter-out 0,$(DEMO_EXIT)),--exit)

# ruff and the import layering (pyproject.toml [tool.importlinter]) first: a layering break fails the suite.
lint: venv
	$(VENV)/bin/ruff check service tests
	$(VENV)/bin/lint-imports

test: build lint
	HAIRLOOK_HAIRPT=$(HAIRPT) $(PY) -m pytest -q -m "not slow" --durations=25 tests

test-all: build lint
	HAIRLOOK_HAIRPT=$(HAIRPT) $(PY) -m pytest -q --durations=25 tests

# Optional, not part of demo or test: hairpt built against Debian trixie's Mesa 26.1 lavapipe, in a root outside
# the repository (docs/TRIXIE.md: measured not worth it for the default geometry; kept for re-checking).
trixie-runtime: venv
	./scripts/trixie_runtime.sh

# Container images (docker/README.md): the local Debian base from a mirror (scripts/base_image.sh; pinned by
# docker/base-image.lock) where no registry can be reached, then the api, worker and worker-nvidia images, each
# one's size and build time printed. The engine is podman where installed, else docker (HAIRLOOK_ENGINE=docker
# picks it); scripts/engine.sh adds what podman needs on these machines (--runtime runc with cgroups v1/hybrid,
# lower --ulimit values where the hard limits are below podman's defaults, --format docker to keep HEALTHCHECK)
# and nothing for docker. IMAGES picks some (also the compose stand-ins: redis postgres); BASE_IMAGE=registry
# builds on the Dockerfiles' default debian:12.11@sha256:... instead of the local base.
.PHONY: images base-image
IMAGES ?= api worker worker-nvidia

base-image:
	./scripts/base_image.sh

images:
	$(if $(BASE_IMAGE),HAIRLOOK_BASE_IMAGE=$(BASE_IMAGE)) ./scripts/images.sh $(IMAGES)

clean:
	rm -rf $(BUILD) out
