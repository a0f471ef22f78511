# pipkit: `make demo` and `make test` are the whole set-up on a fresh machine.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIPKIT := $(VENV)/bin/pipkit
# Re-install whenever pyproject.toml changes.
STAMP := $(VENV)/.installed-$(shell sha1sum pyproject.toml | cut -c1-12)
DEMO_DIR ?= outputs/demo

.PHONY: install demo test test-full lint bench clean

install: $(STAMP)

# torch exactly: these releases install from the machine's local wheels
TORCH_PINS := "torch==2.14.1" "torchvision==0.29.1"

# uv installs the same versions as pip in half the time (2 min 6 s against 4 min on a fresh 2-core
# Zen 1 machine; pip spent 2 min 34 s on torch alone). It does not read pip's configuration, so it
# is handed the extra indexes and wheel folders that pip's names. --compile-bytecode as pip does:
# where PYTHONDONTWRITEBYTECODE is set (as on this project's machines) a venv without .pyc files compiles
# every import afresh, and `import lightning` took 70 s instead of 19. pip does the install where
# uv cannot be had or fails.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	if $(PY) -m pip install -q uv 2>/dev/null && \
	  $(VENV)/bin/uv pip install -q --python $(PY) --index-strategy unsafe-best-match --compile-bytecode \
	    $$(for u in $$($(PY) -m pip config get global.extra-index-url 2>/dev/null); do echo --extra-index-url $$u; done) \
	    $$(for d in $$($(PY) -m pip config get global.find-links 2>/dev/null); do echo --find-links $$d; done) \
	    $(TORCH_PINS) -e ".[dev]"; then :; else \
	  echo "install: uv was not at hand or failed; installing with pip" && \
	  $(PY) -m pip install -q --upgrade pip && \
	  $(PY) -m pip install -q $(TORCH_PINS) && \
	  $(PY) -m pip install -q -e ".[dev]"; fi
	rm -f $(VENV)/.installed-*
	touch $@

demo: install
	$(PIPKIT) synth
	$(PIPKIT) prepare
	$(PIPKIT) viz sample split=val "indices=[0,1,2]" out=$(DEMO_DIR)/gt_val_%d.png
	@echo "demo: GT pictures in $(DEMO_DIR)/"
	$(PIPKIT) train experiment=demo

# The fast tier in TEST_WORKERS pytest-xdist processes (most of its time is single-threaded CLI
# start-up, so 2 processes on 2 cores take ~40 % less wall time); TEST_WORKERS=0 runs it in one.
# The 15 slowest tests are listed at the end: where to cut when the tier nears its 10 minutes.
TEST_WORKERS ?= 2

test: install
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadgroup --durations=15

test-full: install
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadgroup -m "slow or not slow"

lint: install
	$(VENV)/bin/ruff check src tests bench

# Every benchmark of bench/ (bench/run_all.py lists them), each in its own process, into one JSON file.
BENCH_OUT ?= outputs/bench/bench.json

bench: install
	$(PY) bench/run_all.py --out $(BENCH_OUT)

clean:
	rm -rf $(VENV) outputs multirun
