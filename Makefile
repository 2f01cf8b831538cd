# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch first and pinned: the CPU build of 2.13.0; an open range would pull a multi-GB CUDA build
	$(BIN)/python -m pip install -q "torch==2.13.0"
	$(BIN)/python -m pip install -q -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/torchhand demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_tracker.py

# The wheel, built offline from this venv's setuptools (the dev extra), in dist/; build/ is removed first
# because setuptools packs whatever an earlier build left there.
wheel: $(STAMP)
	rm -rf build
	$(BIN)/python -m pip wheel --no-deps --no-build-isolation -w dist .

# Optional: gperftools' tcmalloc, which the tracking commands preload by themselves (a few percent more
# frames per second than glibc tuned with torchhand's tensor cache: docs/performance.md).
# Debian/Ubuntu; root, or sudo.
SUDO := $(if $(filter 0,$(shell id -u)),,sudo)
malloc:
	$(SUDO) apt-get install -y libtcmalloc-minimal4

# Optional: Intel RealSense support (torchhand track --camera realsense, .bag/.db3 recordings): the system's
# libusb-1.0 when missing (Debian/Ubuntu; root, or sudo), then the realsense extra in the venv.
realsense: $(STAMP)
	$(BIN)/python -c "import ctypes.util as u, sys; sys.exit(u.find_library('usb-1.0') is None)" \
	    || { $(SUDO) apt-get update && $(SUDO) apt-get install -y libusb-1.0-0; }
	$(BIN)/python -m pip install -q -e ".[dev,realsense]"

# Optional: Rerun (torchhand track --rerun out.rrd, a 3D view of a tracked sequence): the rerun extra.
rerun: $(STAMP)
	$(BIN)/python -m pip install -q -e ".[dev,rerun]"

# Optional: Ray (torchhand eval ... --workers N / --ray-address, evaluation runs spread over processes or a cluster).
ray: $(STAMP)
	$(BIN)/python -m pip install -q -e ".[dev,ray]"

# The docs' result tables (README.md, docs/results.md) from the JSON in docs/results/, written by the
# evaluation commands that docs/results.md lists; `make results-check` fails when a table is stale.
results: $(STAMP)
	$(BIN)/python -m torchhand.eval.report README.md docs/results.md

results-check: $(STAMP)
	$(BIN)/python -m torchhand.eval.report --check README.md docs/results.md

.PHONY: install demo test test-slow bench wheel malloc realsense rerun ray results results-check
