# Set-up and entry points. Every target is idempotent: the venv, the Python packages and the Debian
# toolchain (ARM GCC, newlib, QEMU) are installed only when missing.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
CORES  ?= 2
APT_PACKAGES := gcc-arm-none-eabi libnewlib-arm-none-eabi qemu-system-arm
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
# The pipeline's artifacts: the paths of workflow/rules/common.smk (RESULTS), where the report reads the bench files.
RESULTS := results
BENCH   := $(RESULTS)/bench
MODELS  := $(RESULTS)/models

.PHONY: setup toolchain slurm-toolchain reproduce smoke lint test check bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test,bench,cluster,lint]'
	touch $@

toolchain:
	@if ! command -v arm-none-eabi-gcc >/dev/null || ! command -v qemu-system-arm >/dev/null \
	    || [ ! -e /usr/lib/arm-none-eabi/newlib/thumb/v7-m/nofp/libc_nano.a ]; then \
	  echo "installing $(APT_PACKAGES) (Debian)"; \
	  $(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq --no-install-recommends $(APT_PACKAGES); \
	fi

setup: $(VENV)/.installed toolchain

## The full reproduction on the paper-scale config (config/config.yaml).
reproduce: setup
	$(BIN)/snakemake --cores $(CORES)

## The same DAG at tiny sizes (config/smoke.yaml).
smoke: setup
	$(BIN)/snakemake --cores $(CORES) --configfile config/smoke.yaml

## The linters (ruff, import-linter, snakefmt, snakemake --lint): .ci/lint.
lint: setup
	BIN=$(BIN) bash .ci/lint

## slurm-wlm and munge (apt-get) for the single-node cluster tests/test_slurm.py runs on, when missing.
slurm-toolchain:
	bash .ci/slurm install

## The linters, then the test suite (runs the smoke pipeline inside the tests, and on a single-node SLURM), in two
## pytest-xdist workers, a test module in one of them; the workers share the session's smoke run (tests/conftest.py).
test: setup slurm-toolchain lint
	$(BIN)/python -m pytest -q -n $(CORES) --dist loadfile --durations=40

## The edit loop: ruff and the tests not marked slow (no set-up, no pipeline, no SLURM, no QEMU); needs `make setup` once.
check:
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -m "not slow"

## Benchmarks: JSON under results/bench/ (not tests).
bench: setup
	$(BIN)/python -m towkite.tools.bench_nmpc --config config/config.yaml --out $(BENCH)/nmpc.json
	$(BIN)/python -m towkite.tools.bench_nn --config config/config.yaml --out $(BENCH)/nn.json \
	  $$( [ -f $(MODELS)/nn_eta0/model.pt ] && echo --model $(MODELS)/nn_eta0/model.pt )
	$(BIN)/python -m towkite.tools.bench_hil --config config/config.yaml --out $(BENCH)/hil_link.json \
	  $$( [ -f $(MODELS)/nn_eta_d3/weights.json ] && echo --weights $(MODELS)/nn_eta_d3/weights.json )
	$(BIN)/python -m towkite.tools.bench_native --config config/config.yaml --out $(BENCH)/native.json \
	  $$( [ -f $(MODELS)/nn_eta_d3/weights.json ] && echo --weights $(MODELS)/nn_eta_d3/weights.json )

clean:
	rm -rf $(RESULTS) .snakemake
