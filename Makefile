# Set-up and entry points. `make demo` and `make test` work in a fresh clone with only python3, gcc, make.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
INSTALLED := $(VENV)/.installed
PYX := $(wildcard hil/*.pyx hil/*/*.pyx drivers/*.pyx estimator_cy/*.pyx virtual_servo/*.pyx)
BUILT := $(VENV)/.built
DEMO_OUT ?= runs/demo
DEMO_SCENARIO ?= thesis7-self-correcting-sine
DEMO_DRIVE ?= configs/drives/virtual-servo-inprocess.yaml

.PHONY: install build build-strict demo test test-fast lint typecheck bench clean matrix gains-map bilateral-fair

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(INSTALLED): $(BIN)/python pyproject.toml setup.py
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet "setuptools>=68" wheel "Cython>=3.0" "numpy>=1.24"
	$(BIN)/python -m pip install --quiet --no-build-isolation -e ".[test]"
	touch $@ $(BUILT)

# Rebuild the compiled kernels in place whenever a .pyx/.pxd/.h changes.
$(BUILT): $(INSTALLED) $(PYX) $(wildcard */*.pxd */*/*.pxd) $(wildcard */*.h */*/*.h)
	$(BIN)/python setup.py --quiet build_ext --inplace
	touch $@

install: $(INSTALLED)
build: $(BUILT)

# Every kernel compiled afresh (out of tree: the in-place build is left alone) with the C
# diagnostics that GCC 14 and later turn into errors (Debian 13, Ubuntu 24.04, Fedora 40), so
# a build that passes here passes there.
STRICT_CFLAGS := -Werror=incompatible-pointer-types -Werror=int-conversion \
	-Werror=implicit-function-declaration -Werror=implicit-int
build-strict: $(INSTALLED)
	rm -rf build/strict
	CFLAGS="$(STRICT_CFLAGS)" $(BIN)/python setup.py --quiet build_ext --force \
	    --build-temp build/strict/tmp --build-lib build/strict/lib

demo: build
	$(BIN)/hil run $(DEMO_SCENARIO) --drive $(DEMO_DRIVE) --out $(DEMO_OUT) --force

test: build
	$(BIN)/python -m pytest

# The unit tier: no servo process, no vcan guest, nothing marked slow (well under a minute).
FAST_TESTS := $(addprefix tests/test_,$(addsuffix .py,bus_interfaces canopen_bytes canopen_node \
	cia402 clock config delay_estimator hostile_config import_rules kernels link nonfinite \
	plant recording_robust serial_drive serial_protocol sync_counter traces))
test-fast: build
	$(BIN)/python -m pytest -q -m "not slow and not vcan" $(FAST_TESTS)

# Static checks (.ci/run runs them before `make test`). Configuration in pyproject.toml.
# cython-lint runs pycodestyle by name, hence the venv on PATH.
LINT_PY := hil drivers estimator_cy virtual_servo bench tests tools setup.py
LINT_CY := hil drivers estimator_cy virtual_servo
lint: $(INSTALLED)
	$(BIN)/ruff check $(LINT_PY)
	PATH="$(CURDIR)/$(BIN):$$PATH" $(BIN)/cython-lint $(LINT_CY)

# mypy over the packages, then the .pyi stubs of the compiled modules against the built
# modules (tools/stubtest-allowlist.txt: what Cython adds that no stub should declare).
STUBTEST_MODULES := hil._cycle hil._csvfmt hil.bilateral._cycles estimator_cy._control \
	estimator_cy._delay_estimator virtual_servo._plant
typecheck: build
	$(BIN)/python -m mypy
	$(BIN)/python -m mypy.stubtest --mypy-config-file pyproject.toml \
	    --allowlist tools/stubtest-allowlist.txt $(STUBTEST_MODULES)

bench: build
	$(BIN)/python bench/run_all.py

# The results matrix (README "Results", docs/sweeps.md): every compensation against every kind
# of round trip, run afresh on the local process pool; its summary and headline plot are
# copied to docs/results/, and README's table is made from that summary
# (tests/test_results_matrix.py fails when they drift from each other or from the code).
MATRIX_SPEC := configs/sweeps/compensation-vs-delay.yaml
MATRIX_OUT ?= runs/matrix
matrix: build
	$(BIN)/hil sweep $(MATRIX_SPEC) --out $(MATRIX_OUT) --fresh
	mkdir -p docs/results
	cp $(MATRIX_OUT)/summary.md docs/results/compensation-vs-delay.md
	cp $(MATRIX_OUT)/plots/tracking_rms_shifted_m-delay-compensation-link_jitter_s-0_0.png \
	   docs/results/compensation-vs-delay.png
	$(BIN)/python tools/results_matrix.py readme

# Bilateral and remote force control, every method tuned alike (README "Bilateral: each method
# tuned alike", docs/bilateral.md): the maps and heatmaps into docs/results/bilateral-fair/,
# the sweeps' tables into runs/bilateral-fair.
# The results matrix at nine PD gain pairs (configs/sweeps/compensation-vs-gains.yaml): its
# summary and the maps of tools/gains_map.py in docs/results/compensation-vs-gains.md.
GAINS_OUT ?= runs/sweeps/compensation-vs-gains
gains-map: build
	$(BIN)/hil sweep configs/sweeps/compensation-vs-gains.yaml --out $(GAINS_OUT) --fresh
	$(BIN)/python tools/gains_map.py $(GAINS_OUT)/summary.md > docs/results/compensation-vs-gains.md

bilateral-fair: build
	$(BIN)/python bench/bilateral_fair.py --out docs/results/bilateral-fair --tables runs/bilateral-fair

clean:
	rm -rf build runs $(VENV) *.egg-info
	find . -name '*.so' -path './[hdev]*' -delete

# The vcan tier on its own (docs/vcan.md): set-up (apt-get when needed), then tests/vcan
# on the host's vcan0 or inside a user-mode-linux guest.
.PHONY: test-vcan
test-vcan: build
	bash tools/vcan/setup.sh
	$(BIN)/python tools/vcan/run_in_vcan.py --timeout 240 -- $(BIN)/python -m pytest tests/vcan -v -p no:cacheprovider
